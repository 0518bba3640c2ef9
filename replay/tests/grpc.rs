//! The replay server over real loopback gRPC: validation with named fields, the rest of a
//! batch kept, limits, sampling, the rate limiter's wait, checkpoint and restore.
#![allow(clippy::expect_used, reason = "a test's helpers state what the test needs")]

use escape_proto::service::Shutdown;
use escape_proto::v1::replay_client::ReplayClient;
use escape_proto::v1::{
    CheckpointRequest, InfoRequest, InsertRequest, Observation, SampleRequest, Transition,
    UpdatePrioritiesRequest,
};
use escape_replay::table::Layout;
use escape_replay::{ReplayCore, ReplayOptions};
use std::time::Duration;
use tokio_stream::StreamExt;

const LAYOUT: Layout = Layout { beams: 10, actions: 4 };

fn options(dir: &std::path::Path) -> ReplayOptions {
    ReplayOptions {
        config: escape_replay::ReplayConfig {
            capacity: 100,
            min_size: 2,
            samples_per_insert: 0.0,
            error_buffer: 0.0,
            prioritized: false,
            priority_exponent: 0.6,
            checkpoint_every_s: 3600,
            max_insert_batch: 16,
            wal: true,
            max_sample_batch: 64,
            salvage: false,
            queue: false,
        },
        layout: LAYOUT,
        batch: 8,
        checkpoint: Some(dir.join("replay.ckpt")),
        seed: 1,
        bounds: escape_replay::FieldBounds { reward: 100.0, target_distance: 30.0 },
    }
}

fn obs(v: u8) -> Observation {
    Observation {
        lidar_q16: vec![v; 20].into(),
        target: vec![0.5, 1.0, 0.0, 1.0, 0.0],
        mask_q8: vec![250; 4].into(),
    }
}

fn good(v: u8) -> Transition {
    Transition {
        observation: Some(obs(v)),
        action: 1,
        reward: v as f32,
        terminated: false,
        truncated: false,
        next_observation: Some(obs(v + 1)),
        weights_version: 7,
        guided: false,
        priority: 0.0,
    }
}

async fn start(options: ReplayOptions) -> (String, Shutdown, tokio::task::JoinHandle<()>) {
    let (_, addr, shutdown, task) = start_core(options).await;
    (addr, shutdown, task)
}

