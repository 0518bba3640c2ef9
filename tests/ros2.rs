//! `escape ros2` against an independent DDS implementation: the real binary on a DDS domain
//! of its own, driven from Python by Eclipse Cyclone DDS (tests/ros2_peer.py) with the ROS 2
//! wire names; every Twist it answers is checked against what a real `escape serve` answers
//! over gRPC for the same scan and target. Then `escape ros2 sim` drives the node through
//! evaluation episodes and its outcomes are compared with `escape eval`'s.
//!
//! Needs `python3 -c 'import cyclonedds'` (eval/tests/requirements.txt, installed by
//! .ci/run); without it the test says so and passes, except under CI=true where it fails.

mod common;
use common::free_port;

use escape_proto::v1::policy_client::PolicyClient;
use escape_proto::v1::{ActMode, ActRequest, LaserScan, Pose2D};
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

struct Proc(Child);
impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn cyclone() -> bool {
    let ok = Command::new("python3").args(["-c", "import cyclonedds"]).status().is_ok_and(|s| s.success());
    if !ok {
        assert!(
            std::env::var("CI").is_err(),
            "CI: the cyclonedds Python package is missing (pip install -r eval/tests/requirements.txt)"
        );
        eprintln!("skipped: no cyclonedds for python3 (pip install -r eval/tests/requirements.txt)");
    }
    ok
}

/// A DDS domain no other test (or run) on this machine uses at the same time.
fn domain(offset: u16) -> u16 {
    20 + ((std::process::id() as u16).wrapping_mul(7) + offset) % 200
}

fn node(domain: u16, log: &std::path::Path, extra: &[&str]) -> Proc {
    Proc(
        Command::new(env!("CARGO_BIN_EXE_escape"))
            .args(["ros2", "--mode", "greedy", "--domain-id", &domain.to_string()])
            .args(extra)
            .env_remove("ESCAPE_CONFIG")
            .env_remove("RUST_LOG")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(log).unwrap())
            .spawn()
            .unwrap(),
    )
}

