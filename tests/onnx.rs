//! `escape export onnx` against `escape serve`, with onnxruntime as the independent reader:
//! 1,000 recorded observations (simulated episodes, their scans written the ways real lidars
//! write them) go to the real server over gRPC and, raw, to `tests/onnx_check.py`, which
//! applies the preprocessing contract of docs/ONROBOT.md itself, runs the two exported
//! models and must agree with the server on every mask, every argmax and every probability
//! within 1e-4 (and passes `onnx.checker` on both files).
//!
//! Needs `python3 -c 'import onnx, onnxruntime, numpy'` (eval/tests/requirements.txt).

mod common;
use common::free_port;

use escape_proto::v1::policy_client::PolicyClient;
use escape_proto::v1::{ActMode, ActRequest, LaserScan, PolicyInfoRequest, Pose2D};
use escape_sim::scenario::sets::{SetName, generate_set};
use escape_sim::{Env, EnvSpec, SimConfig};
use rand::{Rng, SeedableRng};
use std::f32::consts::{PI, TAU};
use std::fmt::Write as _;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

struct Proc(Child);
impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn python_has_onnx() -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import onnx, onnxruntime, numpy"])
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        assert!(
            std::env::var("CI").is_err(),
            "CI: onnx / onnxruntime are missing for python3 (pip install -r eval/tests/requirements.txt)"
        );
        eprintln!("skipped: no onnx / onnxruntime for python3 (pip install -r eval/tests/requirements.txt)");
    }
    ok
}

/// A float as Python's json reads it (NaN and the infinities included).
fn num(out: &mut String, v: f32) {
    if v.is_nan() {
        out.push_str("NaN");
    } else if v == f32::INFINITY {
        out.push_str("Infinity");
    } else if v == f32::NEG_INFINITY {
        out.push_str("-Infinity");
    } else {
        let _ = write!(out, "{v:?}");
    }
}

fn list(out: &mut String, v: &[f32]) {
    out.push('[');
    for (i, &x) in v.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        num(out, x);
    }
    out.push(']');
}

/// The simulator's 500-beam scan `r` (beam 0 ahead, counter-clockwise, range_max 8 m) as a
/// lidar of another kind would report it (`kind` 0..4): the same layout; REP 117's special
/// values (+inf for no return, NaN and 0 for invalid readings); a 360-beam lidar starting
/// behind the robot; a 270-degree lidar (the rear quarter unseen).
fn as_lidar(r: &[f32], kind: usize, rng: &mut impl Rng) -> LaserScan {
    let src = |angle: f32| {
        let step = TAU / r.len() as f32;
        r[((angle.rem_euclid(TAU) / step).round() as usize) % r.len()]
    };
    let (angle_min, inc, ranges): (f32, f32, Vec<f32>) = match kind {
        0 => (0.0, TAU / 500.0, r.to_vec()),
        1 => (
            0.0,
            TAU / 500.0,
            r.iter()
                .map(|&x| match rng.random_range(0..100) {
                    _ if x >= 7.99 => f32::INFINITY,
                    0 | 1 => f32::NAN,
                    2 => 0.0,
                    _ => x,
                })
                .collect(),
        ),
        2 => (-PI, TAU / 360.0, (0..360).map(|j| src(-PI + j as f32 * TAU / 360.0)).collect()),
        _ => {
            let inc = 0.5f32.to_radians();
            let min = -135f32.to_radians();
            (min, inc, (0..541).map(|j| src(min + j as f32 * inc)).collect())
        }
    };
    let n = ranges.len() as f32;
    LaserScan {
        angle_min,
        angle_max: angle_min + (n - 1.0) * inc,
        angle_increment: inc,
        range_min: 0.05,
        range_max: 8.0,
        ranges,
        time_increment: 0.0,
    }
}

