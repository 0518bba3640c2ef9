//! The learner seam and the one driver: PPO through the learner loop (`Learning<PpoLearner>`:
//! the version mark, typed counters in its checkpoint, a crash between checkpoints never
//! reissuing a version), and `Training::drive` stopping a real run on its limits and a
//! signal, with its curve rows and the trained time carried across a resume.

use escape_actor::TaskPool;
use escape_config::Config;
use escape_learner::curve::Curve;
use escape_learner::local::PpoTrainer;
use escape_learner::ppo::PpoStart;
use escape_learner::training::{Run, Schedule, Stop, Training};
use escape_learner::{Learner, RunCounters};
use escape_proto::service::Shutdown;
use std::path::Path;
use std::sync::Arc;

/// burn's device RNG is global: the tests that build seeded networks take turns.
static BURN_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn small() -> (Config, escape_policy::PolicyConfig) {
    let config = Config::load_text(
        None,
        &[
            "ppo.rollout=8".into(),
            "ppo.minibatch=16".into(),
            "ppo.epochs=1".into(),
            "learner.publish_every=1".into(),
            "learner.checkpoint_every_s=1".into(),
        ],
    )
    .unwrap();
    let policy = escape_policy::PolicyConfig { d_model: 16, hidden: 16, d_ff: 32, ..config.policy.clone() };
    (config, policy)
}

fn tasks(config: &Config) -> Arc<TaskPool> {
    Arc::new(escape_actor::training_tasks(config, &["simple".to_string()], 1).unwrap())
}

fn open(config: &Config, policy: &escape_policy::PolicyConfig, dir: &Path, t: &Arc<TaskPool>) -> PpoTrainer {
    PpoTrainer::open(config, policy.clone(), 2, 4, dir, None, Arc::clone(t), (0, 0)).unwrap()
}

fn weights_version(dir: &Path) -> u64 {
    let b = std::fs::read(dir.join("actor.weights")).unwrap();
    u64::from_le_bytes(b[16..24].try_into().unwrap())
}

fn training(config: &Config, policy: &escape_policy::PolicyConfig, dir: &Path, env_steps: u64) -> Training {
    let eval = escape_eval::periodic::PeriodicEval::new(None, 1, 0.0, Vec::new()).unwrap();
    let schedule = Schedule { minutes: 10.0, env_steps, eval_every: 0.0, out: dir.to_path_buf() };
    Training::new(schedule, eval, config.clone(), policy.clone())
}

/// The counters a checkpoint holds, by name, and an older build's map (without
/// `trained_ms`) reading 0 there.
#[test]
fn run_counters_round_trip_through_the_checkpoint_map() {
    let c = RunCounters { env_steps: 12, episodes: 3, trained_ms: 4500, version_offset: 7 };
    assert_eq!(RunCounters::of(&c.to_map()), c);
    let old: escape_policy::weights::Counters =
        [("env_steps".to_string(), 5), ("episodes".to_string(), 1), ("later".to_string(), 9)]
            .into_iter()
            .collect();
    assert_eq!(RunCounters::of(&old), RunCounters { env_steps: 5, episodes: 1, ..RunCounters::default() });
    assert_eq!(c.trained_s(), 4.5);
}

/// PPO goes through the one learner loop: the driver stops it at `--env-steps` with a curve
/// row per rollout; its checkpoint holds the counters and the trained time, and a second run
/// goes on from them; a crash after a checkpoint (the folder put back to an older
/// `ppo.ckpt`) resumes above every version published since — none is issued twice.
#[test]
fn ppo_runs_through_the_learner_loop_and_never_reissues_a_version() {
    let _turn = BURN_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let (config, policy) = small();
    let t = tasks(&config);
    let dir = tempfile::tempdir().unwrap();
    let mut run = open(&config, &policy, dir.path(), &t);
    assert_eq!(run.start, PpoStart::Fresh);
    let mut curve = Curve::open(dir.path(), true).unwrap();
    let drive = training(&config, &policy, dir.path(), 48);
    let o = drive.drive(&mut run, &mut curve, &Shutdown::new()).unwrap();
    assert_eq!(o.stop, Stop::EnvSteps);
    assert_eq!(o.at.env_steps, 48, "three rollouts of 8 steps of 2 environments");
    let rows = std::fs::read_to_string(dir.path().join("curve.csv")).unwrap().lines().count();
    assert_eq!(rows, 1 + 3, "the header and a row per rollout");
    let updates = run.learning.updates();
    assert!(updates > 0);
    run.finish(Some(o.trained_s), &config).unwrap();
    let first = weights_version(dir.path());
    assert_eq!(first, updates);

    // A second run resumes: counters, updates and trained time from the checkpoint.
    let kept = std::fs::read(dir.path().join("ppo.ckpt")).unwrap();
    let mut run = open(&config, &policy, dir.path(), &t);
    assert_eq!(run.start, PpoStart::Resumed);
    assert_eq!((run.learning.updates(), run.pool.env_steps), (updates, 48));
    assert!(run.trained_before_s() > 0.0 && (run.trained_before_s() - o.trained_s).abs() < 1e-2);
    let o2 =
        training(&config, &policy, dir.path(), 96).drive(&mut run, &mut curve, &Shutdown::new()).unwrap();
    assert!(o2.trained_s > o.trained_s, "the trained time goes on");
    let published = run.learning.published.version;
    assert!(published > first);
    // The crash: nothing of the second run's end is written, and its checkpoint is lost.
    drop(run);
    std::fs::write(dir.path().join("ppo.ckpt"), &kept).unwrap();
    let again = open(&config, &policy, dir.path(), &t);
    assert_eq!(again.learning.updates(), updates, "back at the older checkpoint");
    assert!(
        again.learning.learner.version() > published,
        "version {} after a crash, {published} published before it",
        again.learning.learner.version()
    );
}

/// A signal stops the driver before its next turn, and the run's final checkpoint is still
/// written (as `escape train` does on Ctrl-C).
#[test]
fn a_signal_stops_the_driver_and_the_checkpoint_is_written() {
    let _turn = BURN_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let (config, policy) = small();
    let t = tasks(&config);
    let dir = tempfile::tempdir().unwrap();
    let mut run = open(&config, &policy, dir.path(), &t);
    let mut curve = Curve::open(dir.path(), true).unwrap();
    let stop = Shutdown::new();
    stop.trigger();
    let o = training(&config, &policy, dir.path(), 0).drive(&mut run, &mut curve, &stop).unwrap();
    assert_eq!(o.stop, Stop::Signal);
    assert_eq!(o.at.env_steps, 0, "no turn after the signal");
    run.finish(Some(o.trained_s), &config).unwrap();
    assert!(dir.path().join("ppo.ckpt").exists() && dir.path().join("actor.weights").exists());
}
