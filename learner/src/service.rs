//! The distributed learner (`escape learner`): samples batches from the replay (prefetching while it computes), runs
//! the updates on a thread of its own, broadcasts versioned actor weights to every watcher,
//! and checkpoints periodically and on shutdown; on start it resumes from the checkpoint in
//! `--out` if there is one. SAC samples its batches from a replay; PPO (`--method ppo`)
//! takes the rows of each update from the replay as a queue (`replay.queue`), each once,
//! in order ([`crate::queued`]), and publishes after every update.

use crate::SacLearner;
use crate::learning::{BatchSource, Learning, Publish, Stopped};
use crate::ppo::PpoLearner;
use crate::queued::{QueuedPpo, QueuedRows, QueuedUpdate};
use anyhow::{Context, Result};
use escape_config::{Config, LearnerConfig, Plan};
use escape_policy::{Batch, PpoConfig, UpdateStats};
use escape_proto::service::{Backoff, MAX_MESSAGE_BYTES, Shutdown, StatusSvc, endpoint_url};
use escape_proto::v1::learner_server::{Learner, LearnerServer};
use escape_proto::v1::replay_client::ReplayClient;
use escape_proto::v1::{GetWeightsRequest, SampleRequest, WatchRequest, Weights};
use escape_replay::wire;
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::net::TcpListener;
use tokio::sync::{mpsc, watch};
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status};

#[derive(Debug, Clone)]
#[cfg_attr(feature = "cli", derive(clap::Args))]
pub struct LearnerArgs {
    /// Address of the replay server.
    #[cfg_attr(feature = "cli", arg(long, default_value = "127.0.0.1:50051"))]
    pub replay: String,
    /// Where to serve the weights (host:port, or a port on 127.0.0.1).
    #[cfg_attr(feature = "cli", arg(long, default_value = "127.0.0.1:50052"))]
    pub listen: String,
    /// Serve Prometheus metrics on this address (GET /metrics).
    #[cfg_attr(feature = "cli", arg(long))]
    pub metrics: Option<String>,
    /// Folder of learner.ckpt (resumed from if present) and actor.weights.
    #[cfg_attr(feature = "cli", arg(long, default_value = "runs/default"))]
    pub out: PathBuf,
    /// Method: ours, sac-am, sac-hy, sac from a replay; ppo from a queue (`--set
    /// replay.queue=true` for every role). Must match the actors'.
    #[cfg_attr(feature = "cli", arg(long, default_value = "ours"))]
    pub method: escape_policy::Method,
    /// Stop after this many updates in all (0 = run until SIGINT/SIGTERM).
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 0))]
    pub max_updates: u64,
    /// Seed of the initial weights (ignored when resuming).
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 1))]
    pub seed: u64,
}

/// The learner's live counters.
#[derive(Default)]
pub struct LearnerStats {
    pub updates: AtomicU64,
    pub version: AtomicU64,
    pub resumed_from: AtomicU64,
    pub checkpoints: AtomicU64,
    pub batches: AtomicU64,
    pub sample_wait_us: AtomicU64,
    pub last: Mutex<(UpdateStats, f64)>,
    pub started: Mutex<Option<Instant>>,
    /// Actors that asked for another network's weights: id -> their config hash.
    pub refusing: Mutex<std::collections::BTreeMap<u32, u64>>,
    /// Updates not applied because they were not finite.
    pub skipped: AtomicU64,
    /// Sampled answers the decoder refused as malformed (a field of the wrong length).
    pub refused_batches: AtomicU64,
    /// Batches the learner refused (`SacLearner::refused`: empty, an action outside the
    /// table, a mask outside [0, 1]). Status shows the sum of the two as `refused_batches`.
    pub refused_by_learner: AtomicU64,
    /// Updates the fused CPU passes left to burn's autodiff (`Sac::fused_fallbacks`).
    pub fused_fallbacks: AtomicU64,
    /// Weight streams open now (actors and evaluators following the learner).
    pub watchers: AtomicU64,
    /// Weight streams refused because `server.max_watchers` were open.
    pub refused_watchers: AtomicU64,
    /// The update rate over the last seconds.
    pub rate: RecentRate,
    /// PPO: the last update's figures.
    pub ppo: Mutex<Option<QueuedUpdate>>,
    /// PPO: rows dropped because the weights that acted them were too old (`ppo.max_lag`).
    pub stale_dropped: AtomicU64,
    /// PPO: rows learned from.
    pub rows_learned: AtomicU64,
}

