//! The escape.v1.Replay gRPC service over a [`ReplayCore`]: Insert (streamed, acknowledged
//! once durable), Sample, UpdatePriorities, Info and Checkpoint.

use super::*;

/// The gRPC service.
#[derive(Clone)]
pub struct ReplayService {
    pub core: Arc<ReplayCore>,
    /// Ends open insert streams when the server shuts down.
    pub shutdown: escape_proto::service::Shutdown,
}

type AckStream = Pin<Box<dyn Stream<Item = Result<InsertAck, Status>> + Send>>;

#[tonic::async_trait]
impl Replay for ReplayService {
    type InsertStream = AckStream;

    async fn insert(&self, req: Request<Streaming<InsertRequest>>) -> Result<Response<AckStream>, Status> {
        let mut inbound = req.into_inner();
        let core = Arc::clone(&self.core);
        let shutdown = self.shutdown.clone();
        let (tx, rx) = mpsc::channel(64);
        let (acks_tx, mut acks_rx) = mpsc::channel::<Result<(InsertAck, u64, Instant), Status>>(64);
        tokio::spawn(async move {
            core.note_stream(true);
            let _open = StreamGuard(Arc::clone(&core));
            loop {
                let next = tokio::select! {
                    m = inbound.next() => m,
                    _ = shutdown.wait() => {
                        let _ = acks_tx.send(Err(Status::unavailable("the replay is shutting down"))).await;
                        break;
                    }
                };
                let arrived = Instant::now();
                let msg = match next {
                    None => break,
                    Some(Ok(m)) => m,
                    Some(Err(e)) => {
                        // A message too large or that does not decode: say so to the client
                        // (the stream cannot go on: its framing is lost) rather than end it
                        // silently. A client that went away gets nothing, as it hears nothing.
                        let refused = matches!(
                            e.code(),
                            tonic::Code::InvalidArgument
                                | tonic::Code::OutOfRange
                                | tonic::Code::ResourceExhausted
                                | tonic::Code::Internal
                        );
                        if refused {
                            core.note_refused();
                            tracing::warn!("insert stream refused: {}", e.message());
                            let _ = acks_tx
                                .send(Err(Status::invalid_argument(format!(
                                    "insert request: {} (at most {} bytes a message, replay.max_insert_batch {} transitions)",
                                    e.message(),
                                    MAX_MESSAGE_BYTES,
                                    core.options.config.max_insert_batch
                                ))))
                                .await;
                        } else {
                            tracing::debug!("insert stream ended: {e}");
                        }
                        break;
                    }
                };
                core.note_actor(msg.actor_id, &msg.refusing);
                let layout = core.options.layout;
                if msg.transitions.len() > core.options.config.max_insert_batch {
                    core.note_refused();
                    let _ = acks_tx
                        .send(Err(Status::invalid_argument(format!(
                            "transitions: {} in one request, at most {} (replay.max_insert_batch)",
                            msg.transitions.len(),
                            core.options.config.max_insert_batch
                        ))))
                        .await;
                    break;
                }
                if let Some(other) = foreign_layout(&msg.transitions, layout) {
                    core.note_refused();
                    tracing::error!(
                        "actor {}: its transitions have {other}, this replay stores {}: refusing its stream",
                        msg.actor_id,
                        describe(layout)
                    );
                    let _ = acks_tx
                        .send(Err(Status::failed_precondition(format!(
                            "observation layout: this replay stores {}, the batch has {other}: start every role \
                             with the same [lidar] and [actions] config",
                            describe(layout)
                        ))))
                        .await;
                    break;
                }
                let mut rejected = Vec::new();
                let mut records = Vec::with_capacity(msg.transitions.len());
                let (mut guided, mut truncated) = (0u64, 0u64);
                for (i, t) in msg.transitions.iter().enumerate() {
                    match validate(t, i, layout, core.options.bounds) {
                        Ok(r) => {
                            records.push(r);
                            guided += t.guided as u64;
                            truncated += t.truncated as u64;
                        }
                        Err(r) => rejected.push(r),
                    }
                }
                if !rejected.is_empty() {
                    tracing::warn!(
                        "actor {} insert batch {}: {} of {} transitions rejected, first: {}: {}",
                        msg.actor_id,
                        msg.seq,
                        rejected.len(),
                        msg.transitions.len(),
                        rejected[0].field,
                        clip(&rejected[0].reason)
                    );
                    core.note_rejected(msg.actor_id, rejected.len() as u64);
                }
                let position = match core.insert_unsynced(&records).await {
                    Ok((_, position)) => position,
                    Err(e) => {
                        let _ = acks_tx.send(Err(e.status())).await;
                        break;
                    }
                };
                let table_size = {
                    let mut s = lock(&core.state);
                    s.guided += guided;
                    s.truncated += truncated;
                    s.table.len() as u64
                };
                let ack = InsertAck { seq: msg.seq, accepted: records.len() as u32, rejected, table_size };
                // Acknowledged once durable, in order, while the next batch goes in: batches
                // in flight share the log's syncs.
                if acks_tx.send(Ok((ack, position, arrived))).await.is_err() {
                    break;
                }
            }
        });
        let core = Arc::clone(&self.core);
        tokio::spawn(async move {
            while let Some(item) = acks_rx.recv().await {
                let msg = match item {
                    Ok((ack, position, arrived)) => match core.sync(position).await {
                        Ok(()) => {
                            escape_proto::service::REPLAY_INSERT_SECONDS.observe(arrived.elapsed());
                            Ok(ack)
                        }
                        Err(e) => Err(e.status()),
                    },
                    Err(e) => Err(e),
                };
                let stop = msg.is_err();
                if tx.send(msg).await.is_err() || stop {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))))
    }

