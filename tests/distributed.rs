//! The distributed trainer as real processes on loopback: `escape replay`, `escape learner`
//! and two `escape actor`s. Transitions flow, the learner updates, weights reach the actors
//! with rising versions, checkpoints are written; then the faults: an actor killed with
//! SIGKILL (the other goes on), the replay restarted (it comes back from its checkpoint with
//! everything it acknowledged, actors reconnect), the learner killed with SIGKILL and
//! restarted (it resumes at its checkpointed step, not zero).

mod common;
use common::free_port;

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const SMALL: &[&str] = &[
    "--set",
    "replay.min_size=300",
    "--set",
    "policy.batch=64",
    "--set",
    "replay.checkpoint_every_s=2",
    "--set",
    "learner.checkpoint_every_s=2",
    "--set",
    "learner.publish_every=5",
    "--set",
    "actor.envs=4",
    "--set",
    "actor.send_batch=32",
];

struct Proc {
    name: String,
    child: Child,
}

impl Proc {
    fn start(name: &str, args: &[String], log: &Path) -> Self {
        let file = std::fs::File::create(log.join(format!("{name}.log"))).unwrap();
        let child = Command::new(env!("CARGO_BIN_EXE_escape"))
            .args(SMALL)
            .args(args)
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(file)
            .spawn()
            .unwrap();
        Self { name: name.into(), child }
    }

    fn signal(&self, sig: &str) {
        let ok = Command::new("kill").args([sig, &self.child.id().to_string()]).status().unwrap().success();
        assert!(ok, "kill {sig} {}", self.name);
    }

