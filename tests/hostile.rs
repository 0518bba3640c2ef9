//! The learner (a real `escape learner` process) against peers that misbehave: a replay of
//! this test's own (an independent tonic server, not escape's) that answers Sample with
//! malformed batches among good ones, 2,000 weights streams that never read, and 400
//! connections that never speak. The learner refuses and counts the bad batches and goes on
//! updating on the good ones; the streams beyond `server.max_watchers` are refused; the silent
//! connections are closed; its memory stays within a bound.

mod common;
use common::free_port;

use escape_proto::v1::replay_server::{Replay, ReplayServer};
use escape_proto::v1::{
    CheckpointRequest, CheckpointResponse, InfoRequest, InsertAck, InsertRequest, ReplayInfo, SampleBatch,
    SampleRequest, UpdatePrioritiesRequest, UpdatePrioritiesResponse, WatchRequest,
};
use std::io::Read;
use std::pin::Pin;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};
use tonic::{Request, Response, Status, Streaming};

/// A replay that answers every Sample with the next of a cycle: four good batches, then
/// each kind of malformed one.
struct FakeReplay {
    beams: usize,
    actions: usize,
    served: AtomicU64,
}

impl FakeReplay {
    fn good(&self, n: usize) -> SampleBatch {
        let (b, a) = (self.beams, self.actions);
        SampleBatch {
            size: n as u32,
            beams: b as u32,
            actions: a as u32,
            lidar_q16: (0..n * b * 2).map(|i| (i % 251) as u8).collect::<Vec<u8>>().into(),
            next_lidar_q16: (0..n * b * 2).map(|i| (i % 241) as u8).collect::<Vec<u8>>().into(),
            target: (0..n * 5).map(|i| (i % 5) as f32 * 0.2).collect(),
            next_target: (0..n * 5).map(|i| (i % 5) as f32 * 0.2).collect(),
            mask_q8: vec![250u8; n * a].into(),
            next_mask_q8: vec![250u8; n * a].into(),
            action: (0..n).map(|i| (i % a) as u8).collect::<Vec<u8>>().into(),
            reward: (0..n).map(|i| if i % 10 == 0 { 1.0 } else { -0.01 }).collect(),
            terminated: (0..n).map(|i| (i % 10 == 0) as u8).collect::<Vec<u8>>().into(),
            weights_version: vec![0; n],
            keys: (0..n as u64).collect(),
            probability: vec![1.0 / n as f64; n],
            table_size: 10_000,
        }
    }
}

type AckStream = Pin<Box<dyn tokio_stream::Stream<Item = Result<InsertAck, Status>> + Send>>;

#[tonic::async_trait]
impl Replay for FakeReplay {
    type InsertStream = AckStream;

    async fn insert(&self, _: Request<Streaming<InsertRequest>>) -> Result<Response<AckStream>, Status> {
        Err(Status::unimplemented("a fake replay"))
    }

    async fn sample(&self, req: Request<SampleRequest>) -> Result<Response<SampleBatch>, Status> {
        let n = req.into_inner().batch_size as usize;
        let k = self.served.fetch_add(1, Ordering::Relaxed) % 8;
        let mut b = self.good(n);
        match k {
            4 => b = SampleBatch { size: 0, beams: b.beams, actions: b.actions, ..Default::default() },
            5 => b.action = vec![42u8.max(self.actions as u8); n].into(), // past the table
            6 => b.action = vec![255u8; n].into(),
            7 => b.reward.truncate(n / 2), // lengths that disagree
            _ => {}
        }
        Ok(Response::new(b))
    }

    async fn update_priorities(
        &self,
        _: Request<UpdatePrioritiesRequest>,
    ) -> Result<Response<UpdatePrioritiesResponse>, Status> {
        Ok(Response::new(UpdatePrioritiesResponse::default()))
    }

    async fn info(&self, _: Request<InfoRequest>) -> Result<Response<ReplayInfo>, Status> {
        Ok(Response::new(ReplayInfo::default()))
    }

