//! MCAP episode logs read back by an independent reader: the Python `mcap` package with
//! `mcap-protobuf-support` (installed by .ci/run). Where they are missing the Python half is
//! skipped with a message saying how to enable it (`pip install -r eval/tests/requirements.txt`),
//! so that the README's test command passes with only the Rust toolchain; under CI
//! (`CI` set, as .ci/run runs) it is required and fails without them.
#![allow(clippy::expect_used, reason = "a test's helpers state what the test needs")]

use escape_eval::episodes::episodes;
use escape_eval::method::{Baseline, Method};
use escape_eval::run::{Specs, run_episode};
use escape_sim::config::{ActionsConfig, RobotConfig, ScenarioConfig};
use escape_sim::scenario::sets::{SetName, generate_set};
use escape_sim::{ActionSet, Footprint, SimConfig};
use std::process::Command;
use std::sync::Arc;

#[test]
fn python_mcap_reads_what_we_wrote() {
    let (robot, actions_cfg) = (RobotConfig::default(), ActionsConfig::default());
    let cfg = ScenarioConfig { test: 10, ..ScenarioConfig::default() };
    let test: Vec<_> = generate_set(SetName::Test, &robot, &actions_cfg, &cfg, 2, &|_| {})
        .into_iter()
        .map(|g| g.scenario)
        .collect();
    let footprint = Footprint::from_config(&robot);
    let actions = ActionSet::new(&robot, &actions_cfg);
    let eps = episodes(&test, 1, 3, &actions, &footprint);
    let specs = Specs::new(&SimConfig::default()).unwrap();
    let mut method = Baseline::parse("rrt@0.18").unwrap();
    let mut traces = Vec::new();
    for ep in &eps[..3] {
        let world = Arc::new(test[ep.scenario].world().unwrap());
        let (_, trace) =
            run_episode(&mut method as &mut dyn Method, &specs, &test[ep.scenario], &world, ep, true);
        traces.push(trace.expect("traced"));
    }
    assert!(traces.iter().all(|t| !t.steps.is_empty()), "every traced episode drove");
    // The same episodes logged with each footprint shape: the robot and the target are
    // drawn as a cube, a cylinder or a line loop of the polygon's outline.
    let d_shape =
        Footprint::polygon(&[[0.22, 0.0], [0.11, 0.19], [-0.12, 0.17], [-0.12, -0.17], [0.11, -0.19]]);
    let outline: Vec<f32> = d_shape.outline_local().iter().flat_map(|p| [p.x, p.y]).collect();
    for (shape, drawn) in [
        (footprint.clone(), serde_json::json!(["cube", [0.35, 0.35]])),
        (Footprint::circle(0.17), serde_json::json!(["cylinder", [0.34]])),
        (d_shape, serde_json::json!(["line_loop", outline])),
    ] {
        logged_and_read_back(&test, &traces, &shape, drawn);
    }
}

fn logged_and_read_back(
    test: &[escape_sim::scenario::Scenario],
    traces: &[escape_eval::run::EpisodeTrace],
    footprint: &Footprint,
    drawn: serde_json::Value,
) {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("episodes.mcap");
    escape_eval::mcap_log::write_episodes(&log, test, traces, footprint, &SimConfig::default()).unwrap();
    let expected = serde_json::json!({
        "steps": traces.iter().map(|t| t.steps.len()).collect::<Vec<_>>(),
        "first_scan": traces[0].ranges0,
        "beams": 500,
        "footprint": drawn,
    });
    let exp = dir.path().join("expected.json");
    std::fs::write(&exp, expected.to_string()).unwrap();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/read_mcap.py");
    let have_reader = Command::new("python3")
        .args(["-c", "import mcap, mcap_protobuf"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !have_reader && std::env::var_os("CI").is_none() {
        eprintln!(
            "SKIPPED the independent read-back: the Python packages `mcap` and `mcap-protobuf-support` \
             are not installed (pip install -r eval/tests/requirements.txt); CI requires them"
        );
        own_reader_reads_back(&log, traces);
        return;
    }
    let out = Command::new("python3").arg(script).arg(&log).arg(&exp).output().expect("python3 runs");
    assert!(
        out.status.success(),
        "the Python reader rejected the log: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    println!("python mcap summary: {summary}");
    assert_eq!(summary["schemas"]["/scan"], "foxglove.LaserScan");
    assert_eq!(summary["footprint"][0], expected["footprint"][0], "{summary}");

    own_reader_reads_back(&log, traces);
}

/// Our own reader gives the trajectories back (for `escape scenarios render --mcap`).
fn own_reader_reads_back(log: &std::path::Path, traces: &[escape_eval::run::EpisodeTrace]) {
    let back = escape_eval::mcap_log::read_episodes(log).unwrap();
    assert_eq!(back.len(), 3);
    for (b, t) in back.iter().zip(traces) {
        assert_eq!(b.poses.len(), t.steps.len() + 1);
        let last = t.steps.last().unwrap().pose;
        let got = b.poses.last().unwrap();
        assert!((got.x - last.x).abs() < 1e-5 && (got.y - last.y).abs() < 1e-5);
        assert!(escape_sim::geometry::wrap_angle(got.theta - last.theta).abs() < 1e-4);
        let tg = b.target.unwrap();
        assert!((tg.x - t.target.x).abs() < 1e-5 && (tg.y - t.target.y).abs() < 1e-5);
    }
}