/// As [`start`], keeping the core (its counters) too.
async fn start_core(
    options: ReplayOptions,
) -> (std::sync::Arc<ReplayCore>, String, Shutdown, tokio::task::JoinHandle<()>) {
    let core = ReplayCore::start(options).unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = format!("http://{}", listener.local_addr().unwrap());
    let shutdown = Shutdown::new();
    let task = {
        let (core, s) = (std::sync::Arc::clone(&core), shutdown.clone());
        tokio::spawn(async move { escape_replay::serve(core, listener, s).await.unwrap() })
    };
    (core, addr, shutdown, task)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_transitions_are_named_the_rest_kept_and_the_server_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let (addr, shutdown, task) = start(options(dir.path())).await;
    let mut c = ReplayClient::connect(addr.clone()).await.unwrap();

    let mut short = good(3);
    short.observation.as_mut().unwrap().lidar_q16 = vec![0u8; 19].into();
    let mut nan = good(4);
    nan.next_observation.as_mut().unwrap().target[2] = f32::NAN;
    let mut action = good(5);
    action.action = 9;
    let mut reward = good(6);
    reward.reward = f32::INFINITY;
    let mut missing = good(7);
    missing.observation = None;
    let batch = vec![good(1), short, nan, action, reward, missing, good(2)];
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(InsertRequest { seq: 11, transitions: batch, ..Default::default() }).await.unwrap();
    let mut acks = c.insert(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    let ack = acks.next().await.unwrap().unwrap();
    assert_eq!((ack.seq, ack.accepted, ack.table_size), (11, 2, 2));
    let fields: Vec<(u32, &str)> = ack.rejected.iter().map(|r| (r.index, r.field.as_str())).collect();
    assert_eq!(
        fields,
        vec![
            (1, "transitions[1].observation.lidar_q16"),
            (2, "transitions[2].next_observation.target[2]"),
            (3, "transitions[3].action"),
            (4, "transitions[4].reward"),
            (5, "transitions[5].observation"),
        ]
    );
    assert!(ack.rejected[0].reason.contains("19 bytes, want 20"), "{}", ack.rejected[0].reason);

    // A second batch on the same stream goes on being served.
    // The guide's choices and step-limit cuts travel with each transition and are counted.
    let flagged = Transition { guided: true, truncated: true, ..good(8) };
    tx.send(InsertRequest { seq: 12, transitions: vec![flagged], ..Default::default() }).await.unwrap();
    let ack = acks.next().await.unwrap().unwrap();
    assert_eq!((ack.seq, ack.accepted, ack.table_size), (12, 1, 3));

    // Too many transitions in one request: INVALID_ARGUMENT naming the limit; the server lives.
    let (tx2, rx2) = tokio::sync::mpsc::channel(1);
    tx2.send(InsertRequest { seq: 1, transitions: (0..17).map(good).collect(), ..Default::default() })
        .await
        .unwrap();
    let mut acks2 = c.insert(tokio_stream::wrappers::ReceiverStream::new(rx2)).await.unwrap().into_inner();
    let e = acks2.next().await.unwrap().unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().contains("max_insert_batch"), "{}", e.message());

    // Samples: bad sizes refused, a good one served from what was kept.
    let e = c.sample(SampleRequest { batch_size: 0, timeout_ms: 100 }).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    let b = c.sample(SampleRequest { batch_size: 8, timeout_ms: 100 }).await.unwrap().into_inner();
    assert_eq!((b.size, b.beams, b.actions, b.table_size), (8, 10, 4, 3));
    assert_eq!(b.lidar_q16.len(), 8 * 20);
    for r in &b.reward {
        assert!([1.0, 2.0, 8.0].contains(r), "only accepted transitions are sampled: {r}");
    }
    assert!(b.weights_version.iter().all(|&v| v == 7));
    let e = c
        .update_priorities(UpdatePrioritiesRequest { keys: vec![0, 1], priorities: vec![1.0] })
        .await
        .unwrap_err();
    assert!(e.message().contains("1 values for 2 keys"), "{}", e.message());

    let info = c.info(InfoRequest {}).await.unwrap().into_inner();
    assert_eq!((info.size, info.inserted, info.rejected, info.sampled), (3, 3, 5, 8));
    assert_eq!((info.guided_inserted, info.truncated_inserted), (1, 1), "only the flagged one, counted once");

    // Checkpoint, stop, start again from it: the same items.
    let ck = c.checkpoint(CheckpointRequest {}).await.unwrap().into_inner();
    assert_eq!(ck.items, 3);
    drop(tx);
    shutdown.trigger();
    task.await.unwrap();
    let (addr, shutdown, task) = start(options(dir.path())).await;
    let mut c = ReplayClient::connect(addr).await.unwrap();
    let info = c.info(InfoRequest {}).await.unwrap().into_inner();
    assert_eq!((info.size, info.inserted, info.sampled), (3, 3, 8), "restored with the limiter's counters");
    // Each acknowledged batch and each answered sample was timed (the histograms of /metrics).
    use escape_proto::service::{REPLAY_INSERT_SECONDS, REPLAY_SAMPLE_SECONDS, prometheus_text};
    assert!(REPLAY_INSERT_SECONDS.count() >= 2 && REPLAY_SAMPLE_SECONDS.count() >= 1);
    let text = prometheus_text("replay", &vec![]);
    assert!(text.contains("# TYPE escape_replay_insert_seconds histogram"), "{text}");
    shutdown.trigger();
    task.await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_rate_limiter_holds_samples_until_inserts_come() {
    let dir = tempfile::tempdir().unwrap();
    let mut o = options(dir.path());
    o.config.samples_per_insert = 2.0;
    o.config.error_buffer = 8.0;
    o.checkpoint = None;
    let (addr, shutdown, task) = start(o).await;
    let mut c = ReplayClient::connect(addr.clone()).await.unwrap();
    // A checkpoint asked of a replay without a path: the caller's precondition, named.
    let e = c.checkpoint(CheckpointRequest {}).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition);
    assert!(e.message().contains("no --checkpoint path"), "{}", e.message());
    // Nothing in the table: the sample times out with what it was waiting for.
    let e = c.sample(SampleRequest { batch_size: 4, timeout_ms: 200 }).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::DeadlineExceeded);
    assert!(e.message().contains("holds 0 of min_size 2"), "{}", e.message());
    // A sample bigger than the band could ever allow is refused at once.
    let e = c.sample(SampleRequest { batch_size: 15, timeout_ms: 200 }).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    // A waiting sample is served as soon as inserts arrive.
    let mut c2 = c.clone();
    let waiting =
        tokio::spawn(async move { c2.sample(SampleRequest { batch_size: 4, timeout_ms: 5000 }).await });
    tokio::time::sleep(Duration::from_millis(200)).await;
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(InsertRequest { seq: 1, transitions: (0..4).map(good).collect(), ..Default::default() })
        .await
        .unwrap();
    let mut acks = c.insert(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    assert_eq!(acks.next().await.unwrap().unwrap().accepted, 4);
    let b = waiting.await.unwrap().unwrap().into_inner();
    assert_eq!(b.size, 4);
    // Inserts wait when the learner is behind: 4 x 2 - 4 = 4; each insert adds 2 up to
    // 2 x 2 + 8 = 12, so 4 more inserts go in and the 5th waits.
    tx.send(InsertRequest { seq: 2, transitions: (0..5).map(good).collect(), ..Default::default() })
        .await
        .unwrap();
    let blocked = tokio::time::timeout(Duration::from_millis(400), acks.next()).await;
    assert!(blocked.is_err(), "the insert waits for samples");
    c.sample(SampleRequest { batch_size: 4, timeout_ms: 1000 }).await.unwrap();
    let ack = tokio::time::timeout(Duration::from_secs(3), acks.next()).await.unwrap().unwrap().unwrap();
    assert_eq!((ack.seq, ack.accepted), (2, 5));
    let info = c.info(InfoRequest {}).await.unwrap().into_inner();
    assert!(info.insert_blocked_seconds > 0.2, "{}", info.insert_blocked_seconds);
    drop(tx);
    shutdown.trigger();
    task.await.unwrap();
}