    async fn checkpoint(
        &self,
        _: Request<CheckpointRequest>,
    ) -> Result<Response<CheckpointResponse>, Status> {
        Err(Status::unimplemented("a fake replay"))
    }
}

fn rss_kb(pid: u32) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        })
        .unwrap_or(0)
}

struct Killed(Child);
impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

async fn counters(addr: &str) -> std::collections::HashMap<String, f64> {
    escape_proto::service::fetch_status(addr, Duration::from_secs(5))
        .await
        .map(|s| s.counters)
        .unwrap_or_default()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_learner_survives_bad_batches_streams_that_never_read_and_silent_connections() {
    let config = escape_config::Config::default();
    let shape = escape_config::shape_of(&config);
    let fake = FakeReplay { beams: shape.beams, actions: shape.actions, served: AtomicU64::new(0) };
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let replay_addr = listener.local_addr().unwrap();
    tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(ReplayServer::new(fake).max_encoding_message_size(64 << 20))
            .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)),
    );
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let addr = format!("127.0.0.1:{port}");
    let log_path = dir.path().join("learner.log");
    let child = Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(["learner", "--replay", &replay_addr.to_string(), "--listen", &addr, "--out"])
        .arg(dir.path().join("run"))
        // Keepalive pings every second: a live client answers them, so only the silent
        // connections below go idle.
        .args(["--set", "server.idle_timeout_s=2", "--set", "server.keepalive_s=1"])
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log_path).unwrap())
        .spawn()
        .unwrap();
    let pid = child.id();
    let mut child = Killed(child);
    let log = || std::fs::read_to_string(&log_path).unwrap_or_default();

    // Bad batches refused and counted; updates go on with the good ones.
    let deadline = Instant::now() + Duration::from_secs(90);
    let c = loop {
        let c = counters(&addr).await;
        if c.get("updates").copied().unwrap_or(0.0) >= 40.0
            && c.get("refused_batches").copied().unwrap_or(0.0) >= 20.0
        {
            break c;
        }
        assert!(child.0.try_wait().unwrap().is_none(), "the learner exited:\n{}", log());
        assert!(Instant::now() < deadline, "no updates and refusals in 90 s: {c:?}\n{}", log());
        tokio::time::sleep(Duration::from_millis(300)).await;
    };
    eprintln!("updates {} with {} batches refused", c["updates"], c["refused_batches"]);
    assert_eq!(c.get("skipped_updates"), Some(&0.0), "{c:?}");
    let text = log();
    for what in ["the batch is empty", "outside the 42 actions", "has 128 values"] {
        assert!(text.contains(what), "no refusal saying {what:?} logged:\n{text}");
    }
    assert!(!text.contains("panicked"), "{text}");

    // 2,000 weights streams that never read, 100 on each of 20 connections.
    let rss_before = rss_kb(pid);
    let mut held = Vec::new();
    let (mut opened, mut refused) = (0, 0);
    for _ in 0..20 {
        let ch = escape_proto::service::endpoint(&addr).unwrap().connect().await.unwrap();
        for i in 0..100 {
            let mut client = escape_proto::v1::learner_client::LearnerClient::new(ch.clone())
                .max_decoding_message_size(64 << 20);
            match client.watch_weights(WatchRequest { after_version: 0, config_hash: 0, actor_id: i }).await {
                Ok(stream) => {
                    opened += 1;
                    held.push(stream); // never read
                }
                Err(s) => {
                    assert_eq!(s.code(), tonic::Code::ResourceExhausted, "{s:?}");
                    refused += 1;
                }
            }
        }
    }
    tokio::time::sleep(Duration::from_secs(3)).await;
    let rss_streams = rss_kb(pid);
    let c = counters(&addr).await;
    eprintln!(
        "2,000 never-reading streams: {opened} opened, {refused} refused; learner RSS {} -> {} MB",
        rss_before / 1024,
        rss_streams / 1024
    );
    assert_eq!(opened, 256, "server.max_watchers is 256");
    assert_eq!(c.get("refused_watchers"), Some(&(refused as f64)), "{c:?}");
    assert!(
        rss_streams < rss_before + 256 * 1024,
        "2,000 streams grew the learner from {} to {} MB",
        rss_before / 1024,
        rss_streams / 1024
    );
    drop(held);

    // 400 connections that never send a byte: closed after server.idle_timeout_s.
    let rss_silent = silent_connections_are_closed(&addr, pid, "learner").await;
    assert!(rss_silent < rss_before + 256 * 1024, "the learner grew to {} MB", rss_silent / 1024);
    // Still alive and updating.
    let updates = counters(&addr).await["updates"];
    tokio::time::sleep(Duration::from_secs(2)).await;
    let later = counters(&addr).await;
    assert!(later["updates"] > updates, "the learner stopped updating: {later:?}\n{}", log());
    assert!(child.0.try_wait().unwrap().is_none(), "the learner exited:\n{}", log());
}

