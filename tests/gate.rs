//! The promotion gate as the cluster runs it, end to end with the real binary: the gate's
//! judge (`escape eval --promote`, the one `--follow --promote` calls per version) on real
//! weights and real episodes of the gate set, and `escape serve --promoted` on loopback. An
//! untrained version is never served, a version as good as the shipped one is, a record
//! naming weights that are not what it promoted is refused, and `--pin` holds a version.

mod common;
use common::{free_port, policy_client, spawn_serve};

use escape_policy::{ObservationShape, PolicyConfig};
use escape_proto::v1::PolicyInfoRequest;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

const SHIPPED_CONFIG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/checkpoints/ppo-swa/config.toml");

fn config() -> escape_config::Config {
    escape_config::Config::load(None, &[]).unwrap()
}

fn shipped() -> (PolicyConfig, ObservationShape) {
    let c = config();
    (escape_serve::embedded_policy(&c).unwrap(), escape_config::shape_of(&c))
}

/// The shipped weights, stamped with another version: as good as the shipped checkpoint.
fn restamped(version: u64) -> Vec<u8> {
    let (policy, shape) = shipped();
    let device = burn::tensor::Device::flex();
    let (actor, _) =
        escape_policy::weights::decode_actor(escape_serve::EMBEDDED_WEIGHTS, &policy, &shape, &device)
            .unwrap();
    escape_policy::weights::encode_actor(&actor, &policy, &shape, version).unwrap()
}

/// The shipped network freshly initialised: an untrained version.
/// Freshly initialised weights stamped `version`, the same bytes for the same version (the
/// initialisation seeded by it: burn's own default seed is random, and an unseeded draw
/// once collided where the test expected a refusal for success).
fn untrained(version: u64) -> Vec<u8> {
    let (policy, shape) = shipped();
    let device = burn::tensor::Device::flex();
    device.seed(version);
    let actor = escape_policy::network::PolicyNet::new(&policy, &shape, &device);
    escape_policy::weights::encode_actor(&actor, &policy, &shape, version).unwrap()
}

fn embedded_version() -> u64 {
    let (policy, shape) = shipped();
    escape_policy::inference::Policy::from_weights(escape_serve::EMBEDDED_WEIGHTS, policy, shape).unwrap().1
}

/// A run folder as `escape train` leaves one: the weights and the run's config.toml.
fn run(root: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let dir = root.join(name);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("actor.weights"), bytes).unwrap();
    std::fs::copy(SHIPPED_CONFIG, dir.join("config.toml")).unwrap();
    dir.join("actor.weights")
}

fn escape(args: &[&str]) -> Output {
    let out = Command::new(env!("CARGO_BIN_EXE_escape")).args(args).output().unwrap();
    eprintln!(
        "escape {}:\n{}{}",
        args.join(" "),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// The gate's verdict on one weights file: (exit code, stdout).
fn judge(gate: &Path, scenes: &Path, weights: &Path) -> (i32, String) {
    let out = escape(&[
        "eval",
        "--promote",
        gate.to_str().unwrap(),
        "--gate-scenarios",
        scenes.to_str().unwrap(),
        "--gate-per-group",
        "2",
        "--gate-min-episodes",
        "20",
        "--checkpoint",
        weights.to_str().unwrap(),
    ]);
    (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stdout).into_owned())
}

/// The weights version `escape serve` on `port` answers with (waits for it to come up).
async fn served(port: u16) -> u64 {
    policy_client(port).await.info(PolicyInfoRequest {}).await.unwrap().into_inner().weights_version
}

/// Waits up to 10 s for `port` to serve `version`.
async fn until_served(port: u16, version: u64) -> u64 {
    let t = Instant::now();
    loop {
        let v = served(port).await;
        if v == version || t.elapsed() > Duration::from_secs(10) {
            return v;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_untrained_or_mislabelled_version_is_never_served_a_promoted_one_is() {
    let tmp = tempfile::tempdir().unwrap();
    let gate = tmp.path().join("gate");
    let scenes = tmp.path().join("scenes");
    let out = escape(&["scenarios", "gate", "--count", "1", "--out", scenes.to_str().unwrap()]);
    assert!(out.status.success());
    let shipped_version = embedded_version();
    assert!(shipped_version > 90, "the versions below must differ from the shipped one");

    // Before any promotion (the folder does not exist yet): the shipped checkpoint.
    let gate_arg = gate.to_str().unwrap();
    let (_serve, port) = spawn_serve(&["--promoted", gate_arg]);
    assert_eq!(served(port).await, shipped_version);

    // An untrained version: refused, its weights not kept, serve unmoved.
    let (code, text) = judge(&gate, &scenes, &run(tmp.path(), "untrained", &untrained(50)));
    assert_eq!(code, 3, "refused is exit status 3: {text}");
    // Refused for its success or for a collision, whichever the rule meets first.
    assert!(text.contains("version 50 refused: "), "{text}");
    assert!(!gate.join("v50.weights").exists());
    let records = std::fs::read_to_string(gate.join("promotions.jsonl")).unwrap();
    let kinds: Vec<String> = records
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["kind"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(kinds, ["baseline", "refused"], "the shipped checkpoint's baseline, then the verdict");
    tokio::time::sleep(Duration::from_millis(800)).await;
    assert_eq!(served(port).await, shipped_version, "a refused version is not served");

    // The shipped network under another version scores what the baseline scored: promoted,
    // and the running server picks it up.
    let (code, text) = judge(&gate, &scenes, &run(tmp.path(), "good", &restamped(60)));
    assert_eq!(code, 0, "{text}");
    assert!(text.contains("version 60 promoted"), "{text}");
    assert_eq!(until_served(port, 60).await, 60, "the promoted version is served");

    // Untrained again after a promotion: refused, the promoted version stays.
    let (code, _) = judge(&gate, &scenes, &run(tmp.path(), "untrained2", &untrained(70)));
    assert_eq!(code, 3);
    tokio::time::sleep(Duration::from_millis(800)).await;
    assert_eq!(served(port).await, 60);

    // A record line promoting version 90 whose file holds other weights (version 50, never
    // promoted): refused by serve, which stays on 60.
    std::fs::write(gate.join("v90.weights"), untrained(50)).unwrap();
    let last = records.lines().next().unwrap().replace("\"baseline\"", "\"promoted\"");
    let mut forged: serde_json::Value = serde_json::from_str(&last).unwrap();
    forged["version"] = 90.into();
    let mut text = std::fs::read_to_string(gate.join("promotions.jsonl")).unwrap();
    text.push_str(&format!("{forged}\n"));
    std::fs::write(gate.join("promotions.jsonl"), text).unwrap();
    tokio::time::sleep(Duration::from_millis(800)).await;
    assert_eq!(served(port).await, 60, "weights that are not the version the record names are not served");
    drop(_serve);

    // A restart with that line last: its weights do not load as version 90, so the fresh
    // server serves the shipped checkpoint (the gate's baseline) rather than them.
    let (restarted, port) = spawn_serve(&["--promoted", gate_arg]);
    assert_eq!(served(port).await, shipped_version);
    drop(restarted);

    // --pin: a rollback to a promoted version; a version never promoted is refused by name.
    let (_pinned, port) = spawn_serve(&["--promoted", gate_arg, "--pin", "60"]);
    assert_eq!(served(port).await, 60);
    let out = escape(&["serve", "--promoted", gate_arg, "--pin", "50", "--listen", &free_port().to_string()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("never promoted version 50") && err.contains("promoted: 60, 90"), "{err}");
}
