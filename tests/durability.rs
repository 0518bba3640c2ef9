//! Acknowledged means durable: `escape replay` (a real process, with its write-ahead log)
//! is killed with SIGKILL at random moments while a client streams inserts and counts the
//! acknowledgements; each restart must hold at least every transition acknowledged before
//! the kill. A corrupted checkpoint is refused, naming the file.

mod common;
use common::free_port;

use escape_proto::v1::replay_client::ReplayClient;
use escape_proto::v1::{InfoRequest, InsertRequest, Observation, Transition};
use rand::{Rng, SeedableRng};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use tokio_stream::StreamExt;

fn transition(v: u8) -> Transition {
    let obs = |v: u8| Observation {
        lidar_q16: vec![v; 1000].into(),
        target: vec![0.5, 1.0, 0.0, 1.0, 0.0],
        mask_q8: vec![250; 42].into(),
    };
    Transition {
        observation: Some(obs(v)),
        action: 3,
        reward: v as f32 * 0.01,
        terminated: false,
        truncated: false,
        next_observation: Some(obs(v.wrapping_add(1))),
        weights_version: 1,
        guided: false,
        priority: 0.0,
    }
}

fn start_replay(dir: &std::path::Path, port: u16, extra: &[&str]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(["replay", "--listen", &format!("127.0.0.1:{port}"), "--checkpoint"])
        .arg(dir.join("replay.ckpt"))
        // Checkpoints rarely: what survives a kill is the log's doing.
        .args(["--set", "replay.checkpoint_every_s=3600", "--set", "replay.samples_per_insert=0"])
        .args(extra)
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(std::fs::OpenOptions::new().create(true).append(true).open(dir.join("replay.log")).unwrap())
        .spawn()
        .unwrap()
}

/// Connects to the replay the test started, failing at once (with its log) if it exited.
async fn connect(
    child: &mut Child,
    port: u16,
    dir: &std::path::Path,
) -> ReplayClient<tonic::transport::Channel> {
    let log = || std::fs::read_to_string(dir.join("replay.log")).unwrap_or_default();
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        if let Ok(c) = ReplayClient::connect(format!("http://127.0.0.1:{port}")).await {
            return c.max_decoding_message_size(64 << 20).max_encoding_message_size(64 << 20);
        }
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the replay exited ({status}) before it listened on {port}:\n{}", log());
        }
        assert!(Instant::now() < deadline, "the replay did not come up on {port} in 60 s:\n{}", log());
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_9_at_random_moments_loses_no_acknowledged_transition() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
    let mut acked_total = 0u64;
    for round in 0..3 {
        let port = free_port();
        let mut child = start_replay(dir.path(), port, &[]);
        let mut c = connect(&mut child, port, dir.path()).await;
        let before = c.info(InfoRequest {}).await.unwrap().into_inner().inserted;
        assert!(
            before >= acked_total,
            "round {round}: the restarted replay has {before} transitions inserted, {acked_total} were acknowledged:\n{}",
            std::fs::read_to_string(dir.path().join("replay.log")).unwrap_or_default()
        );
        // Stream batches of 64 with up to 32 in flight, counting acknowledgements, and kill
        // the process at a random moment.
        let (tx, rx) = tokio::sync::mpsc::channel(32);
        let mut acks = c.insert(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
        let kill_after = Duration::from_millis(rng.random_range(150..600));
        let sender = tokio::spawn(async move {
            for seq in 1..u64::MAX {
                let batch = (0..64).map(|i| transition((seq * 7 + i) as u8)).collect();
                if tx.send(InsertRequest { seq, transitions: batch, ..Default::default() }).await.is_err() {
                    break;
                }
            }
        });
        let t = Instant::now();
        let mut acked_now = 0u64;
        loop {
            let left = kill_after.saturating_sub(t.elapsed());
            if left.is_zero() {
                break;
            }
            match tokio::time::timeout(left, acks.next()).await {
                Ok(Some(Ok(a))) => acked_now += a.accepted as u64,
                Ok(_) => panic!("round {round}: the insert stream ended"),
                Err(_) => break,
            }
        }
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        sender.abort();
        assert!(acked_now > 0, "round {round}: nothing acknowledged in {kill_after:?}");
        acked_total = before.max(acked_total) + acked_now;
        eprintln!("round {round}: {acked_now} acknowledged in {kill_after:?}, then SIGKILL");
    }
    let port = free_port();
    let mut child = start_replay(dir.path(), port, &[]);
    let size =
        connect(&mut child, port, dir.path()).await.info(InfoRequest {}).await.unwrap().into_inner().inserted;
    child.kill().unwrap();
    child.wait().unwrap();
    let log = std::fs::read_to_string(dir.path().join("replay.log")).unwrap_or_default();
    assert!(
        size >= acked_total,
        "after 3 kills the replay has {size} inserted, {acked_total} were acknowledged:\n{log}"
    );
    assert!(log.contains("write-ahead log"), "the restarts replayed the log:\n{log}");
    eprintln!("after 3 x SIGKILL: {size} transitions held, {acked_total} acknowledged, 0 lost");

    // A checkpoint with flipped bytes is refused by name, never loaded.
    let port = free_port();
    let mut child = start_replay(dir.path(), port, &[]);
    connect(&mut child, port, dir.path()).await;
    Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    assert!(child.wait().unwrap().success());
    let ckpt = dir.path().join("replay.ckpt");
    let mut bytes = std::fs::read(&ckpt).unwrap();
    let n = bytes.len();
    for k in 0..64 {
        bytes[200 + (k * 7919) % (n - 300)] ^= 0x5a;
    }
    std::fs::write(&ckpt, &bytes).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(["replay", "--listen", &format!("127.0.0.1:{port}"), "--checkpoint"])
        .arg(&ckpt)
        .output()
        .unwrap();
    assert!(!out.status.success(), "a corrupt checkpoint was loaded");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("replay.ckpt") && err.contains("corrupt"), "{err}");
}