/// Opens 400 connections to `addr` that never send a byte and waits for the server to close
/// each (server.idle_timeout_s, 2 s in these tests); checks the count in its status and
/// returns the process's RSS (kB) afterwards.
async fn silent_connections_are_closed(addr: &str, pid: u32, role: &str) -> u64 {
    let before = counters(addr).await.get("idle_connections_closed").copied().unwrap_or(0.0);
    let mut silent: Vec<std::net::TcpStream> =
        (0..400).map(|_| std::net::TcpStream::connect(addr).unwrap()).collect();
    let t = Instant::now();
    let mut closed = 0;
    for s in &mut silent {
        s.set_read_timeout(Some(Duration::from_secs(15))).unwrap();
        let mut b = [0u8; 64];
        // The server's HTTP/2 preface may come first; then the end of the connection.
        loop {
            match s.read(&mut b) {
                Ok(0) | Err(_) => break,
                Ok(_) => continue,
            }
        }
        closed += 1;
    }
    let waited = t.elapsed();
    assert!(waited < Duration::from_secs(15), "{role}: the silent connections were not closed in 15 s");
    assert_eq!(closed, 400);
    let c = counters(addr).await;
    let now = c.get("idle_connections_closed").copied().unwrap_or(0.0);
    assert!(now - before >= 400.0, "{role}: {c:?}");
    let rss = rss_kb(pid);
    eprintln!(
        "{role}: 400 silent connections closed in {:.1} s; RSS {} MB",
        waited.as_secs_f64(),
        rss / 1024
    );
    rss
}

/// The replay and the policy server keep the same limits: 400 silent connections are closed,
/// the process stays up and within a bound.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_replay_and_serve_close_silent_connections_too() {
    let dir = tempfile::tempdir().unwrap();
    let set = ["--set", "server.idle_timeout_s=2", "--set", "server.keepalive_s=1"];
    for role in ["replay", "serve"] {
        let port = free_port();
        let addr = format!("127.0.0.1:{port}");
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_escape"));
        cmd.arg(role).args(["--listen", &addr]).args(set);
        if role == "replay" {
            cmd.arg("--checkpoint").arg(dir.path().join("replay.ckpt"));
        }
        let log_path = dir.path().join(format!("{role}.log"));
        let child =
            cmd.stdout(Stdio::null()).stderr(std::fs::File::create(&log_path).unwrap()).spawn().unwrap();
        let pid = child.id();
        let mut child = Killed(child);
        let deadline = Instant::now() + Duration::from_secs(60);
        while escape_proto::service::fetch_status(&addr, Duration::from_secs(2)).await.is_err() {
            assert!(
                child.0.try_wait().unwrap().is_none(),
                "{role} exited:\n{}",
                std::fs::read_to_string(&log_path).unwrap_or_default()
            );
            assert!(Instant::now() < deadline, "{role} did not come up in 60 s");
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        let before = rss_kb(pid);
        let after = silent_connections_are_closed(&addr, pid, role).await;
        assert!(after < before + 128 * 1024, "{role} grew from {} to {} MB", before / 1024, after / 1024);
        assert!(child.0.try_wait().unwrap().is_none(), "{role} exited");
    }
}