/// Inserts `batch` on a fresh stream; the first answer.
async fn insert_once(
    c: &mut ReplayClient<tonic::transport::Channel>,
    req: InsertRequest,
) -> Result<escape_proto::v1::InsertAck, tonic::Status> {
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    tx.send(req).await.unwrap();
    let mut acks = c.insert(tokio_stream::wrappers::ReceiverStream::new(rx)).await?.into_inner();
    let r = acks.next().await.expect("an answer");
    drop(tx);
    r
}

/// The replay stopped as a crash stops it: the serve task aborted before its final
/// checkpoint, then the ticker.
async fn crash(task: tokio::task::JoinHandle<()>, shutdown: &Shutdown) {
    task.abort();
    let _ = task.await;
    shutdown.trigger();
}

/// A replay started on `options`, and a client connected to it.
async fn connected(
    options: ReplayOptions,
) -> (
    std::sync::Arc<ReplayCore>,
    ReplayClient<tonic::transport::Channel>,
    Shutdown,
    tokio::task::JoinHandle<()>,
) {
    let (core, addr, shutdown, task) = start_core(options).await;
    (core, ReplayClient::connect(addr).await.unwrap(), shutdown, task)
}

fn counter(core: &ReplayCore, name: &str) -> f64 {
    core.counters().into_iter().find(|(n, _)| n == name).map_or(f64::NAN, |(_, v)| v)
}

