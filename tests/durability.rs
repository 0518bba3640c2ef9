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

/// A small filesystem of its own (tmpfs), mounted for one test and unmounted when dropped;
/// None where this process may not mount (not root, or a container without the right).
struct SmallDisk {
    dir: tempfile::TempDir,
}

impl SmallDisk {
    fn mount(bytes: usize) -> Option<Self> {
        let dir = tempfile::tempdir().ok()?;
        let ok = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={bytes}"), "tmpfs"])
            .arg(dir.path())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        ok.then_some(Self { dir })
    }

    fn path(&self) -> &std::path::Path {
        self.dir.path()
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(self.dir.path()).status();
    }
}

/// The disk under the write-ahead log fills up: clients are told RESOURCE_EXHAUSTED naming
/// the disk, the log is left as it was (no torn entry), nothing unacknowledged is sampled,
/// and once room is made the replay restarts with no --salvage and holds every
/// acknowledged transition.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_is_a_clear_state_and_a_plain_restart_recovers() {
    let Some(disk) = SmallDisk::mount(3 << 20) else {
        eprintln!("skipped: this process cannot mount a tmpfs (needs root)");
        return;
    };
    let dir = disk.path().to_path_buf();
    // Leave about 1 MB for the log: a few hundred transitions.
    std::fs::write(dir.join("filler"), vec![7u8; 2 << 20]).unwrap();
    let port = free_port();
    let mut child = start_replay(&dir, port, &[]);
    let mut c = connect(&mut child, port, &dir).await;
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut acks = c.insert(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    let sender = tokio::spawn(async move {
        for seq in 1..2000u64 {
            let batch = (0..32).map(|i| transition((seq * 3 + i) as u8)).collect();
            if tx.send(InsertRequest { seq, transitions: batch, ..Default::default() }).await.is_err() {
                break;
            }
        }
    });
    let mut acked = 0u64;
    let refusal = loop {
        match tokio::time::timeout(Duration::from_secs(30), acks.next()).await {
            Ok(Some(Ok(a))) => acked += a.accepted as u64,
            Ok(Some(Err(status))) => break status,
            other => panic!("the stream ended without a refusal after {acked} acknowledged: {other:?}"),
        }
    };
    sender.abort();
    let log = || std::fs::read_to_string(dir.join("replay.log")).unwrap_or_default();
    assert_eq!(refusal.code(), tonic::Code::ResourceExhausted, "{refusal:?}\n{}", log());
    assert!(
        refusal.message().contains("disk") && refusal.message().contains("full"),
        "{}",
        refusal.message()
    );
    assert!(acked > 0, "nothing acknowledged before the disk filled");
    // Only what was acknowledged is in the table.
    let info = c.info(InfoRequest {}).await.unwrap().into_inner();
    assert_eq!(info.inserted, acked, "the table holds transitions the replay never acknowledged");
    let status = escape_proto::service::fetch_status(&format!("127.0.0.1:{port}"), Duration::from_secs(5))
        .await
        .unwrap();
    assert_eq!(status.counters.get("wal_disk_full"), Some(&1.0), "{:?}", status.counters);
    // The replay keeps serving while the disk is full; then it dies at the worst moment.
    child.kill().unwrap();
    child.wait().unwrap();
    // Room is made; a plain restart (no --salvage) holds every acknowledged transition.
    std::fs::remove_file(dir.join("filler")).unwrap();
    let mut child = start_replay(&dir, port, &[]);
    let mut c = connect(&mut child, port, &dir).await;
    let inserted = c.info(InfoRequest {}).await.unwrap().into_inner().inserted;
    assert!(inserted >= acked, "after the restart {inserted} held, {acked} were acknowledged:\n{}", log());
    // And it takes inserts again.
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    tx.send(InsertRequest { seq: 1, transitions: vec![transition(1)], ..Default::default() }).await.unwrap();
    let mut acks = c.insert(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    assert!(matches!(acks.next().await, Some(Ok(_))), "no insert after room was made");
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!log().contains("refusing to start"), "{}", log());
    eprintln!("disk full after {acked} acknowledged; restarted with {inserted}, 0 lost");
}