    async fn sample(&self, req: Request<SampleRequest>) -> Result<Response<SampleBatch>, Status> {
        escape_proto::service::require_full(&req, "Sample")?;
        let r = req.into_inner();
        if r.batch_size == 0 {
            return Err(Status::invalid_argument("batch_size: must be at least 1"));
        }
        if r.batch_size as u64 > self.core.options.config.max_sample_batch {
            self.core.note_refused();
            return Err(Status::invalid_argument(format!(
                "batch_size: {} is more than this replay serves in one request ({}, replay.max_sample_batch)",
                r.batch_size, self.core.options.config.max_sample_batch
            )));
        }
        let (max, queue) = {
            let l = lock(&self.core.state).limiter;
            (l.max_batch(), l.queue > 0)
        };
        if r.batch_size as u64 > max {
            self.core.note_refused();
            let (raise, knob) = if queue {
                ("the queue holds (replay.capacity)", "replay.capacity")
            } else {
                ("the rate limiter's band allows", "replay.error_buffer")
            };
            return Err(Status::invalid_argument(format!(
                "batch_size: {} is more than {raise} ({max}); raise {knob}",
                r.batch_size
            )));
        }
        let timeout = Duration::from_millis(if r.timeout_ms == 0 { 30_000 } else { r.timeout_ms as u64 });
        let start = Instant::now();
        let (c, size) = self.core.sample(r.batch_size as usize, timeout).await?;
        escape_proto::service::REPLAY_SAMPLE_SECONDS.observe(start.elapsed());
        let l = self.core.options.layout;
        Ok(Response::new(SampleBatch {
            size: c.size as u32,
            beams: l.beams as u32,
            actions: l.actions as u32,
            lidar_q16: c.lidar_q16.into(),
            target: c.target,
            mask_q8: c.mask_q8.into(),
            action: c.action.into(),
            reward: c.reward,
            terminated: c.terminated.into(),
            next_lidar_q16: c.next_lidar_q16.into(),
            next_target: c.next_target,
            next_mask_q8: c.next_mask_q8.into(),
            weights_version: c.weights_version,
            keys: c.keys,
            probability: c.probability,
            table_size: size,
        }))
    }

    async fn update_priorities(
        &self,
        req: Request<UpdatePrioritiesRequest>,
    ) -> Result<Response<UpdatePrioritiesResponse>, Status> {
        escape_proto::service::require_full(&req, "UpdatePriorities")?;
        let r = req.into_inner();
        if r.keys.len() != r.priorities.len() {
            return Err(Status::invalid_argument(format!(
                "priorities: {} values for {} keys",
                r.priorities.len(),
                r.keys.len()
            )));
        }
        if let Some(j) = r.priorities.iter().position(|p| !(p.is_finite() && *p > 0.0)) {
            return Err(Status::invalid_argument(format!(
                "priorities[{j}]: {} must be finite and > 0",
                r.priorities[j]
            )));
        }
        let missing = self.core.update_priorities(&r.keys, &r.priorities) as u32;
        Ok(Response::new(UpdatePrioritiesResponse { missing }))
    }

    async fn info(&self, _: Request<InfoRequest>) -> Result<Response<ReplayInfo>, Status> {
        Ok(Response::new(self.core.info()))
    }

    async fn checkpoint(
        &self,
        req: Request<CheckpointRequest>,
    ) -> Result<Response<CheckpointResponse>, Status> {
        escape_proto::service::require_full(&req, "Checkpoint")?;
        let core = Arc::clone(&self.core);
        let r = tokio::task::spawn_blocking(move || core.checkpoint())
            .await
            .map_err(|e| Status::internal(format!("checkpoint task: {e}")))?;
        match r {
            Ok(super::Checkpointed { path, items, bytes }) => {
                Ok(Response::new(CheckpointResponse { path, items, bytes }))
            }
            // Asked of a replay without a path: the caller's precondition; the disk: ours.
            Err(e @ super::CheckpointError::NoPath) => Err(Status::failed_precondition(e.to_string())),
            Err(e) => Err(Status::internal(e.to_string())),
        }
    }
}