/// Finite but absurd numbers (what the simulator cannot produce) are rejected, naming the
/// field, and counted for the actor that sent them; a batch of another lidar is refused as
/// a whole; requests too large are INVALID_ARGUMENT and the server goes on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn absurd_values_foreign_layouts_and_huge_requests_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (core, addr, shutdown, task) = start_core(options(dir.path())).await;
    let mut c = ReplayClient::connect(addr).await.unwrap();

    let mut big_reward = good(1);
    big_reward.reward = 3e38;
    let mut negative = good(2);
    negative.reward = -3e38;
    let mut far = good(3);
    far.observation.as_mut().unwrap().target[0] = 3e38;
    let mut sine = good(4);
    sine.next_observation.as_mut().unwrap().target[4] = 7.0;
    let batch = vec![big_reward, negative, far, sine, good(5)];
    let ack =
        insert_once(&mut c, InsertRequest { seq: 1, transitions: batch, actor_id: 5, ..Default::default() })
            .await
            .unwrap();
    let fields: Vec<&str> = ack.rejected.iter().map(|r| r.field.as_str()).collect();
    assert_eq!(
        fields,
        [
            "transitions[0].reward",
            "transitions[1].reward",
            "transitions[2].observation.target[0]",
            "transitions[3].next_observation.target[4]"
        ]
    );
    assert!(ack.rejected[0].reason.contains("outside -100..=100"), "{}", ack.rejected[0].reason);
    assert_eq!(ack.accepted, 1);
    assert_eq!(counter(&core, "rejected_by_actor{actor=\"5\"}"), 4.0);
    assert_eq!(counter(&core, "rejected"), 4.0);

    // An actor of another lidar (12 beams for this replay's 10): refused at the door, both
    // layouts named.
    let mut other = good(6);
    other.observation.as_mut().unwrap().lidar_q16 = vec![1u8; 24].into();
    other.next_observation.as_mut().unwrap().lidar_q16 = vec![1u8; 24].into();
    let e = insert_once(
        &mut c,
        InsertRequest { seq: 1, transitions: vec![other.clone(), other], ..Default::default() },
    )
    .await
    .unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition, "{e:?}");
    assert!(
        e.message().contains("stores 10 lidar beams") && e.message().contains("has 12 lidar beams"),
        "{}",
        e.message()
    );

    // Sample requests beyond replay.max_sample_batch (here the ratio is off, so the limiter
    // alone would allow any size).
    for n in [u32::MAX, 1_000_000, 65] {
        let e = c.sample(SampleRequest { batch_size: n, timeout_ms: 100 }).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().contains("max_sample_batch"), "{}", e.message());
    }

    // An insert message over the 64 MiB limit: INVALID_ARGUMENT, not a silent end.
    let mut huge = good(7);
    huge.observation.as_mut().unwrap().lidar_q16 = vec![0u8; 65 << 20].into();
    let e = insert_once(&mut c, InsertRequest { seq: 1, transitions: vec![huge], ..Default::default() })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
    assert!(counter(&core, "refused_requests") >= 5.0);
    // Still serving.
    let ack = insert_once(&mut c, InsertRequest { seq: 1, transitions: vec![good(8)], ..Default::default() })
        .await
        .unwrap();
    assert_eq!(ack.accepted, 1);
    let t = std::time::Instant::now();
    while counter(&core, "actors_connected") != 0.0 {
        assert!(
            t.elapsed() < Duration::from_secs(5),
            "every stream above has ended: {}",
            counter(&core, "actors_connected")
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    shutdown.trigger();
    task.await.unwrap();
}

/// Writes 20 acknowledged batches of 4 into the log and stops without a checkpoint (a
/// crash): the serve task is aborted before its final checkpoint.
async fn crash_with_a_log(dir: &std::path::Path) {
    let (core, addr, shutdown, task) = start_core(options(dir)).await;
    let mut c = ReplayClient::connect(addr).await.unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel(32);
    let mut acks = c.insert(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    for seq in 1..=20u64 {
        let transitions = (0..4).map(|i| good((seq * 4 + i) as u8 % 200)).collect();
        tx.send(InsertRequest { seq, transitions, ..Default::default() }).await.unwrap();
        assert_eq!(acks.next().await.unwrap().unwrap().seq, seq);
    }
    crash(task, &shutdown).await;
    drop((tx, acks, c, core));
    tokio::time::sleep(Duration::from_millis(1200)).await;
}

/// Offsets of the log's entries (magic b"EWAL").
fn entries(log: &[u8]) -> Vec<usize> {
    (0..log.len() - 3).filter(|&i| &log[i..i + 4] == b"EWAL").collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_damaged_log_stops_the_replay_unless_salvaged_and_a_torn_tail_does_not() {
    let dir = tempfile::tempdir().unwrap();
    crash_with_a_log(dir.path()).await;
    let log_path = dir.path().join("replay.ckpt.wal");
    let clean = std::fs::read(&log_path).unwrap();
    let at = entries(&clean);
    assert_eq!(at.len(), 20, "one entry per acknowledged batch");

    // A torn tail (the last entry cut short): a normal restart with 19 batches.
    std::fs::write(&log_path, &clean[..clean.len() - 7]).unwrap();
    let core = ReplayCore::start(options(dir.path())).unwrap();
    assert_eq!(core.info().size, 76);
    drop(core);

    // One flipped byte inside entry 5 of 20: refused, naming the file, the offset and what
    // is at stake; the file left as it was.
    let mut bad = clean.clone();
    bad[at[4] + 40] ^= 0x5a;
    std::fs::write(&log_path, &bad).unwrap();
    let e = match ReplayCore::start(options(dir.path())) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("a damaged log must not start"),
    };
    assert!(e.contains("replay.ckpt.wal"), "{e}");
    assert!(e.contains(&format!("from offset {}", at[4])), "{e}");
    assert!(e.contains("15 intact entries (60 acknowledged transitions)"), "{e}");
    assert!(e.contains("--salvage"), "{e}");
    assert_eq!(std::fs::read(&log_path).unwrap(), bad, "the evidence is kept");

    // Salvaged: the damaged bytes kept, the 19 intact batches restored, the log
    // emptied by a checkpoint of them.
    let mut o = options(dir.path());
    o.config.salvage = true;
    let core = ReplayCore::start(o.clone()).unwrap();
    assert_eq!(core.info().size, 76);
    let copies: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with("replay.ckpt.wal.corrupt-"))
        .collect();
    assert_eq!(copies.len(), 1);
    // Only the damaged stretch is kept (a salvage must work on a disk without room for a
    // second copy of the log): entry 5, up to where entry 6 begins.
    assert_eq!(std::fs::read(copies[0].path()).unwrap(), bad[at[4]..at[5]]);
    assert_eq!(std::fs::metadata(&log_path).unwrap().len(), 0);
    drop(core);
    // And a restart after it starts normally from the checkpoint.
    assert_eq!(ReplayCore::start(options(dir.path())).unwrap().info().size, 76);
}

/// A replay restarted after a crash, with the ratio on, takes inserts at once: the samples
/// made after its last checkpoint are known from the mark it writes every second.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restarted_replay_takes_inserts_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let mut o = options(dir.path());
    (o.config.samples_per_insert, o.config.error_buffer, o.config.min_size) = (4.0, 16.0, 4);
    let (core, mut c, shutdown, task) = connected(o.clone()).await;
    // Inserts and samples in step, as actors and a learner would: 40 inserts, 160 samples.
    for k in 0..10u64 {
        let ack = insert_once(
            &mut c,
            InsertRequest { seq: k + 1, transitions: (0..4).map(good).collect(), ..Default::default() },
        )
        .await
        .unwrap();
        assert_eq!(ack.accepted, 4);
        for _ in 0..2 {
            c.sample(SampleRequest { batch_size: 8, timeout_ms: 2000 }).await.unwrap();
        }
    }
    tokio::time::sleep(Duration::from_millis(2500)).await; // the mark is written every second
    crash(task, &shutdown).await;
    drop((core, c));
    let (core, mut c, shutdown, task) = connected(o).await;
    assert_eq!(core.info().sampled, 160, "the samples after the last checkpoint are known");
    let t = std::time::Instant::now();
    let ack = tokio::time::timeout(
        Duration::from_secs(5),
        insert_once(
            &mut c,
            InsertRequest { seq: 1, transitions: (0..4).map(good).collect(), ..Default::default() },
        ),
    )
    .await
    .expect("acknowledged within 5 s of the restart")
    .unwrap();
    assert_eq!(ack.accepted, 4);
    assert!(t.elapsed() < Duration::from_secs(1), "{:?}", t.elapsed());
    shutdown.trigger();
    task.await.unwrap();
}