/// Exports `checkpoint` (None: the embedded one), serves it, records `want` observations
/// and has onnx_check.py compare; returns its report.
async fn agree(checkpoint: Option<&str>, want: usize) -> String {
    let dir = tempfile::tempdir().unwrap();
    let policy = dir.path().join("policy.onnx");
    let from: Vec<&str> = checkpoint.map(|c| vec!["--checkpoint", c]).unwrap_or_default();
    let out = Command::new(env!("CARGO_BIN_EXE_escape"))
        .args(["export", "onnx", "--out", policy.to_str().unwrap()])
        .args(&from)
        .output()
        .unwrap();
    assert!(out.status.success(), "escape export onnx: {}", String::from_utf8_lossy(&out.stderr));
    let mask = dir.path().join("mask.onnx");
    assert!(mask.exists(), "the mask model is written beside the policy");

    let port = free_port();
    // mask.onnx is the ideal base's table (each speed reached at once, no latency): serve
    // answers with that mask when told the base is ideal. Its default, the mask swept for a
    // base that ramps (docs/SERVING.md), depends on the base's state and is not a model.
    let _serve = Proc(
        Command::new(env!("CARGO_BIN_EXE_escape"))
            .args(["serve", "--listen", &port.to_string(), "--mode", "greedy"])
            .args(["--set", "mask.dynamic=false", "--hold-latency", "0"])
            .args(&from)
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap(),
    );
    let t = Instant::now();
    let mut client = loop {
        if let Ok(ch) = tonic::transport::Endpoint::from_shared(format!("http://127.0.0.1:{port}"))
            .unwrap()
            .connect()
            .await
        {
            break PolicyClient::new(escape_proto::service::authed(ch));
        }
        assert!(t.elapsed() < Duration::from_secs(30), "escape serve did not come up");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let info = client.info(PolicyInfoRequest {}).await.unwrap().into_inner();

    // Episodes of the test set, every category, driven by a seeded random choice among the
    // valid actions; each observation recorded before its step.
    let config = SimConfig::default();
    let spec = EnvSpec::new(config.clone()).unwrap();
    let scenes: Vec<_> = generate_set(
        SetName::Test,
        &config.robot,
        &config.actions,
        &escape_sim::ScenarioConfig::default(),
        2,
        &|_| {},
    )
    .into_iter()
    .map(|g| g.scenario)
    .step_by(12)
    .collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut env = Env::new(Arc::clone(&spec), 7);
    let mut lines = String::new();
    let _ = write!(
        lines,
        "{{\"config_hash\":\"{:016x}\",\"weights_version\":{},\"action_angular_z\":",
        info.config_hash, info.weights_version
    );
    list(&mut lines, &info.action_angular_z);
    lines.push_str(",\"action_linear_x\":");
    list(&mut lines, &info.action_linear_x);
    let _ = writeln!(lines, ",\"duration_s\":{:?},\"range_max\":{:?}}}", info.duration_s, info.range_max);
    let (mut recorded, mut scene, mut blind, mut all_masked) = (0usize, 0usize, 0usize, 0usize);
    while recorded < want {
        let s = &scenes[scene % scenes.len()];
        scene += 1;
        env.reset(Arc::new(s.world().unwrap()), s.start, s.target).unwrap();
        for _ in 0..40 {
            if recorded == want {
                break;
            }
            let (p, g) = (env.pose(), env.target());
            let rel = p.inverse_transform_point(g.position());
            let target =
                Pose2D { x: rel.x, y: rel.y, theta: escape_sim::geometry::wrap_angle(g.theta - p.theta) };
            let scan = as_lidar(&env.scan().ranges, recorded % 4, &mut rng);
            let req = ActRequest {
                scan: Some(scan.clone()),
                target: Some(target),
                mode: ActMode::Greedy as i32,
                seq: recorded as u64,
                ..Default::default()
            };
            let resp = client.act(req).await.unwrap().into_inner();
            blind += resp.blind as usize;
            all_masked += resp.all_masked as usize;
            let _ = write!(
                lines,
                "{{\"angle_min\":{:?},\"angle_max\":{:?},\"angle_increment\":{:?},\"range_min\":{:?},\"range_max\":{:?},\"ranges\":",
                scan.angle_min, scan.angle_max, scan.angle_increment, scan.range_min, scan.range_max
            );
            list(&mut lines, &scan.ranges);
            let _ = write!(
                lines,
                ",\"target\":[{:?},{:?},{:?}],\"action\":{},\"blind\":{},\"all_masked\":{},\"probabilities\":",
                target.x, target.y, target.theta, resp.action, resp.blind, resp.all_masked
            );
            list(&mut lines, &resp.probabilities);
            lines.push_str(",\"mask\":");
            list(&mut lines, &resp.mask);
            lines.push_str("}\n");
            recorded += 1;
            let valid: Vec<usize> =
                env.mask().max_step.iter().enumerate().filter(|(_, k)| **k > 0).map(|(a, _)| a).collect();
            if valid.is_empty() {
                break;
            }
            let step = env.step(valid[rng.random_range(0..valid.len())]).unwrap();
            if step.outcome.is_some() {
                break;
            }
        }
    }
    assert_eq!(blind, 0, "no recorded scan is blind");
    let obs = dir.path().join("observations.jsonl");
    std::fs::write(&obs, lines).unwrap();
    let check = Command::new("python3")
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/onnx_check.py"))
        .args([&policy, &mask, &obs])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&check.stdout);
    println!("{stdout}");
    assert!(check.status.success(), "onnx_check.py: {stdout}\n{}", String::from_utf8_lossy(&check.stderr));
    assert!(stdout.contains(&format!("{want} observations")), "{stdout}");
    eprintln!("{recorded} observations ({all_masked} with every action masked) from {scene} episodes");
    stdout.into_owned()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn onnxruntime_agrees_with_serve_on_recorded_observations() {
    if !python_has_onnx() {
        return;
    }
    // The embedded checkpoint, what `escape serve` answers with by default (ReLU, PPO).
    agree(None, 1000).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_gelu_network_exports_too() {
    if !python_has_onnx() {
        return;
    }
    // An older SAC run with GELU (the Erf form in the graph).
    agree(Some(concat!(env!("CARGO_MANIFEST_DIR"), "/checkpoints/ours-30min")), 250).await;
}

#[test]
fn export_refuses_what_it_cannot_write() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("p.onnx");
    let run = |extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_escape"))
            .args(["export", "onnx", "--out", out.to_str().unwrap()])
            .args(extra)
            .output()
            .unwrap()
    };
    let o = run(&["--checkpoint", "/no/such/actor.weights"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("/no/such/actor.weights"), "{err}");
    let o = run(&["--mask-out", out.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("the same file as --out"));
    assert!(!out.exists(), "nothing is written when the export is refused");
}