    /// SIGTERM, then the exit status (must be a clean exit within `secs`).
    fn stop(mut self, secs: u64, log: &Path) {
        self.signal("-TERM");
        let t = Instant::now();
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                assert!(s.success(), "{} exited with {s}:\n{}", self.name, tail(log, &self.name));
                return;
            }
            assert!(t.elapsed().as_secs() < secs, "{} did not stop within {secs} s", self.name);
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// The exit status, which must come within `secs`: `why` says what it would mean if not.
    fn exit_within(&mut self, secs: u64, why: &str, log: &Path) -> std::process::ExitStatus {
        let t = Instant::now();
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                return s;
            }
            assert!(t.elapsed().as_secs() < secs, "{why}:\n{}", tail(log, &self.name));
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    fn kill9(mut self) {
        self.signal("-KILL");
        let _ = self.child.wait();
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn tail(log: &Path, name: &str) -> String {
    let s = std::fs::read_to_string(log.join(format!("{name}.log"))).unwrap_or_default();
    s.lines().rev().take(20).collect::<Vec<_>>().into_iter().rev().collect::<Vec<_>>().join("\n")
}

/// The counters of the service at `port`, or None if it does not answer.
fn status(port: u16) -> Option<serde_json::Value> {
    let out = Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(["status", "--json", &format!("127.0.0.1:{port}")])
        .stderr(Stdio::null())
        .output()
        .ok()?;
    if !out.status.success() {
        return None;
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).ok()?;
    Some(v["counters"].clone())
}

fn counter(port: u16, name: &str) -> Option<f64> {
    status(port).and_then(|c| c[name].as_f64())
}

/// Polls `f` until it gives Some, for at most `secs`.
fn wait_for<T>(secs: u64, what: &str, logs: &Path, mut f: impl FnMut() -> Option<T>) -> T {
    let t = Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        if t.elapsed().as_secs() >= secs {
            let logs: Vec<String> = ["replay", "learner", "learner2", "actor0", "actor1"]
                .iter()
                .map(|n| format!("--- {n}:\n{}", tail(logs, n)))
                .collect();
            panic!("timed out after {secs} s waiting for {what}\n{}", logs.join("\n"));
        }
        std::thread::sleep(Duration::from_millis(250));
    }
}

fn s(v: &[&str]) -> Vec<String> {
    v.iter().map(|x| x.to_string()).collect()
}

#[test]
fn replay_learner_and_actors_train_and_survive_faults() {
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path();
    let (rp, lp, a0p, a1p) = (free_port(), free_port(), free_port(), free_port());
    let run = dir.path().join("run");
    let replay_args = s(&[
        "replay",
        "--listen",
        &rp.to_string(),
        "--checkpoint",
        run.join("replay.ckpt").to_str().unwrap(),
    ]);
    let learner_args = s(&[
        "learner",
        "--replay",
        &format!("127.0.0.1:{rp}"),
        "--listen",
        &lp.to_string(),
        "--out",
        run.to_str().unwrap(),
    ]);
    let actor_args = |id: u32, port: u16| {
        s(&[
            "actor",
            "--replay",
            &format!("127.0.0.1:{rp}"),
            "--learner",
            &format!("127.0.0.1:{lp}"),
            "--id",
            &id.to_string(),
            "--listen",
            &port.to_string(),
        ])
    };
    // Actors first: they wait for the servers with backoff.
    let a0 = Proc::start("actor0", &actor_args(0, a0p), logs);
    let a1 = Proc::start("actor1", &actor_args(1, a1p), logs);
    let replay = Proc::start("replay", &replay_args, logs);
    let learner = Proc::start("learner", &learner_args, logs);

    // 1. Transitions flow, the learner updates, new weights reach both actors.
    // (Both actors' transitions acknowledged too: under load the learner may reach 20
    // updates on one actor's data while the rate limiter still holds the other's first batch.)
    wait_for(180, "learner updates, new weights and acknowledged transitions at both actors", logs, || {
        let updates = counter(lp, "updates")?;
        let v0 = counter(a0p, "weights_version")?;
        let v1 = counter(a1p, "weights_version")?;
        let acked = counter(a0p, "transitions_acked")?.min(counter(a1p, "transitions_acked")?);
        (updates >= 20.0 && v0 >= 5.0 && v1 >= 5.0 && acked > 0.0).then_some(())
    });
    let acked0 = counter(a0p, "transitions_acked").unwrap();
    assert!(acked0 > 0.0);
    wait_for(30, "learner and replay checkpoints", logs, || {
        (run.join("learner.ckpt").exists()
            && run.join("actor.weights").exists()
            && run.join("replay.ckpt").exists())
        .then_some(())
    });

    // 1b. `escape eval --follow` evaluates the learner's weights as they come.
    let csv = dir.path().join("follow.csv");
    let follow = Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(["eval", "--follow", &format!("127.0.0.1:{lp}"), "--per-category", "1", "--threads", "1"])
        .args(["--follow-csv", csv.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let follow = Proc { name: "follow".into(), child: follow };
    wait_for(120, "a row of eval --follow", logs, || {
        let text = std::fs::read_to_string(&csv).ok()?;
        (text.lines().count() >= 2).then_some(())
    });
    let pid = follow.child.id();
    follow.signal("-TERM");
    let mut f = follow;
    let out =
        std::mem::replace(&mut f.child, Command::new("true").spawn().unwrap()).wait_with_output().unwrap();
    assert!(out.status.success(), "eval --follow (pid {pid}) exited with {}", out.status);
    let table = String::from_utf8_lossy(&out.stdout);
    let row = table.lines().nth(2).expect("a Table I row");
    let version: u64 = row.trim_start_matches("| ").split(' ').next().unwrap().parse().unwrap();
    assert!(version > 0, "{table}");
    assert_eq!(row.matches('|').count(), 9, "version, five categories, total and SPL: {row}");

    // 1c. The follower as the cluster's clock: a scene set, sampled, an evaluation at most
    // every 3 s, and a target every version meets (0, 0): the first one is recorded with
    // its weights and config, and its status says which; the rows are the set's layout.
    let set = dir.path().join("set");
    let o = Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(["scenarios", "families", "--family", "pocket,doorway", "--count", "2", "--suite", "--out"])
        .arg(&set)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let timed = dir.path().join("timed");
    std::fs::create_dir_all(&timed).unwrap();
    let tcsv = timed.join("ttq.csv");
    let fp = free_port();
    let follow = Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(["eval", "--follow", &format!("127.0.0.1:{lp}"), "--per-category", "1", "--threads", "1"])
        .args(["--scenarios", set.to_str().unwrap(), "--policy-mode", "sample", "--every", "3"])
        .args(["--target", "0,0", "--listen", &fp.to_string(), "--follow-csv", tcsv.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(logs.join("timed.log")).unwrap())
        .spawn()
        .unwrap();
    let follow = Proc { name: "timed".into(), child: follow };
    let rows = wait_for(180, "two rows of the timed follower", logs, || {
        let text = std::fs::read_to_string(&tcsv).ok()?;
        let rows: Vec<String> = text.lines().skip(1).map(String::from).collect();
        (rows.len() >= 2).then_some(rows)
    });
    let text = std::fs::read_to_string(&tcsv).unwrap();
    assert_eq!(
        text.lines().next().unwrap(),
        "unix_seconds,received_unix_seconds,weights_version,set,mode,episodes,success,spl,groups"
    );
    let fields = |r: &str| r.split(',').map(String::from).collect::<Vec<_>>();
    let (a, b) = (fields(&rows[0]), fields(&rows[1]));
    assert_eq!(a[4], "sampled@1", "sampled at T = 1: {a:?}");
    assert!(a[5].parse::<usize>().unwrap() >= 2, "an episode of each family at least: {a:?}");
    assert!(a[8].contains("pocket=") && a[8].contains("doorway="), "each family's success: {a:?}");
    let (ra, rb): (u64, u64) = (a[1].parse().unwrap(), b[1].parse().unwrap());
    assert!(rb >= ra + 3, "--every 3: evaluations started at {ra} and {rb}");
    assert!(b[2].parse::<u64>().unwrap() > a[2].parse::<u64>().unwrap(), "newer versions: {a:?} {b:?}");
    let reached = std::fs::read_to_string(timed.join("target/reached.txt")).unwrap();
    assert!(
        reached.starts_with(&format!("version={} received={ra} ", a[2])),
        "the first row's version: {reached}"
    );
    assert!(timed.join("target/actor.weights").exists() && timed.join("target/config.toml").exists());
    assert_eq!(counter(fp, "target_version").unwrap(), a[2].parse::<f64>().unwrap());
    follow.stop(30, logs);
    // The same CSV for the test set's Table I rows: refused, naming the layout.
    let o = Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(["eval", "--follow", &format!("127.0.0.1:{lp}"), "--follow-csv", tcsv.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("another layout"), "{err}");

    // 2. SIGKILL actor 0: actor 1 goes on.
    let acked0 = counter(a0p, "transitions_acked").unwrap();
    a0.kill9();
    let before = counter(a1p, "transitions_acked").unwrap();
    wait_for(60, "actor 1 going on after actor 0 died", logs, || {
        (counter(a1p, "transitions_acked")? > before + 64.0).then_some(())
    });

    // 3. Restart the replay: everything acknowledged before it stopped is back.
    replay.stop(30, logs);
    let acked1 = counter(a1p, "transitions_acked").unwrap();
    let replay = Proc::start("replay", &replay_args, logs);
    let size = wait_for(60, "the replay back", logs, || counter(rp, "size"));
    assert!(
        size >= acked0 + acked1,
        "restored {size} transitions, but {acked0} + {acked1} were acknowledged"
    );
    wait_for(60, "actor 1 reconnecting to the new replay", logs, || {
        (counter(a1p, "transitions_acked")? > acked1 + 64.0).then_some(())
    });

    // 4. SIGKILL the learner after a checkpoint, start it again: it resumes, not from zero.
    wait_for(30, "a learner checkpoint", logs, || (counter(lp, "checkpoints")? >= 2.0).then_some(()));
    let updates = counter(lp, "updates").unwrap();
    let published = counter(lp, "weights_version").unwrap();
    // Every update of the default network on the CPU took the fused passes.
    assert_eq!(counter(lp, "fused_fallbacks"), Some(0.0), "learner:\n{}", tail(logs, "learner"));
    learner.kill9();
    let held = counter(a1p, "weights_version").unwrap();
    let learner = Proc::start("learner2", &learner_args, logs);
    let resumed = wait_for(120, "the learner back", logs, || counter(lp, "resumed_from"));
    assert!(resumed > 0.0 && resumed <= updates, "resumed from update {resumed}, it had done {updates}");
    // No version issued twice: the resumed learner's versions start above every one the
    // killed learner published (the durable mark), and the actor takes them at once.
    let first = counter(lp, "weights_version").unwrap();
    assert!(
        first > published.max(held),
        "the resumed learner publishes version {first}, the killed one had published {published} (actor 1 held {held})"
    );
    wait_for(120, "the resumed learner's weights at actor 1", logs, || {
        (counter(a1p, "weights_version")? > published.max(held)).then_some(())
    });

    // 5. Clean shutdown on SIGTERM, each with a final checkpoint.
    let a1_steps = counter(a1p, "env_steps").unwrap();
    assert!(a1_steps > 0.0);
    a1.stop(30, logs);
    learner.stop(60, logs);
    replay.stop(30, logs);
    let replay_log = std::fs::read_to_string(logs.join("replay.log")).unwrap();
    assert!(replay_log.contains("final checkpoint"), "{replay_log}");
    let learner_log = std::fs::read_to_string(logs.join("learner2.log")).unwrap();
    assert!(learner_log.contains("final checkpoint"), "{learner_log}");
}

#[test]
fn a_deadlocking_rate_limiter_is_refused_at_start() {
    let out = Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(["replay", "--set", "replay.error_buffer=50", "--checkpoint", "none", "--listen", "0"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("replay.error_buffer") && err.contains("error_buffer >= 136"), "{err}");
}

#[test]
fn an_actor_of_another_lidar_is_refused_at_its_first_insert() {
    // The replay is told 360 beams, the learner and the actor the default 500: the actor's
    // first insert is refused with both layouts named and it exits non-zero, instead of
    // having every transition rejected for ever.
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path();
    let (rp, lp) = (free_port(), free_port());
    let _replay = Proc::start(
        "replay",
        &s(&["replay", "--set", "lidar.beams=360", "--listen", &rp.to_string(), "--checkpoint", "none"]),
        logs,
    );
    let _learner = Proc::start(
        "learner",
        &s(&[
            "learner",
            "--replay",
            &format!("127.0.0.1:{rp}"),
            "--listen",
            &lp.to_string(),
            "--out",
            dir.path().join("run").to_str().unwrap(),
        ]),
        logs,
    );
    let mut actor = Proc::start(
        "actor0",
        &s(&[
            "actor",
            "--categories",
            "simple",
            "--replay",
            &format!("127.0.0.1:{rp}"),
            "--learner",
            &format!("127.0.0.1:{lp}"),
        ]),
        logs,
    );
    let status = actor.exit_within(240, "the actor kept running", logs);
    assert!(!status.success(), "exit status {status}");
    let log = tail(logs, "actor0");
    assert!(log.contains("stores 360 lidar beams") && log.contains("has 500 lidar beams"), "{log}");
    assert!(counter(rp, "refused_requests").unwrap() >= 1.0);
    assert_eq!(counter(rp, "rejected"), Some(0.0), "refused as a whole, not transition by transition");
    // An undecodable Insert from an independent client (grpcio): INVALID_ARGUMENT, counted.
    if Command::new("python3").args(["-c", "import grpc"]).status().is_ok_and(|s| s.success()) {
        let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/raw_insert.py");
        let o = Command::new("python3").arg(script).arg(format!("127.0.0.1:{rp}")).output().unwrap();
        let out = String::from_utf8_lossy(&o.stdout);
        assert!(o.status.success(), "{out}{}", String::from_utf8_lossy(&o.stderr));
        assert!(out.contains("INVALID_ARGUMENT") && out.contains("InsertRequest"), "{out}");
        assert!(counter(rp, "undecodable_requests").unwrap() >= 1.0);
    } else {
        assert!(
            std::env::var("CI").is_err(),
            "CI: grpcio is missing (pip install -r eval/tests/requirements.txt)"
        );
        eprintln!(
            "skipped the undecodable insert: no grpcio for python3 (pip install -r eval/tests/requirements.txt)"
        );
    }
}

#[test]
fn an_actor_given_weights_of_another_network_says_so_and_stops() {
    // The learner trains a smaller network (policy.d_model=32) than the actor's config: the
    // actor must not freeze quietly. It logs the two config hashes and exits non-zero, and
    // the learner's and the replay's status show it as refusing.
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path();
    let (rp, lp) = (free_port(), free_port());
    let _replay =
        Proc::start("replay", &s(&["replay", "--listen", &rp.to_string(), "--checkpoint", "none"]), logs);
    let _learner = Proc::start(
        "learner",
        &s(&[
            "learner",
            "--set",
            "policy.d_model=32",
            "--replay",
            &format!("127.0.0.1:{rp}"),
            "--listen",
            &lp.to_string(),
            "--out",
            dir.path().join("run").to_str().unwrap(),
        ]),
        logs,
    );
    let mut actor = Proc::start(
        "actor0",
        &s(&["actor", "--replay", &format!("127.0.0.1:{rp}"), "--learner", &format!("127.0.0.1:{lp}")]),
        logs,
    );
    let t = Instant::now();
    let status = actor.exit_within(60, "the actor kept running on weights it cannot use", logs);
    assert!(!status.success());
    let log = tail(logs, "actor0");
    assert!(log.contains("network config") && log.contains("same config"), "{log}");
    eprintln!(
        "the actor stopped after {:.1} s: {}",
        t.elapsed().as_secs_f64(),
        log.lines().rev().find(|l| l.contains("network config")).unwrap_or("")
    );
    assert_eq!(counter(lp, "actors_refusing"), Some(1.0), "learner:\n{}", tail(logs, "learner"));
    assert!(tail(logs, "learner").contains("actor 0 runs network config"), "{}", tail(logs, "learner"));
    assert_eq!(counter(rp, "actors_refusing"), Some(1.0), "replay:\n{}", tail(logs, "replay"));
    assert_eq!(counter(rp, "refusals_reported"), Some(1.0));
    assert!(
        tail(logs, "replay").contains("actor 0 refuses the learner's weights"),
        "{}",
        tail(logs, "replay")
    );
}

#[test]
fn tls_mutual_tls_and_scoped_tokens_on_every_role() {
    // `escape certs --token` writes a CA, certificates and tokens; a replay, a learner (full
    // token), an actor and an evaluator (the actors' token, scope `actor`) and a policy
    // server, all with TLS, mutual TLS and tokens, train, evaluate and answer. An independent client (grpcio) against each
    // server: TLS + client certificate + token answered; plaintext no answer; no or a wrong
    // token UNAUTHENTICATED; no client certificate refused; health open; the actors' token
    // refused (PERMISSION_DENIED) on the replay's Checkpoint. `escape status` needs TLS and
    // the token; an actor without a token stops with the reason.
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path();
    let certs = dir.path().join("certs");
    let c = certs.to_str().unwrap();
    let made = Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(["certs", "--out", c, "--hosts", "localhost,127.0.0.1", "--token"])
        .output()
        .unwrap();
    assert!(made.status.success(), "{}", String::from_utf8_lossy(&made.stderr));
    let again = Command::new(env!("CARGO_BIN_EXE_escape")).args(["certs", "--out", c]).output().unwrap();
    assert!(!again.status.success() && String::from_utf8_lossy(&again.stderr).contains("--force"));
    let first_token = |f: &str| -> String {
        let text = std::fs::read_to_string(certs.join(f)).unwrap();
        let line = text.lines().find(|l| !l.starts_with('#')).unwrap().to_string();
        line.split_whitespace().next().unwrap().to_string()
    };
    let (full, actor_token) = (first_token("token"), first_token("actor-token"));
    let tls = |token: &str| -> Vec<String> {
        s(&[
            "--tls-cert",
            &format!("{c}/server.pem"),
            "--tls-key",
            &format!("{c}/server-key.pem"),
            "--tls-ca",
            &format!("{c}/ca.pem"),
            "--tls-client-ca",
            &format!("{c}/ca.pem"),
            "--token-file",
            &format!("{c}/{token}"),
        ])
    };
    let (rp, lp, ap, sp) = (free_port(), free_port(), free_port(), free_port());
    let with = |token: &str, v: &[&str]| -> Vec<String> { tls(token).into_iter().chain(s(v)).collect() };
    let _replay = Proc::start(
        "replay",
        &with("token", &["replay", "--listen", &rp.to_string(), "--checkpoint", "none"]),
        logs,
    );
    let run = dir.path().join("run");
    let _learner = Proc::start(
        "learner",
        &with(
            "token",
            &[
                "learner",
                "--replay",
                &format!("localhost:{rp}"),
                "--listen",
                &lp.to_string(),
                "--out",
                run.to_str().unwrap(),
            ],
        ),
        logs,
    );
    let _actor = Proc::start(
        "actor0",
        &with(
            "actor-token",
            &[
                "actor",
                "--categories",
                "simple",
                "--replay",
                &format!("localhost:{rp}"),
                "--learner",
                &format!("127.0.0.1:{lp}"),
                "--listen",
                &ap.to_string(),
            ],
        ),
        logs,
    );
    let _serve = Proc::start("serve", &with("token", &["serve", "--listen", &sp.to_string()]), logs);
    let ep = free_port();
    let follow_csv = dir.path().join("follow.csv");
    let _evaluator = Proc::start(
        "evaluator",
        &with(
            "actor-token",
            &[
                "eval",
                "--follow",
                &format!("localhost:{lp}"),
                "--follow-csv",
                follow_csv.to_str().unwrap(),
                "--per-category",
                "1",
                "--threads",
                "1",
                "--listen",
                &ep.to_string(),
            ],
        ),
        logs,
    );
    let status_tls = |port: u16, token: &str, name: &str| -> Option<f64> {
        let out = Command::new(env!("CARGO_BIN_EXE_escape"))
            .args(tls(token))
            .args(["status", "--json", &format!("localhost:{port}")])
            .stderr(Stdio::null())
            .output()
            .ok()?;
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).ok()?;
        v["counters"][name].as_f64()
    };
    wait_for(240, "updates with TLS and tokens on every role", logs, || {
        (status_tls(lp, "token", "updates")? >= 5.0).then_some(())
    });
    assert_eq!(status_tls(rp, "token", "tls"), Some(2.0), "the replay serves mutual TLS");
    assert!(
        status_tls(ap, "actor-token", "transitions_acked").unwrap() > 0.0,
        "the actor's token may insert"
    );
    wait_for(180, "the evaluator (the actors' token) to evaluate a version", logs, || {
        (status_tls(ep, "actor-token", "versions_evaluated")? >= 1.0).then_some(())
    });
    assert_eq!(status(rp), None, "escape status in plaintext must get no answer");
    if Command::new("python3").args(["-c", "import grpc"]).status().is_ok_and(|s| s.success()) {
        let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/tls_client.py");
        for (port, method, token, extra) in [
            (
                rp,
                "/escape.v1.Replay/Info",
                &full,
                vec!["--actor-token", &actor_token, "--full-only", "/escape.v1.Replay/Checkpoint"],
            ),
            (lp, "/escape.v1.Learner/GetWeights", &full, vec!["--actor-token", &actor_token]),
            (ap, "/escape.v1.StatusService/GetStatus", &actor_token, vec![]),
            (sp, "/escape.v1.Policy/Info", &full, vec!["--actor-token", &actor_token]),
            (ep, "/escape.v1.StatusService/GetStatus", &actor_token, vec![]),
        ] {
            let o = Command::new("python3")
                .args([script, &format!("127.0.0.1:{port}"), method, "--certs", c, "--token", token])
                .args(extra)
                .output()
                .unwrap();
            let out = String::from_utf8_lossy(&o.stdout);
            assert!(o.status.success(), "{method}: {out}{}", String::from_utf8_lossy(&o.stderr));
        }
        assert!(status_tls(rp, "token", "unauthenticated_requests").unwrap() >= 2.0);
        assert!(status_tls(rp, "token", "permission_denied_requests").unwrap() >= 1.0);
    } else {
        assert!(
            std::env::var("CI").is_err(),
            "CI: grpcio is missing (pip install -r eval/tests/requirements.txt)"
        );
    }
    // An actor with TLS but without a token: stops, saying why.
    let tls_only: Vec<String> = tls("token").into_iter().take(8).collect();
    let mut stranger = Proc::start(
        "actor1",
        &tls_only
            .into_iter()
            .chain(s(&[
                "actor",
                "--id",
                "9",
                "--replay",
                &format!("localhost:{rp}"),
                "--learner",
                &format!("localhost:{lp}"),
            ]))
            .collect::<Vec<_>>(),
        logs,
    );
    let code = stranger.exit_within(60, "an actor without the token kept running", logs);
    assert!(!code.success());
    assert!(tail(logs, "actor1").contains("bearer token"), "{}", tail(logs, "actor1"));
}