/// A queue (`replay.queue`, for PPO across processes): each item sampled once, in the
/// order it came; an insert into a full queue waits until a sample makes room; a replay
/// killed and restarted serves what it had not served yet, nothing acknowledged lost.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_queue_serves_each_item_once_in_order_holds_inserts_back_and_survives_a_kill() {
    let dir = tempfile::tempdir().unwrap();
    let mut o = options(dir.path());
    (o.config.queue, o.config.capacity, o.batch) = (true, 12, 4);
    let rewards = |b: &escape_proto::v1::SampleBatch| b.reward.iter().map(|&r| r as u8).collect::<Vec<u8>>();
    let (core, mut c, shutdown, task) = connected(o.clone()).await;
    let ack = insert_once(
        &mut c,
        InsertRequest { seq: 1, transitions: (0..12).map(good).collect(), ..Default::default() },
    )
    .await
    .unwrap();
    assert_eq!(ack.accepted, 12);
    // Full: the next insert waits (the actors are held back) ...
    let mut c2 = c.clone();
    let late = tokio::spawn(async move {
        insert_once(&mut c2, InsertRequest { seq: 2, transitions: vec![good(12)], ..Default::default() })
            .await
    });
    tokio::time::sleep(Duration::from_millis(400)).await;
    assert!(!late.is_finished(), "an insert into a full queue waits");
    // ... until a sample takes the oldest four, in order, each once.
    let b = c.sample(SampleRequest { batch_size: 4, timeout_ms: 2000 }).await.unwrap().into_inner();
    assert_eq!((rewards(&b), b.keys.clone()), (vec![0, 1, 2, 3], vec![0, 1, 2, 3]));
    assert_eq!(late.await.unwrap().unwrap().accepted, 1);
    let b = c.sample(SampleRequest { batch_size: 4, timeout_ms: 2000 }).await.unwrap().into_inner();
    assert_eq!(rewards(&b), vec![4, 5, 6, 7]);
    // Five wait: a sample of six is not served, and says why; one larger than the queue
    // is refused at once.
    let e = c.sample(SampleRequest { batch_size: 6, timeout_ms: 200 }).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::DeadlineExceeded);
    assert!(e.message().contains("the queue holds 5 waiting"), "{}", e.message());
    let e = c.sample(SampleRequest { batch_size: 13, timeout_ms: 200 }).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert!(e.message().contains("replay.capacity"), "{}", e.message());
    let info = c.info(InfoRequest {}).await.unwrap().into_inner();
    assert_eq!((info.capacity, info.size, info.inserted, info.sampled), (12, 5, 13, 8));
    assert_eq!(counter(&core, "queue"), 1.0);
    // Killed (no final checkpoint: the log holds the inserts, the mark the samples).
    tokio::time::sleep(Duration::from_millis(2500)).await; // the mark is written every second
    crash(task, &shutdown).await;
    drop((core, c));
    let (core, mut c, shutdown, task) = connected(o).await;
    assert_eq!((core.info().sampled, core.info().size), (8, 5), "restored: eight served, five waiting");
    let b = c.sample(SampleRequest { batch_size: 5, timeout_ms: 2000 }).await.unwrap().into_inner();
    assert_eq!(rewards(&b), vec![8, 9, 10, 11, 12], "what was not served yet, in order");
    assert_eq!(counter(&core, "queue_skipped"), 0.0);
    shutdown.trigger();
    task.await.unwrap();
}