fn stop(mut p: Proc) -> std::process::ExitStatus {
    let pid = p.0.id().to_string();
    assert!(Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    let t = Instant::now();
    loop {
        if let Some(s) = p.0.try_wait().unwrap() {
            return s;
        }
        assert!(t.elapsed() < Duration::from_secs(20), "escape ros2 did not stop on SIGTERM");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn range(v: &serde_json::Value) -> f32 {
    match v.as_str() {
        Some("inf") => f32::INFINITY,
        Some(_) => f32::NAN,
        None => v.as_f64().unwrap() as f32,
    }
}

/// The goal in the robot's frame, computed here (not with the node's code).
fn target(odom: &[f64], goal: &[f64]) -> Pose2D {
    let (dx, dy) = (goal[0] - odom[0], goal[1] - odom[1]);
    let (s, c) = odom[2].sin_cos();
    let mut yaw = (goal[2] - odom[2]).rem_euclid(std::f64::consts::TAU);
    if yaw > std::f64::consts::PI {
        yaw -= std::f64::consts::TAU;
    }
    Pose2D { x: (c * dx + s * dy) as f32, y: (-s * dx + c * dy) as f32, theta: yaw as f32 }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cyclone_dds_peer_gets_the_twists_escape_serve_answers() {
    if !cyclone() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = domain(0);
    let log = dir.path().join("node.log");
    let metrics = free_port();
    // No latency on either side: the answer then depends on the scan and the target only,
    // not on the command the node holds (its `previous`, which this comparison cannot send).
    let node = node(d, &log, &["--use-sim-time", "--hold-latency", "0", "--metrics", &metrics.to_string()]);
    let port = free_port();
    let _serve = Proc(
        Command::new(env!("CARGO_BIN_EXE_escape"))
            .args(["serve", "--mode", "greedy", "--hold-latency", "0", "--listen", &port.to_string()])
            .env_remove("ESCAPE_CONFIG")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let out = dir.path().join("peer.json");
    let mut peer = Proc(
        Command::new("python3")
            .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/ros2_peer.py"))
            .args([&d.to_string(), out.to_str().unwrap()])
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap(),
    );
    let mut lines = BufReader::new(peer.0.stdout.take().unwrap()).lines();
    let ready = tokio::task::spawn_blocking(move || {
        let first = lines.next();
        (first, lines)
    });
    let (first, mut lines) =
        tokio::time::timeout(Duration::from_secs(120), ready).await.expect("peer timed out").unwrap();
    let node_log = || std::fs::read_to_string(&log).unwrap_or_default();
    assert_eq!(
        first.and_then(Result::ok).as_deref(),
        Some("READY"),
        "the peer failed; node log:\n{}",
        node_log()
    );

    let mut client = {
        let t = Instant::now();
        loop {
            if let Ok(c) = PolicyClient::connect(format!("http://127.0.0.1:{port}")).await {
                break c;
            }
            assert!(t.elapsed() < Duration::from_secs(30), "escape serve did not come up");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    };
    let got: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let cases = got["cases"].as_array().unwrap();
    let (mut rooms, mut goals, mut layouts) = (0, 0, std::collections::BTreeSet::new());
    for (i, c) in cases.iter().enumerate() {
        let twist: Vec<f64> =
            c["twist"].as_array().map_or(vec![], |t| t.iter().map(|v| v.as_f64().unwrap()).collect());
        let status = &c["status"];
        match c["kind"].as_str().unwrap() {
            "room" => {
                rooms += 1;
                let ranges: Vec<f32> = c["ranges"].as_array().unwrap().iter().map(range).collect();
                layouts.insert(ranges.len());
                let f = |k: &str| c[k].as_f64().unwrap() as f32;
                let v = |k: &str| -> Vec<f64> {
                    c[k].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
                };
                let req = ActRequest {
                    scan: Some(LaserScan {
                        angle_min: f("angle_min"),
                        angle_max: 0.0,
                        angle_increment: f("angle_increment"),
                        range_min: f("range_min"),
                        range_max: f("range_max"),
                        ranges,
                        time_increment: 0.0,
                    }),
                    target: Some(target(&v("odom"), &v("goal"))),
                    mode: ActMode::Greedy as i32,
                    ..Default::default()
                };
                let want = client.act(req).await.unwrap().into_inner();
                assert_eq!(status["state"], "acting", "case {i}: {status}");
                assert_eq!(status["action"].as_u64(), Some(want.action as u64), "case {i}: {status}");
                assert_eq!(
                    (twist[0], twist[1]),
                    (want.linear_x as f64, want.angular_z as f64),
                    "case {i}: the Twist is not serve's answer"
                );
                assert_eq!((twist[2], twist[3]), (0.0, 0.0), "case {i}: only linear.x and angular.z are set");
                assert_eq!(
                    status["masked"].as_u64(),
                    Some(want.mask.iter().filter(|m| **m <= 0.0).count() as u64)
                );
            }
            "masked" => {
                assert_eq!((twist[0], twist[1]), (0.0, 0.0));
                assert_eq!(status["state"], "all_masked", "{status}");
            }
            "map_goal" => {
                // Refused (no TF for 'map'); the node kept driving to the previous goal.
                assert_eq!(status["state"], "acting", "{status}");
                assert!(status["goal"]["x"].as_f64().unwrap().abs() <= 2.0, "{status}");
            }
            "goal" => {
                // Accepted at once, named by its stamp, kept in odom as sent.
                assert_eq!(status["state"], "new_goal", "{status}");
                let g = c["goal"].as_array().unwrap();
                assert!(
                    (status["goal"]["x"].as_f64().unwrap() - g[0].as_f64().unwrap()).abs() < 1e-9,
                    "{status}"
                );
                goals += 1;
            }
            "goal_refused" => {
                assert_eq!(status["state"], "goal_refused", "{status}");
                assert!(status["detail"].as_str().unwrap().contains("'map'"), "{status}");
            }
            k => panic!("unknown case {k}"),
        }
    }
    assert_eq!((rooms, goals), (40, 5));
    assert_eq!(layouts.len(), 4, "four lidar layouts: {layouts:?}");

    // The node's counters as Prometheus metrics.
    let page = {
        use std::io::{Read, Write};
        let mut s = std::net::TcpStream::connect(("127.0.0.1", metrics)).unwrap();
        s.write_all(b"GET /metrics HTTP/1.1\r\nhost: x\r\n\r\n").unwrap();
        let mut page = String::new();
        s.read_to_string(&mut page).unwrap();
        page
    };
    let value = |name: &str| -> f64 {
        let line = page
            .lines()
            .find(|l| l.starts_with(&format!("{name} ")))
            .unwrap_or_else(|| panic!("no {name}:\n{page}"));
        line.split_whitespace().nth(1).unwrap().parse().unwrap()
    };
    assert_eq!(value("escape_ros2_actions_total"), 41.0, "40 rooms and the map-goal case");
    assert_eq!(value("escape_ros2_all_masked_total"), 1.0);
    assert_eq!(value("escape_ros2_refused_goals_total"), 1.0);
    assert_eq!(value("escape_ros2_requests_total"), 42.0, "every interval went through serve's act");

    // SIGTERM: a clean exit after a zero Twist and a "shutdown" status the peer sees.
    let status = stop(node);
    assert!(status.success(), "escape ros2 exited with {status}:\n{}", node_log());
    let seen = tokio::task::spawn_blocking(move || lines.next()).await.unwrap();
    assert_eq!(seen.and_then(Result::ok).as_deref(), Some("SHUTDOWN-SEEN"), "node log:\n{}", node_log());
    let text = node_log();
    assert!(text.contains("goal in frame 'map'"), "the refused goal is logged:\n{text}");
    assert!(text.contains("refused_goals 1"), "and counted:\n{text}");
}

/// `escape ros2 sim ARGS` against a node on a fresh domain, then `escape eval` of the
/// shipped checkpoint greedy on the same episodes (`EVAL_ARGS`); both JSON reports and the
/// sim's stdout. `dir` keeps the node's log and the files.
/// The node's flags for the simulator's own robot (`--base masked`, what eval's default
/// base is): the ideal base's mask (each speed reached at once, no latency), so that the
/// node answers what the masked simulator's policy decides.
const IDEAL_BASE: &[&str] = &["--set", "mask.dynamic=false", "--hold-latency", "0"];

fn sim_and_eval(
    dir: &std::path::Path,
    offset: u16,
    sim_args: &[&str],
    eval_args: &[&str],
) -> (serde_json::Value, serde_json::Value, String) {
    sim_and_eval_with(dir, offset, &[], sim_args, eval_args)
}

/// As [`sim_and_eval`], with more flags for the node.
fn sim_and_eval_with(
    dir: &std::path::Path,
    offset: u16,
    node_args: &[&str],
    sim_args: &[&str],
    eval_args: &[&str],
) -> (serde_json::Value, serde_json::Value, String) {
    let d = domain(offset);
    let log = dir.join("node.log");
    let node = node(d, &log, &[&["--use-sim-time"], node_args].concat());
    let sim_json = dir.join("sim.json");
    let sim = Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(["ros2", "sim", "--domain-id", &d.to_string(), "--json", sim_json.to_str().unwrap()])
        .args(sim_args)
        .env_remove("ESCAPE_CONFIG")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&sim.stdout).into_owned();
    assert!(
        sim.status.success(),
        "escape ros2 sim {sim_args:?} failed:\n{stdout}\n{}\nnode:\n{}",
        String::from_utf8_lossy(&sim.stderr),
        std::fs::read_to_string(&log).unwrap_or_default()
    );
    assert!(stop(node).success());
    let eval_json = dir.join("eval.json");
    let eval = Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(["eval", "--checkpoint", "checkpoints/ppo-swa/actor.weights", "--policy-mode", "greedy"])
        .args(["--json", eval_json.to_str().unwrap()])
        .args(eval_args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .env_remove("ESCAPE_CONFIG")
        .output()
        .unwrap();
    assert!(eval.status.success(), "{}", String::from_utf8_lossy(&eval.stderr));
    let read = |p: &std::path::Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    };
    (read(&sim_json), read(&eval_json), stdout)
}

#[test]
fn escape_ros2_sim_escapes_as_escape_eval_does_on_the_same_episodes() {
    if !cyclone() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mcap = dir.path().join("mcap");
    let (sim, eval, stdout) = sim_and_eval_with(
        dir.path(),
        100,
        IDEAL_BASE,
        &["--per-category", "3", "--mcap", mcap.to_str().unwrap()],
        &["--per-category", "3"],
    );
    assert!(stdout.contains("scan-to-Twist latency"), "{stdout}");
    let sim_results = sim["results"].as_array().unwrap();
    let eval_results = eval["results"].as_object().unwrap().values().next().unwrap().as_array().unwrap();
    assert_eq!(sim_results.len(), eval_results.len());
    assert_eq!(sim["not_answered"], 0);
    assert_eq!(sim["off_set_twists"], 0);
    // Greedy, the same episodes and seeds: the same outcome after the same number of steps
    // in every episode (the scan and the target went through DDS, odometry and serve's
    // resampling; on the whole test set too: docs/ROS2.md).
    for (a, b) in sim_results.iter().zip(eval_results) {
        assert_eq!(a["episode"], b["episode"]);
        assert_eq!((&a["outcome"], &a["steps"]), (&b["outcome"], &b["steps"]), "episode {}", a["episode"]);
    }
    assert!(sim_results.iter().any(|r| r["outcome"] == "success"), "some episode escapes");
    // Every episode recorded for Foxglove (the MCAP files escape eval --mcap writes).
    let logs: Vec<_> =
        std::fs::read_dir(dir.path().join("mcap")).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(logs.len(), sim_results.len(), "{logs:?}");
    for l in &logs {
        assert!(std::fs::read(l).unwrap().starts_with(b"\x89MCAP0\r\n"), "{} is not MCAP", l.display());
    }
}

/// ros2_control's diff_drive_controller on Jazzy and later reads geometry_msgs/TwistStamped:
/// with `--cmd-vel-stamped` on both ends the episodes are the ones of plain Twists, step for
/// step (the simulated robot ignores a command stamped in another frame than its own).
#[test]
fn twist_stamped_commands_drive_the_same_episodes() {
    if !cyclone() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (sim, eval, _) = sim_and_eval_with(
        dir.path(),
        102,
        &[IDEAL_BASE, &["--cmd-vel-stamped"]].concat(),
        &["--per-category", "2", "--cmd-vel-stamped"],
        &["--per-category", "2"],
    );
    let sim_results = sim["results"].as_array().unwrap();
    let eval_results = eval["results"].as_object().unwrap().values().next().unwrap().as_array().unwrap();
    assert_eq!(sim_results.len(), 10);
    assert_eq!(sim["not_answered"], 0);
    for (a, b) in sim_results.iter().zip(eval_results) {
        assert_eq!((&a["outcome"], &a["steps"]), (&b["outcome"], &b["steps"]), "episode {}", a["episode"]);
    }
    assert!(sim_results.iter().any(|r| r["outcome"] == "success"), "some episode escapes");
}

/// A base that holds each Twist for the whole interval, nothing enforcing the mask (`escape
/// ros2 sim --base hold`): the node's commands are safe to hold, so no episode collides,
/// and each ends as `escape eval --base hold` says, step for step.
#[test]
fn through_the_bus_a_base_that_holds_each_twist_never_collides() {
    if !cyclone() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (sim, eval, _) = sim_and_eval(
        dir.path(),
        101,
        &["--per-category", "4", "--base", "hold", "--latency", "0.1"],
        &["--per-category", "4", "--base", "hold", "--latency", "0.1"],
    );
    let sim_results = sim["results"].as_array().unwrap();
    let eval_results = eval["results"].as_object().unwrap().values().next().unwrap().as_array().unwrap();
    assert_eq!(sim_results.len(), 20);
    assert_eq!(sim["not_answered"], 0);
    assert_eq!(sim["report"]["collision"], 0.0, "{}", sim["report"]);
    for (a, b) in sim_results.iter().zip(eval_results) {
        assert_ne!(a["outcome"], "collision", "episode {}", a["episode"]);
        assert_eq!((&a["outcome"], &a["steps"]), (&b["outcome"], &b["steps"]), "episode {}", a["episode"]);
    }
    assert!(sim["report"]["spl"].as_f64().is_some(), "SPL is reported: {}", sim["report"]);
}

/// A base that ramps at TurtleBot3's limits (2.5 m/s², 3.2 rad/s²) with 100 ms of latency,
/// behind the bus, driven by `escape ros2` with its defaults (which assume a gentler base,
/// 1.0 / 2.0, and 0.1 s): no collision, and the same episodes as `escape eval --base accel`
/// — the node sweeps its commands from odometry's twist as eval does from the base's
/// velocity.
#[test]
fn through_the_bus_a_base_that_ramps_never_collides_and_agrees_with_eval() {
    if !cyclone() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let base = ["--per-category", "4", "--base", "accel", "--base-accel", "2.5,3.2", "--latency", "0.1"];
    let (sim, eval, stdout) = sim_and_eval(dir.path(), 111, &base, &base);
    assert!(stdout.contains("escape ros2 sim"), "{stdout}");
    let sim_results = sim["results"].as_array().unwrap();
    let eval_results = eval["results"].as_object().unwrap().values().next().unwrap().as_array().unwrap();
    assert_eq!(sim_results.len(), 20);
    assert_eq!(sim["not_answered"], 0);
    assert_eq!(sim["report"]["collision"], 0.0, "{}", sim["report"]);
    for (a, b) in sim_results.iter().zip(eval_results) {
        assert_eq!((&a["outcome"], &a["steps"]), (&b["outcome"], &b["steps"]), "episode {}", a["episode"]);
    }
    assert!(sim["report"]["total"].as_f64().unwrap() > 0.5, "{}", sim["report"]);
}

/// A base written without the project's code (tests/ros2_base.py: Cyclone DDS, its own
/// chair legs, ray cast and unicycle ramping at TurtleBot3's 2.5 m/s² and 3.2 rad/s², each
/// Twist 100 ms late), driven by `escape ros2` with its defaults: no collision. With the
/// ideal base's mask and no latency (what the node did before) every one of these episodes
/// collided (docs/ROS2.md).
#[test]
fn an_independent_base_that_ramps_is_driven_without_a_collision_by_the_defaults() {
    if !cyclone() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = domain(120);
    let log = dir.path().join("node.log");
    let node = node(d, &log, &["--use-sim-time"]);
    let out = dir.path().join("base.json");
    let run = Command::new("python3")
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/ros2_base.py"))
        .args([&d.to_string(), out.to_str().unwrap(), "10"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout).into_owned();
    assert!(
        run.status.success(),
        "ros2_base.py failed:\n{stdout}\n{}\nnode:\n{}",
        String::from_utf8_lossy(&run.stderr),
        std::fs::read_to_string(&log).unwrap_or_default()
    );
    assert!(stop(node).success());
    let result: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(result["results"].as_array().unwrap().len(), 10);
    assert_eq!(result["summary"]["collision"], 0, "{stdout}");
    assert!(result["summary"]["success"].as_u64().unwrap() >= 6, "{stdout}");
}

/// The same independent base with its lidar where real ones sit and turning as they do:
/// 6 cm ahead of the rotation centre and mounted backwards (yaw pi, so the scan's seam is
/// ahead), its mount only on `/tf_static` (base_link -> lidar_mount -> laser, turned a
/// quarter and back, as a robot description chains links), one turn in 0.1 s with the beams
/// cast from where the base was when each was taken (stamped at the first, `time_increment`
/// set). `escape ros2 --mount-from-tf` takes the mount from the transforms and undoes the
/// motion from odometry: no collision (measured: 0 in 120; with `--set lidar.deskew=false` a
/// 5 Hz lidar collides in 26 of 60; docs/SENSORS.md).
#[test]
fn an_independent_base_with_a_turning_lidar_ahead_is_driven_with_its_mount_from_tf_static() {
    if !cyclone() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = domain(140);
    let log = dir.path().join("node.log");
    let node = node(d, &log, &["--use-sim-time", "--mount-from-tf"]);
    let out = dir.path().join("base.json");
    let run = Command::new("python3")
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/ros2_base.py"))
        .args([
            &d.to_string(),
            out.to_str().unwrap(),
            "10",
            "5",
            "--mount",
            "0.06,0.0,3.14159265",
            "--scan-time",
            "0.1",
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout).into_owned();
    let node_log = || std::fs::read_to_string(&log).unwrap_or_default();
    assert!(
        run.status.success(),
        "ros2_base.py failed:\n{stdout}\n{}\nnode:\n{}",
        String::from_utf8_lossy(&run.stderr),
        node_log()
    );
    assert!(stop(node).success());
    let text = node_log();
    assert!(
        text.contains("lidar mount from /tf_static: base_link -> laser = [0.0600, 0.0000, 3.1416]"),
        "{text}"
    );
    let result: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(result["results"].as_array().unwrap().len(), 10);
    assert_eq!(result["summary"]["collision"], 0, "{stdout}");
    assert!(result["summary"]["success"].as_u64().unwrap() >= 4, "{stdout}");
}

/// Without the transforms the node does not drive: it says what it waited for.
#[test]
fn mount_from_tf_without_a_transform_refuses_to_start_and_names_what_is_missing() {
    if !cyclone() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("node.log");
    let out = Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(["ros2", "--domain-id", &domain(150).to_string(), "--mount-from-tf", "--tf-timeout", "1"])
        .env_remove("ESCAPE_CONFIG")
        .env_remove("RUST_LOG")
        .stderr(std::fs::File::create(&log).unwrap())
        .output()
        .unwrap();
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(!out.status.success(), "{text}");
    assert!(text.contains("no scan on /scan") && text.contains("--tf-timeout"), "{text}");
    let out = Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(["ros2", "--mount-from-tf", "--ros-args", "-p", "lidar_mount:=[0.05, 0.0, 0.0]"])
        .env_remove("ESCAPE_CONFIG")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success() && err.contains("give one"), "{err}");
}

#[test]
fn on_the_wall_clock_the_node_decides_every_interval_repeats_between_and_stops_when_the_scan_goes_stale() {
    if !cyclone() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = domain(50);
    let log = dir.path().join("node.log");
    // Flags through ROS 2's own argument syntax, reliable scans (the peer's writers are), and
    // the command repeated at 6 Hz between decisions.
    let args = ["--ros-args", "-p", "scan_timeout:=0.6", "-p", "scan_qos:=reliable", "-p", "repeat_hz:=6"];
    let node = node(d, &log, &args);
    let out = dir.path().join("wall.json");
    let peer = Command::new("python3")
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/ros2_peer.py"))
        .args([&d.to_string(), out.to_str().unwrap(), "wall"])
        .output()
        .unwrap();
    let node_log = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(peer.status.success(), "{}\nnode:\n{node_log}", String::from_utf8_lossy(&peer.stderr));
    assert!(stop(node).success());
    let got: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let log: Vec<(f64, String, String)> = serde_json::from_value(got["log"].clone()).unwrap();
    let states =
        |phase: &str| -> Vec<&str> { log.iter().filter(|l| l.1 == phase).map(|l| l.2.as_str()).collect() };
    let twists =
        |phase: &str| -> Vec<(f64, f64)> { serde_json::from_value(got["twists"][phase].clone()).unwrap() };
    // No goal: a zero Twist and a no_goal status every 0.5 s.
    let idle = states("no_goal");
    assert!(idle.len() >= 2 && idle.iter().all(|s| *s == "no_goal"), "{idle:?}");
    assert!(twists("no_goal").iter().all(|t| *t == (0.0, 0.0)));
    // One interval apart (actions.dt = 0.5 s), as a timer, not as fast as messages come.
    let times: Vec<f64> = log.iter().filter(|l| l.2 != "new_goal").map(|l| l.0).collect();
    let gaps: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
    let mut sorted = gaps.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    assert!((0.4..0.6).contains(&median), "intervals {gaps:?}");
    // With a goal and scans at 10 Hz: acting once per interval (about 5 decisions in 2.6 s,
    // not one per scan), each command repeated at 6 Hz until the next (3-4 Twists each).
    let acting = states("acting");
    let decisions = acting.iter().filter(|s| **s == "acting").count();
    assert!((3..=7).contains(&decisions), "{acting:?}");
    let moving = twists("acting").iter().filter(|t| **t != (0.0, 0.0)).count();
    assert!(moving >= 2 * decisions && moving <= 5 * decisions, "{moving} Twists for {decisions} decisions");
    // Scans stop: within --scan-timeout (0.6 s) and one interval, zero and stale_scan.
    let stale = states("stale");
    assert!(stale.iter().filter(|s| **s == "stale_scan").count() >= 2, "{stale:?}");
    assert_eq!(stale.last(), Some(&"stale_scan"), "{stale:?}");
    assert_eq!(twists("stale").last(), Some(&(0.0, 0.0)));
}

/// Whether python3 can write rosbag2 MCAP (mcap_ros2, eval/tests/requirements.txt).
fn bag_writer() -> bool {
    let ok =
        Command::new("python3").args(["-c", "import mcap_ros2.writer"]).status().is_ok_and(|s| s.success());
    if !ok {
        assert!(std::env::var("CI").is_err(), "CI: the mcap-ros2-support Python package is missing");
        eprintln!("skipped: no mcap_ros2 for python3 (pip install -r eval/tests/requirements.txt)");
    }
    ok
}

fn synthetic_bag(dir: &std::path::Path, kind: &str) -> std::path::PathBuf {
    let out = dir.join(format!("{kind}.mcap"));
    let run = Command::new("python3")
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/ros2_bag.py"))
        .args(["synthetic", out.to_str().unwrap(), kind])
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    out
}

/// `escape eval --bag BAG EXTRA...`: its output and, when it succeeded, its JSON report.
fn eval_bag(
    dir: &std::path::Path,
    bag: &std::path::Path,
    extra: &[&str],
) -> (std::process::Output, serde_json::Value) {
    let json = dir.join("bag.json");
    let _ = std::fs::remove_file(&json);
    let out = Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(["eval", "--bag", bag.to_str().unwrap(), "--json", json.to_str().unwrap()])
        .args(extra)
        .env_remove("ESCAPE_CONFIG")
        .output()
        .unwrap();
    let report = std::fs::read_to_string(&json)
        .ok()
        .map_or(serde_json::Value::Null, |t| serde_json::from_str(&t).unwrap());
    (out, report)
}

/// A bag written by another CDR serializer (mcap_ros2) with a real lidar's conventions — 270
/// degrees, +inf for no return, 0 for a dropout, zstd chunks — reads as the node would read
/// it: never blind, a corridor never masks everything, the corridor's forward motion is
/// never refused, and the drive into a wall 0.3 m ahead is refused or cut short at every
/// scan. A bag that is not one, has no scan, or has two says which.
#[test]
fn eval_bag_reads_a_real_lidars_conventions_and_names_the_motion_the_mask_refuses() {
    if !bag_writer() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let corridor = synthetic_bag(dir.path(), "corridor");
    let csv = dir.path().join("rows.csv");
    let (out, r) = eval_bag(dir.path(), &corridor, &["--bag-csv", csv.to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("| every action masked |"), "{stdout}");
    assert_eq!(
        (r["scans"].as_u64(), r["scan_topic"].as_str(), r["odom_topic"].as_str()),
        (Some(101), Some("/scan"), Some("/odom"))
    );
    assert_eq!(
        (r["undecodable"].as_u64(), r["refused"].as_u64(), r["blind"].as_u64()),
        (Some(0), Some(0), Some(0)),
        "{r}"
    );
    assert_eq!(r["all_masked"], 0, "{r}");
    assert!(r["valid_mean"].as_f64().unwrap() > 20.0, "{r}");
    assert!(r["moving"].as_u64().unwrap() >= 50, "{r}");
    assert_eq!((r["real_masked"].as_u64(), r["real_cut_short"].as_u64()), (Some(0), Some(0)), "{r}");
    let commands: u64 =
        ["cmd_forward", "cmd_reverse", "cmd_turn", "cmd_stop"].iter().map(|k| r[*k].as_u64().unwrap()).sum();
    assert_eq!(commands, 101);
    assert_eq!(std::fs::read_to_string(&csv).unwrap().lines().count(), 102, "a header and a row per scan");

    let wall = synthetic_bag(dir.path(), "wall");
    let (out, r) = eval_bag(dir.path(), &wall, &[]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let moving = r["moving"].as_u64().unwrap();
    assert!(moving >= 10, "{r}");
    assert_eq!(r["real_masked"].as_u64().unwrap() + r["real_cut_short"].as_u64().unwrap(), moving, "{r}");

    let two = synthetic_bag(dir.path(), "two-scans");
    let (out, _) = eval_bag(dir.path(), &two, &[]);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(
        !out.status.success() && err.contains("--bag-scan-topic") && err.contains("/scan_front"),
        "{err}"
    );
    let (out, r) = eval_bag(dir.path(), &two, &["--bag-scan-topic", "/scan_front"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(r["scan_topic"], "/scan_front");

    let none = synthetic_bag(dir.path(), "no-scan");
    let (out, _) = eval_bag(dir.path(), &none, &[]);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(
        !out.status.success() && err.contains("sensor_msgs/msg/LaserScan") && err.contains("/odom"),
        "{err}"
    );

    let (out, _) = eval_bag(dir.path(), &corridor, &["--follow", "127.0.0.1:1"]);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success() && err.contains("drop --follow"), "{err}");
    let (out, _) = eval_bag(dir.path(), &corridor, &["--bag-target", "1,x"]);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success() && err.contains("--bag-target 1,x"), "{err}");

    let text = dir.path().join("not.mcap");
    std::fs::write(&text, "a text file").unwrap();
    let (out, _) = eval_bag(dir.path(), &text, &[]);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success() && err.contains("not an MCAP file") && err.contains("not.mcap"), "{err}");
}

/// `escape ros2 sim` driving the node through five episodes, recorded off the bus by Cyclone
/// DDS as `ros2 bag record` does (tests/ros2_bag.py record: the CDR bytes as they came),
/// then shadow-evaluated: every scan read, none blind, and the motion the node really
/// commanded is (nearly) never what the shadow mask refuses.
#[test]
fn eval_bag_shadows_a_recording_of_escape_ros2_sim() {
    if !cyclone() || !bag_writer() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = domain(130);
    let log = dir.path().join("node.log");
    let node = node(d, &log, &["--use-sim-time"]);
    let bag = dir.path().join("sim.mcap");
    let recorder = Command::new("python3")
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/ros2_bag.py"))
        .args(["record", &d.to_string(), bag.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_secs(2));
    let sim = Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(["ros2", "sim", "--domain-id", &d.to_string(), "--per-category", "1"])
        .args(["--json", dir.path().join("sim.json").to_str().unwrap()])
        .env_remove("ESCAPE_CONFIG")
        .output()
        .unwrap();
    assert!(
        sim.status.success(),
        "{}\nnode:\n{}",
        String::from_utf8_lossy(&sim.stderr),
        std::fs::read_to_string(&log).unwrap_or_default()
    );
    assert!(stop(node).success());
    let rec = recorder.wait_with_output().unwrap();
    let said = String::from_utf8_lossy(&rec.stdout).into_owned();
    assert!(rec.status.success(), "{said}\n{}", String::from_utf8_lossy(&rec.stderr));
    let scans: u64 = said.split_whitespace().nth(1).and_then(|n| n.parse().ok()).unwrap_or(0);
    assert!(scans >= 20, "{said}");
    let (out, r) = eval_bag(dir.path(), &bag, &[]);
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    eprintln!("{stdout}");
    assert_eq!(r["scans"].as_u64(), Some(scans), "{r}");
    assert_eq!(
        (r["undecodable"].as_u64(), r["refused"].as_u64(), r["blind"].as_u64()),
        (Some(0), Some(0), Some(0)),
        "{r}"
    );
    let moving = r["moving"].as_u64().unwrap();
    assert!(moving >= 10, "{r}");
    assert!(r["real_masked"].as_u64().unwrap() * 10 <= moving, "{r}");
    assert!(r["compared"].as_u64().unwrap() > 0, "{r}");
    // The shadow masks everything where the node did (its counters when it stopped).
    let node_log = std::fs::read_to_string(&log).unwrap_or_default();
    let node_all_masked: u64 = node_log
        .split("all_masked ")
        .last()
        .and_then(|t| t.split(|c: char| !c.is_ascii_digit()).next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no all_masked counter in the node's log:\n{node_log}"));
    assert!(r["all_masked"].as_u64().unwrap().abs_diff(node_all_masked) <= 2, "node {node_all_masked}; {r}");
}