/// A rate over the last ~10 s: counts noted with their time, the oldest dropped.
#[derive(Default)]
pub struct RecentRate(Mutex<std::collections::VecDeque<(Instant, u64)>>);

impl RecentRate {
    /// Notes the count now (at most one sample kept per 100 ms).
    pub fn note(&self, count: u64) {
        let mut q = self.0.lock().unwrap_or_else(|p| p.into_inner());
        let now = Instant::now();
        if q.back().is_some_and(|(t, _)| now.duration_since(*t) < Duration::from_millis(100)) {
            if let Some(b) = q.back_mut() {
                b.1 = count;
            }
        } else {
            q.push_back((now, count));
        }
        while q.front().is_some_and(|(t, _)| now.duration_since(*t) > Duration::from_secs(10)) {
            q.pop_front();
        }
    }

    /// Per second over the window (0 with less than two samples, or none for 10 s).
    pub fn per_second(&self) -> f64 {
        let q = self.0.lock().unwrap_or_else(|p| p.into_inner());
        match (q.front(), q.back()) {
            (Some(a), Some(b)) if b.0 > a.0 && b.0.elapsed() < Duration::from_secs(10) => {
                b.1.saturating_sub(a.1) as f64 / (b.0 - a.0).as_secs_f64()
            }
            _ => 0.0,
        }
    }
}

impl LearnerStats {
    pub fn counters(&self) -> Vec<(String, f64)> {
        let (s, staleness) = *self.last.lock().unwrap_or_else(|p| p.into_inner());
        let updates = self.updates.load(Ordering::Relaxed);
        let resumed = self.resumed_from.load(Ordering::Relaxed);
        let elapsed =
            self.started.lock().unwrap_or_else(|p| p.into_inner()).map_or(0.0, |t| t.elapsed().as_secs_f64());
        let mut out: Vec<(String, f64)> = vec![
            ("updates".into(), updates as f64),
            ("weights_version".into(), self.version.load(Ordering::Relaxed) as f64),
            ("resumed_from".into(), resumed as f64),
            ("updates_per_second".into(), self.rate.per_second()),
            (
                "updates_per_second_mean".into(),
                if elapsed > 0.0 { (updates - resumed) as f64 / elapsed } else { 0.0 },
            ),
            ("skipped_updates".into(), self.skipped.load(Ordering::Relaxed) as f64),
            (
                "refused_batches".into(),
                (self.refused_batches.load(Ordering::Relaxed)
                    + self.refused_by_learner.load(Ordering::Relaxed)) as f64,
            ),
            ("fused_fallbacks".into(), self.fused_fallbacks.load(Ordering::Relaxed) as f64),
            ("watchers".into(), self.watchers.load(Ordering::Relaxed) as f64),
            ("refused_watchers".into(), self.refused_watchers.load(Ordering::Relaxed) as f64),
            ("checkpoints".into(), self.checkpoints.load(Ordering::Relaxed) as f64),
            ("actors_refusing".into(), self.refusing.lock().unwrap_or_else(|p| p.into_inner()).len() as f64),
            (
                "update_seconds_p50".into(),
                escape_proto::service::LEARNER_UPDATE_SECONDS.quantile(0.5).unwrap_or(0.0),
            ),
            ("sample_wait_seconds".into(), self.sample_wait_us.load(Ordering::Relaxed) as f64 * 1e-6),
            ("staleness".into(), staleness),
            ("critic_loss".into(), s.critic_loss as f64),
            ("actor_loss".into(), s.actor_loss as f64),
            ("alpha".into(), s.alpha as f64),
            ("entropy".into(), s.entropy as f64),
            ("q_mean".into(), s.q_mean as f64),
        ];
        if let Some(p) = *self.ppo.lock().unwrap_or_else(|p| p.into_inner()) {
            let st = p.ppo.stats;
            out.extend([
                ("policy_loss".into(), st.policy_loss as f64),
                ("value_loss".into(), st.value_loss as f64),
                ("approx_kl".into(), st.approx_kl as f64),
                ("clip_fraction".into(), st.clip_fraction as f64),
                ("explained_variance".into(), st.explained_variance as f64),
                ("rollout_chains".into(), p.chains as f64),
                ("stale_dropped".into(), self.stale_dropped.load(Ordering::Relaxed) as f64),
                ("rows_learned".into(), self.rows_learned.load(Ordering::Relaxed) as f64),
            ]);
        }
        out
    }
}

