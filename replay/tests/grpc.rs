//! The replay server over real loopback gRPC: validation with named fields, the rest of a
//! batch kept, limits, sampling, the rate limiter's wait, checkpoint and restore.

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
        layout: LAYOUT,
        capacity: 100,
        min_size: 2,
        samples_per_insert: 0.0,
        error_buffer: 0.0,
        batch: 8,
        prioritized: false,
        priority_exponent: 0.6,
        checkpoint: Some(dir.join("replay.ckpt")),
        checkpoint_every: Duration::from_secs(3600),
        seed: 1,
        max_insert_batch: 16,
        wal: true,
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
    let core = ReplayCore::start(options).unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = format!("http://{}", listener.local_addr().unwrap());
    let shutdown = Shutdown::new();
    let s = shutdown.clone();
    let task = tokio::spawn(async move {
        escape_replay::serve(core, listener, s).await.unwrap();
    });
    (addr, shutdown, task)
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
    o.samples_per_insert = 2.0;
    o.error_buffer = 8.0;
    o.checkpoint = None;
    let (addr, shutdown, task) = start(o).await;
    let mut c = ReplayClient::connect(addr.clone()).await.unwrap();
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