/// One open weights stream, counted while it lives.
struct Watcher(Arc<LearnerStats>);

impl Drop for Watcher {
    fn drop(&mut self) {
        self.0.watchers.fetch_sub(1, Ordering::SeqCst);
    }
}

struct WeightsSvc {
    rx: watch::Receiver<Arc<Weights>>,
    /// The config hash of the network this learner trains.
    hash: u64,
    stats: Arc<LearnerStats>,
}

type WeightsStream = Pin<Box<dyn Stream<Item = Result<Weights, Status>> + Send>>;

#[tonic::async_trait]
impl Learner for WeightsSvc {
    type WatchWeightsStream = WeightsStream;

    async fn watch_weights(&self, req: Request<WatchRequest>) -> Result<Response<WeightsStream>, Status> {
        let req = req.into_inner();
        let after = req.after_version;
        {
            let mut refusing = self.stats.refusing.lock().unwrap_or_else(|p| p.into_inner());
            if req.config_hash != 0 && req.config_hash != self.hash {
                if refusing.insert(req.actor_id, req.config_hash) != Some(req.config_hash) {
                    tracing::error!(
                        "actor {} runs network config {:016x}, this learner trains {:016x}: it cannot use these weights \
                         (start both with the same config and --method)",
                        req.actor_id,
                        req.config_hash,
                        self.hash
                    );
                }
                return Err(Status::failed_precondition(format!(
                    "this learner trains network config {:016x}, the actor runs {:016x}: start both with the same config and --method",
                    self.hash, req.config_hash
                )));
            }
            if req.config_hash != 0 && refusing.remove(&req.actor_id).is_some() {
                tracing::info!("actor {} now runs this learner's network", req.actor_id);
            }
        }
        // Each stream may hold one encoded copy of the weights its client has not read yet:
        // their number is bounded (server.max_watchers).
        let max = escape_proto::limits::limits().max_watchers as u64;
        if self.stats.watchers.fetch_add(1, Ordering::SeqCst) >= max {
            self.stats.watchers.fetch_sub(1, Ordering::SeqCst);
            let n = self.stats.refused_watchers.fetch_add(1, Ordering::Relaxed) + 1;
            if n.is_power_of_two() {
                tracing::warn!(
                    "weights stream of actor {} refused: {max} open already (server.max_watchers); {n} refused in all",
                    req.actor_id
                );
            }
            return Err(Status::resource_exhausted(format!(
                "this learner serves {max} weights streams already (server.max_watchers): retry later, or raise the limit"
            )));
        }
        let open = Watcher(Arc::clone(&self.stats));
        let stream = tokio_stream::wrappers::WatchStream::new(self.rx.clone())
            .filter(move |w| w.version > after || (after == 0 && w.version == 0))
            .map(move |w| {
                let _open = &open;
                Ok((*w).clone())
            });
        Ok(Response::new(Box::pin(stream)))
    }

    async fn get_weights(&self, _: Request<GetWeightsRequest>) -> Result<Response<Weights>, Status> {
        Ok(Response::new((**self.rx.borrow()).clone()))
    }
}

/// The batches the prefetch task samples from the replay, in the order it sampled them
/// (blocking: None once the task has stopped).
struct Prefetched(mpsc::Receiver<(Batch, Vec<u64>)>);

/// The learner's `version` minus the mean of the versions that acted a batch's rows.
fn staleness(version: u64, acted: &[u64]) -> f64 {
    version as f64 - acted.iter().map(|&v| v as f64).sum::<f64>() / acted.len().max(1) as f64
}

impl BatchSource for Prefetched {
    fn next_batch(&mut self, version: u64) -> Option<(Batch, f64)> {
        let (b, acted) = self.0.blocking_recv()?;
        Some((b, staleness(version, &acted)))
    }
}

impl BatchSource<QueuedRows> for Prefetched {
    fn next_batch(&mut self, version: u64) -> Option<(QueuedRows, f64)> {
        let (batch, versions) = self.0.blocking_recv()?;
        let s = staleness(version, &versions);
        Some((QueuedRows { batch, versions }, s))
    }
}

/// What the learner takes from the config: its own section, PPO's (`--method ppo`) and the
/// rows of each sample request ([`Config::sample_batch`]: a SAC batch, or one PPO update's
/// rows from the queue).
#[derive(Debug, Clone)]
pub struct Sections {
    pub learner: LearnerConfig,
    pub ppo: PpoConfig,
    pub sample_batch: u64,
}

impl Sections {
    pub fn of(config: &Config) -> Self {
        Self { learner: config.learner.clone(), ppo: config.ppo.clone(), sample_batch: config.sample_batch() }
    }
}

/// The learner thread's loop, for either learner: the first weights reported on `first_tx`
/// (or why it could not start), then updates until the source ends, a stop, or
/// `max_updates`; the final checkpoint. `note` copies a learner's own figures into `stats`.
fn drive<L: crate::Learner>(
    started: Result<Learning<L>>,
    first_tx: std::sync::mpsc::Sender<Result<Weights, String>>,
    source: &mut dyn BatchSource<L::Data>,
    shutdown: &Shutdown,
    stats: &LearnerStats,
    max_updates: u64,
    note: &dyn Fn(&Learning<L>, &LearnerStats),
) -> Result<()> {
    let mut learning = match started {
        Ok(l) => {
            stats.resumed_from.store(l.updates(), Ordering::Relaxed);
            stats.updates.store(l.updates(), Ordering::Relaxed);
            let _ = first_tx.send(Ok(l.published.clone()));
            l
        }
        Err(e) => {
            let _ = first_tx.send(Err(format!("{e:#}")));
            return Ok(());
        }
    };
    *stats.started.lock().unwrap_or_else(|p| p.into_inner()) = Some(Instant::now());
    let stopped = learning.run(source, &|| shutdown.is_triggered(), &mut |l: &Learning<L>| {
        stats.updates.store(l.updates(), Ordering::Relaxed);
        stats.checkpoints.store(l.checkpoints, Ordering::Relaxed);
        stats.rate.note(l.updates());
        note(l, stats);
    });
    let failure = match stopped {
        Ok(Stopped::MaxUpdates) => {
            tracing::info!("reached --max-updates {max_updates}");
            shutdown.trigger();
            None
        }
        Ok(_) => None,
        Err(e) => {
            tracing::error!("{e:#}");
            shutdown.trigger();
            Some(e)
        }
    };
    // The last good parameters (never non-finite ones: the learners keep those out).
    learning.finish()?;
    stats.checkpoints.fetch_add(1, Ordering::Relaxed);
    match failure {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// `escape learner`: the learner of `args.method` served on `args.listen` until SIGINT or
/// SIGTERM ([`run`] on a runtime of its own); logs to stderr.
pub fn run_service(args: &LearnerArgs, config: &Config) -> Result<()> {
    use escape_proto::service;
    service::init_logs();
    service::runtime()?.block_on(async {
        let listener = service::bind(&args.listen, "escape learner").await?;
        let shutdown = Shutdown::new();
        shutdown.on_signals();
        let plan = Plan::of(config, args.method)?;
        let stats = Arc::new(LearnerStats::default());
        run(args.clone(), Sections::of(config), plan, listener, shutdown, stats).await
    })
}

/// Runs the learner of `plan` (derived from the config and `args.method` by the caller,
/// once) with the config's `sections`, until `shutdown` (or `max_updates`), serving
/// weights on `listener`.
pub async fn run(
    args: LearnerArgs,
    sections: Sections,
    plan: Plan,
    listener: TcpListener,
    shutdown: Shutdown,
    stats: Arc<LearnerStats>,
) -> Result<()> {
    if plan.method != args.method {
        anyhow::bail!("the learner's plan is for method {}, its --method is {}", plan.method, args.method);
    }
    let Plan { policy, shape, hash, method } = plan;
    let Sections { learner, ppo, sample_batch } = sections;
    // PPO asks for one update's rows at once (the queue serves them in order).
    let batch_size = sample_batch as u32;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;

    // The learner state lives on its own thread (burn is synchronous); it reports its
    // first weights before it starts.
    let (first_tx, first_rx) = std::sync::mpsc::channel::<Result<Weights, String>>();
    let ahead = if method.on_policy() { 1 } else { learner.prefetch };
    let (batch_tx, batch_rx) = mpsc::channel::<(Batch, Vec<u64>)>(ahead);
    let (weights_tx, weights_rx) = watch::channel(Arc::new(Weights::default()));
    let thread = {
        let (stats, shutdown, learner, args) =
            (Arc::clone(&stats), shutdown.clone(), learner.clone(), args.clone());
        std::thread::Builder::new().name("learner-update".into()).spawn(move || -> Result<()> {
            // Published weights go to every watcher: the version first, then the weights.
            let publish: Publish = {
                let stats = Arc::clone(&stats);
                Box::new(move |w: &Weights| {
                    stats.version.store(w.version, Ordering::Relaxed);
                    let _ = weights_tx.send(Arc::new(w.clone()));
                })
            };
            // The first weights are published as it starts, then the go-ahead: the server
            // starts on the go-ahead, and a watcher must never see the placeholder.
            let mut source = Prefetched(batch_rx);
            let max = args.max_updates;
            if method.on_policy() {
                // Every PPO update is published at once: the rows of the next one are acted
                // by it, and the lag the learner corrects for stays one update or two.
                let every_update = LearnerConfig { publish_every: 1, ..learner.clone() };
                let started =
                    PpoLearner::open(&args.out, &ppo, policy, shape, args.seed, None).and_then(|(o, _)| {
                        Learning::start(o.map(QueuedPpo::new), &args.out, &every_update, max, publish)
                    });
                drive(
                    started,
                    first_tx,
                    &mut source,
                    &shutdown,
                    &stats,
                    max,
                    &|l: &Learning<QueuedPpo>, stats| {
                        stats.stale_dropped.store(l.learner.stale_dropped, Ordering::Relaxed);
                        stats.rows_learned.store(l.learner.rows_used, Ordering::Relaxed);
                        if let Some((u, staleness)) = l.last {
                            *stats.ppo.lock().unwrap_or_else(|p| p.into_inner()) = Some(u);
                            let entropy =
                                UpdateStats { entropy: u.ppo.stats.entropy, ..UpdateStats::default() };
                            *stats.last.lock().unwrap_or_else(|p| p.into_inner()) = (entropy, staleness);
                        }
                    },
                )
            } else {
                let started = SacLearner::open(&args.out, &policy, shape, args.seed, &learner)
                    .and_then(|o| Learning::start(o, &args.out, &learner, max, publish));
                drive(
                    started,
                    first_tx,
                    &mut source,
                    &shutdown,
                    &stats,
                    max,
                    &|l: &Learning<SacLearner>, stats| {
                        stats.skipped.store(l.learner.skipped, Ordering::Relaxed);
                        stats.refused_by_learner.store(l.learner.refused, Ordering::Relaxed);
                        stats.fused_fallbacks.store(l.learner.sac.fused_fallbacks, Ordering::Relaxed);
                        if let Some(last) = l.last {
                            *stats.last.lock().unwrap_or_else(|p| p.into_inner()) = last;
                        }
                    },
                )
            }
        })?
    };
    let first = tokio::task::spawn_blocking(move || first_rx.recv())
        .await?
        .map_err(|_| anyhow::anyhow!("the learner thread ended before it started"))?;
    let first = match first {
        Ok(w) => w,
        Err(e) => {
            let _ = thread.join();
            anyhow::bail!(e);
        }
    };
    tracing::info!(
        "learner: weights version {} ({} network), serving on {}",
        first.version,
        if stats.resumed_from.load(Ordering::Relaxed) > 0 { "resumed" } else { "fresh" },
        listener.local_addr()?
    );

    // Prefetch: batches are sampled and decoded while the update thread computes.
    let prefetch = {
        let (shutdown, stats) = (shutdown.clone(), Arc::clone(&stats));
        let url = endpoint_url(&args.replay);
        tokio::spawn(async move {
            let mut backoff = Backoff::default();
            let mut warned = Instant::now() - Duration::from_secs(60);
            'connect: while !shutdown.is_triggered() {
                let connected = match escape_proto::service::endpoint(&url) {
                    Ok(e) => e.connect_timeout(Duration::from_secs(2)).connect().await,
                    Err(e) => Err(e),
                };
                let mut client = match connected {
                    Ok(ch) => ReplayClient::new(escape_proto::service::authed(ch))
                        .max_decoding_message_size(MAX_MESSAGE_BYTES),
                    Err(e) => {
                        if warned.elapsed() > Duration::from_secs(10) {
                            tracing::warn!("replay {url} unreachable ({e}); retrying");
                            warned = Instant::now();
                        }
                        tokio::select! {
                            _ = tokio::time::sleep(backoff.next_delay()) => {}
                            _ = shutdown.wait() => break,
                        }
                        continue;
                    }
                };
                tracing::info!("connected to replay {url}");
                backoff.reset();
                loop {
                    // PPO samples only once the learner has room for the rows (one waiting
                    // beside the update in hand): rows taken out of the queue early would
                    // only age. SAC prefetches `learner.prefetch` batches.
                    if method.on_policy() {
                        let room = tokio::select! {
                            r = batch_tx.reserve() => r.is_ok(),
                            _ = shutdown.wait() => break 'connect,
                        };
                        if !room {
                            break 'connect;
                        }
                    }
                    let t = Instant::now();
                    let req = SampleRequest { batch_size, timeout_ms: 2000 };
                    let r = tokio::select! {
                        r = client.sample(req) => r,
                        _ = shutdown.wait() => break 'connect,
                    };
                    stats.sample_wait_us.fetch_add(t.elapsed().as_micros() as u64, Ordering::Relaxed);
                    match r {
                        Ok(b) => {
                            let b = b.into_inner();
                            let batch = match wire::batch(&b, shape.beams, shape.actions) {
                                Ok(x) => x,
                                Err(e @ wire::SampleError::Shape { .. }) => {
                                    tracing::error!("{e}; stopping");
                                    shutdown.trigger();
                                    break 'connect;
                                }
                                Err(e) => {
                                    // One malformed answer: refused and counted; the next
                                    // may be good.
                                    let n = stats.refused_batches.fetch_add(1, Ordering::Relaxed) + 1;
                                    if n.is_power_of_two() {
                                        tracing::error!("sample refused: {e} ({n} refused in all)");
                                    }
                                    continue;
                                }
                            };
                            stats.batches.fetch_add(1, Ordering::Relaxed);
                            if batch_tx.send((batch, b.weights_version)).await.is_err() {
                                break 'connect;
                            }
                        }
                        Err(s) if s.code() == tonic::Code::DeadlineExceeded => {
                            if warned.elapsed() > Duration::from_secs(10) {
                                tracing::info!("waiting for transitions: {}", s.message());
                                warned = Instant::now();
                            }
                        }
                        Err(s) if s.code() == tonic::Code::InvalidArgument => {
                            tracing::error!("replay refused the sample request: {}", s.message());
                            shutdown.trigger();
                            break 'connect;
                        }
                        Err(s) => {
                            tracing::warn!("replay {url}: {}; reconnecting", s.message());
                            tokio::time::sleep(backoff.next_delay()).await;
                            continue 'connect;
                        }
                    }
                }
            }
            drop(batch_tx);
        })
    };

    let (health, health_svc) = tonic_health::server::health_reporter();
    health.set_serving::<LearnerServer<WeightsSvc>>().await;
    let counters = {
        let stats = Arc::clone(&stats);
        Arc::new(move || stats.counters()) as escape_proto::service::CounterFn
    };
    escape_proto::service::metrics_flag(
        args.metrics.as_deref(),
        "learner",
        counters.clone(),
        shutdown.clone(),
    )
    .await?;
    let s = shutdown.clone();
    let server = escape_proto::service::server()?
        .add_service(health_svc)
        .add_service(StatusSvc::server("learner", counters))
        .add_service(escape_proto::service::guarded(
            LearnerServer::new(WeightsSvc { rx: weights_rx, hash, stats: Arc::clone(&stats) })
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
        ))
        .serve_with_incoming_shutdown(
            escape_proto::service::incoming(listener),
            async move { s.wait().await },
        );
    let served = server.await;
    shutdown.trigger();
    let _ = prefetch.await;
    let r = tokio::task::spawn_blocking(move || thread.join()).await?;
    match r {
        Ok(r) => r?,
        Err(_) => anyhow::bail!("the learner thread panicked"),
    }
    served?;
    Ok(())
}
