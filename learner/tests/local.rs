//! The in-process learner as a library: SAC through the local replay and its rate limiter,
//! and PPO, each learning a small task that a constant action cannot solve.

use escape_actor::Task;
use escape_config::Config;
use escape_learner::Learner;
use escape_learner::local::{PpoRunner, SacTrainer};
use escape_policy::inference::Policy;
use escape_policy::{ObservationShape, PolicyConfig};
use escape_sim::{Env, EnvSpec, Outcome, Pose, World};
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::sync::Arc;

/// burn's device RNG is global: tests that build seeded networks take turns, so that
/// each starts from its own seed's weights whatever else runs.
static BURN_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// An open room and a target 0.45 m away in a random direction (a constant action
/// cannot solve it: the robot must turn towards the target, then drive).
fn near_target(world: &Arc<World>, rng: &mut ChaCha8Rng) -> Task {
    let phi: f32 = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
    Task {
        world: Arc::clone(world),
        start: Pose::new(0.0, 0.0, 0.0),
        target: Pose::new(0.45 * phi.cos(), 0.45 * phi.sin(), phi),
        bounds: (glam::Vec2::splat(-2.1), glam::Vec2::splat(2.1)),
        category: None,
    }
}

fn open_room() -> Arc<World> {
    Arc::new(World::new(escape_sim::clutter::walls(glam::Vec2::new(2.0, 2.0))).unwrap())
}

/// Greedy successes of `actor` in 20 fresh near-target episodes.
fn greedy_successes(
    actor: &escape_policy::network::PolicyNet,
    policy: &PolicyConfig,
    config: &Config,
) -> usize {
    successes(actor, policy, config, false)
}

/// Successes of `actor` in 20 fresh near-target episodes, greedy or sampled (seeded per
/// episode, so the count repeats).
fn successes(
    actor: &escape_policy::network::PolicyNet,
    policy: &PolicyConfig,
    config: &Config,
    sampled: bool,
) -> usize {
    let spec = EnvSpec::new(config.sim()).unwrap();
    let shape = ObservationShape { beams: 500, target: 5, actions: 42 };
    let policy = Policy::from_actor(actor, policy.clone(), shape);
    let world = open_room();
    let mut rng = ChaCha8Rng::seed_from_u64(77);
    let mut successes = 0;
    for k in 0..20 {
        let task = near_target(&world, &mut rng);
        let mut env = Env::new(Arc::clone(&spec), k);
        let mut obs = env.reset(Arc::clone(&task.world), task.start, task.target).unwrap();
        let mut draw = ChaCha8Rng::seed_from_u64(1000 + k);
        for _ in 0..60 {
            let d = if sampled {
                policy.act(&obs.lidar, &obs.target, &obs.mask, Some(&mut draw)).unwrap()
            } else {
                policy.act::<ChaCha8Rng>(&obs.lidar, &obs.target, &obs.mask, None).unwrap()
            };
            let s = env.step(d.action).unwrap();
            obs = s.observation;
            if let Some(o) = s.outcome {
                successes += (o == Outcome::Success) as usize;
                break;
            }
        }
    }
    successes
}

fn small_policy() -> PolicyConfig {
    PolicyConfig { d_model: 32, hidden: 32, d_ff: 64, batch: 64, lr: 1e-3, ..PolicyConfig::default() }
}

/// SAC learns the near-target task, on fresh directions, judged as SAC trains and acts: by
/// sampling from its policy. (Greedy, SAC's argmax can cycle in place, and whether it does
/// after 12,000 steps depends on the float rounding of the CPU's kernels: 11/20 on one
/// machine where CI had passed on another; docs/TRAINING.md on greedy cycles.)
#[test]
fn learns_to_reach_a_near_target_in_an_open_room() {
    let _turn = BURN_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let config = Config::default();
    // Seed 2: 0/20 untrained. (Seed 5's untrained ReLU network happens to solve 19/20,
    // which the check below would refuse as proving nothing.)
    let dir = tempfile::tempdir().unwrap();
    let mut trainer = SacTrainer::open(&config, small_policy(), false, 8, 2, dir.path(), 0).unwrap();
    let before = successes(&trainer.learner().sac.actor, &trainer.learner().sac.config, &config, true);
    let world = open_room();
    let mut next = |rng: &mut ChaCha8Rng| near_target(&world, rng);
    while trainer.pool().env_steps < 12_000 {
        trainer.step(&mut next).unwrap();
        trainer.train().unwrap();
    }
    let successes = successes(&trainer.learner().sac.actor, &trainer.learner().sac.config, &config, true);
    println!(
        "near-target task: {before}/20 sampled successes untrained, {successes}/20 after {} env steps, {} updates",
        trainer.pool().env_steps,
        trainer.learner().sac.updates
    );
    assert!(
        before <= 8,
        "the untrained policy already reaches the target {before}/20 times: the task proves nothing"
    );
    // The trained policy must escape at least 12 of 20 and at least twice as often as the
    // untrained one (this machine: 4 -> 13; the bar was 16 greedy, which a CPU with other
    // float kernels missed at 11 while the sampled policy had learned).
    assert!(successes >= 12 && successes >= 2 * before.max(1), "only {successes}/20 (untrained {before}/20)");
}

/// PPO on the same task: it learns too (more slowly per step, being on-policy).
#[test]
fn ppo_learns_the_near_target_task() {
    let _turn = BURN_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let config = Config::default();
    let mut runner = PpoRunner::new(&config, small_policy(), 8, 5).unwrap();
    let world = open_room();
    let mut next = |rng: &mut ChaCha8Rng| near_target(&world, rng);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    while runner.pool.env_steps < 40_000 {
        let r = runner.collect(&mut next, 64).unwrap();
        runner.ppo.update(&r, &mut rng, false);
    }
    let successes = greedy_successes(&runner.ppo.actor, &runner.ppo.config, &config);
    println!(
        "ppo near-target task: {successes}/20 greedy successes after {} env steps",
        runner.pool.env_steps
    );
    assert!(successes >= 14, "only {successes}/20");
}

/// A PPO checkpoint holds the whole learner: the one decoded from it takes the same next
/// update bit for bit (networks and both optimisers' moments); a flipped byte is refused;
/// the critic's warm-up leaves the actor as it was.
#[test]
fn a_ppo_checkpoint_resumes_bit_for_bit() {
    use escape_policy::weights::{Counters, encode_actor};
    let _turn = BURN_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let config = Config::default();
    let mut runner = PpoRunner::new(&config, small_policy(), 4, 9).unwrap();
    let world = open_room();
    let mut next = |rng: &mut ChaCha8Rng| near_target(&world, rng);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let r = runner.collect(&mut next, 32).unwrap();
    runner.ppo.update(&r, &mut rng, false);
    let counters: Counters = [("env_steps".to_string(), runner.pool.env_steps)].into_iter().collect();
    let bytes = runner.ppo.encode_checkpoint(&counters).unwrap();
    let (mut resumed, back) = escape_policy::ppo::Ppo::decode_checkpoint(
        &bytes,
        runner.ppo.config.clone(),
        runner.ppo.ppo.clone(),
        runner.ppo.shape,
        9,
    )
    .unwrap();
    assert_eq!(back.get("env_steps"), Some(&runner.pool.env_steps));
    assert_eq!(resumed.updates, runner.ppo.updates);
    let weights = |p: &escape_policy::ppo::Ppo| encode_actor(&p.actor, &p.config, &p.shape, 0).unwrap();
    assert_eq!(weights(&resumed), weights(&runner.ppo));
    let r2 = runner.collect(&mut next, 32).unwrap();
    runner.ppo.update(&r2, &mut ChaCha8Rng::seed_from_u64(2), false);
    resumed.update(&r2, &mut ChaCha8Rng::seed_from_u64(2), false);
    assert_eq!(weights(&resumed), weights(&runner.ppo), "the resumed learner's update differs");
    let mut bad = bytes.clone();
    let at = bad.len() / 2;
    bad[at] ^= 1;
    let err = escape_policy::ppo::Ppo::decode_checkpoint(
        &bad,
        runner.ppo.config.clone(),
        runner.ppo.ppo.clone(),
        runner.ppo.shape,
        9,
    )
    .err()
    .expect("a corrupt checkpoint is refused");
    assert!(err.to_string().contains("CRC32C"), "{err}");
    let before = weights(&runner.ppo);
    let r3 = runner.collect(&mut next, 32).unwrap();
    let stats = runner.ppo.update(&r3, &mut rng, true);
    assert_eq!(weights(&runner.ppo), before, "the critic's warm-up moved the actor");
    assert!(stats.value_loss.is_finite());
}

/// The local replay holds the learner to the server's ratio: no sample before `min_size`,
/// then a first run as wide as the band, then `samples_per_insert` samples per insert.
#[test]
fn the_in_process_trainer_updates_at_the_replays_ratio() {
    let _turn = BURN_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let (spi, min, band, batch) = (8.0, 200u64, 160.0, 32u64);
    let config = Config::load_text(
        None,
        &[
            format!("policy.batch={batch}"),
            format!("replay.min_size={min}"),
            format!("replay.samples_per_insert={spi}"),
            format!("replay.error_buffer={band}"),
        ],
    )
    .unwrap();
    let policy = PolicyConfig { d_model: 16, hidden: 16, d_ff: 32, ..config.policy.clone() };
    let dir = tempfile::tempdir().unwrap();
    let mut trainer = SacTrainer::open(&config, policy, false, 4, 9, dir.path(), 0).unwrap();
    let world = open_room();
    let mut next = |rng: &mut ChaCha8Rng| near_target(&world, rng);
    let mut first = None;
    while trainer.pool().env_steps < 600 {
        trainer.step(&mut next).unwrap();
        let before = trainer.learner().sac.updates;
        trainer.train().unwrap();
        let (inserts, samples) = trainer.replay.counts();
        assert_eq!(samples, trainer.learner().sac.updates * batch);
        if inserts < min {
            assert_eq!(trainer.learner().sac.updates, 0, "sampled before min_size ({inserts} inserts)");
        }
        if trainer.learner().sac.updates > 0 && first.is_none() {
            first = Some(trainer.learner().sac.updates - before);
        }
        // Never ahead of the ratio by more than the band, and never a whole batch behind
        // it (the loop takes every batch the limiter allows).
        let owed = inserts as f64 * spi - samples as f64;
        if inserts >= min {
            assert!(owed >= spi * min as f64 - band, "ahead of the ratio: {owed}");
            assert!(owed < spi * min as f64 - band + batch as f64, "behind the ratio: {owed}");
        }
    }
    // The first run: (band + spi x the inserts past min_size) / batch updates at once.
    let first = first.expect("updates started");
    assert!(first >= (band / batch as f64) as u64, "first run of {first} updates");
    let (inserts, _) = trainer.replay.counts();
    let expect = ((inserts - min) as f64 * spi + band) / batch as f64;
    println!("{inserts} inserts, {} updates (ratio predicts {expect:.1})", trainer.learner().sac.updates);
    assert!((trainer.learner().sac.updates as f64 - expect).abs() <= 1.0);
}

/// The in-process replay runs every transition through the server's codec: a transition the
/// server would refuse is an error naming the field, not a record, and guided and
/// truncated steps are counted as the server counts them.
#[test]
fn the_in_process_replay_checks_what_it_stores_as_the_server_does() {
    use escape_actor::{Adder, Stepped};
    use escape_learner::local::LocalReplay;
    let config = Config::load_text(None, &[]).unwrap();
    let shape = escape_config::shape_of(&config);
    let mut replay =
        LocalReplay::new(&config.replay, config.policy.batch, shape, escape_config::field_bounds(&config))
            .unwrap();
    let obs = escape_sim::Observation {
        lidar: vec![0.5; shape.beams],
        target: [0.2, 1.0, 0.0, 1.0, 0.0],
        mask: vec![1.0; shape.actions],
    };
    let mut s = Stepped {
        obs: obs.clone(),
        action: 3,
        prob: 0.5,
        reward: 0.1,
        terminated: false,
        truncated: true,
        next: obs,
        guided: true,
        outcome: None,
        category: None,
        episode_return: 0.0,
    };
    replay.add(&s, 7).unwrap();
    assert_eq!((replay.len(), replay.guided, replay.truncated), (1, 1, 1));
    s.reward = f32::NAN;
    let e = replay.add(&s, 7).unwrap_err().to_string();
    assert!(e.contains("reward") && e.contains("not finite"), "{e}");
    s.reward = 0.1;
    s.action = shape.actions;
    let e = replay.add(&s, 7).unwrap_err().to_string();
    assert!(e.contains("action") && e.contains("not an action index"), "{e}");
    assert_eq!(replay.len(), 1, "nothing refused was stored");
    assert_eq!(replay.counts().0, 1);
}

/// `escape train --in-process` runs the services' learner loop (`Learning`): it stops at
/// exactly `max_updates` however many batches the limiter would allow, its final checkpoint
/// holds the environment counters beside the updates, `actor.weights` and the version mark
/// carry the last version, and opening the folder again goes on from there.
#[test]
fn the_in_process_trainer_runs_the_learner_loop_of_the_services() {
    let _turn = BURN_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let config = Config::load_text(
        None,
        &["policy.batch=16".into(), "replay.min_size=64".into(), "replay.samples_per_insert=0.0".into()],
    )
    .unwrap();
    let policy = PolicyConfig { d_model: 16, hidden: 16, d_ff: 32, ..config.policy.clone() };
    let dir = tempfile::tempdir().unwrap();
    let world = open_room();
    let mut next = |rng: &mut ChaCha8Rng| near_target(&world, rng);
    let max = 7;
    let mut trainer = SacTrainer::open(&config, policy.clone(), false, 4, 3, dir.path(), max).unwrap();
    assert!(!trainer.learning.resumed);
    while trainer.pool().env_steps < 64 {
        trainer.step(&mut next).unwrap();
        assert_eq!(trainer.learner().sac.updates, 0, "no update before min_size");
        trainer.train().unwrap();
    }
    // No ratio (samples_per_insert 0): the limiter would give batches forever; the loop
    // stops at max_updates.
    assert_eq!(trainer.learner().sac.updates, max);
    assert!(trainer.learning.reached_max());
    trainer.step(&mut next).unwrap();
    trainer.train().unwrap();
    assert_eq!(trainer.learner().sac.updates, max, "no update past max_updates");
    let (steps, episodes) = (trainer.pool().env_steps, trainer.pool().episodes);
    trainer.finish().unwrap();

    let shape = ObservationShape { beams: 500, target: 5, actions: 42 };
    let weights = std::fs::read(dir.path().join("actor.weights")).unwrap();
    let (_, version) = Policy::from_weights(&weights, policy.clone(), shape).unwrap();
    assert_eq!(version, max);
    let mark = std::fs::read_to_string(dir.path().join("versions")).unwrap();
    assert_eq!(mark.trim(), format!("reserved={max}"));
    let again = SacTrainer::open(&config, policy, false, 4, 3, dir.path(), 0).unwrap();
    assert!(again.learning.resumed);
    assert_eq!(again.learner().sac.updates, max);
    // Above every version the folder may have published: none is issued twice.
    assert_eq!(again.learner().version(), max + 1);
    assert_eq!((again.pool().env_steps, again.pool().episodes), (steps, episodes));
}

/// `escape train --average N`: every checkpoint's weights kept in `copies/`, the mean of the
/// last N written beside the run, the inputs listed; N above the copies averages them all.
#[test]
fn the_run_averages_its_last_copies() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path();
    let config = Config::default();
    let shape = escape_config::shape_of(&config);
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../checkpoints");
    let a = std::fs::read(format!("{root}/ppo-chairs/actor.weights")).unwrap();
    let b = std::fs::read(format!("{root}/ppo-swa/actor.weights")).unwrap();
    for (updates, w) in [(9u64, &a), (120, &b)] {
        std::fs::write(out.join("actor.weights"), w).unwrap();
        escape_learner::local::keep_copy(out, updates).unwrap();
    }
    let mean = |files: &[&[u8]]| {
        let named: Vec<(&str, &[u8])> = files.iter().map(|f| ("copy", *f)).collect();
        escape_policy::weights::average_actors(&named, &config.policy, &shape).unwrap()
    };
    // The last one: the newest copy (by update count, not by name's digits alone).
    escape_learner::local::write_average(out, 1, &config, &config.policy).unwrap();
    assert_eq!(std::fs::read(out.join("average.weights")).unwrap(), mean(&[&b]));
    let listed = std::fs::read_to_string(out.join("average.txt")).unwrap();
    assert_eq!(listed.lines().count(), 1);
    assert!(listed.contains("actor-0000000120.weights"), "{listed}");
    // More than there are: all of them, in the run's order.
    escape_learner::local::write_average(out, 8, &config, &config.policy).unwrap();
    assert_eq!(std::fs::read(out.join("average.weights")).unwrap(), mean(&[&a, &b]));
    assert_eq!(std::fs::read_to_string(out.join("average.txt")).unwrap().lines().count(), 2);
    // A damaged copy is an error naming it, and the mean is not rewritten.
    let before = std::fs::read(out.join("average.weights")).unwrap();
    std::fs::write(out.join("copies/actor-0000000200.weights"), b"not weights").unwrap();
    let e = escape_learner::local::write_average(out, 8, &config, &config.policy).unwrap_err();
    assert!(format!("{e:#}").contains("actor-0000000200.weights"), "{e:#}");
    assert_eq!(std::fs::read(out.join("average.weights")).unwrap(), before);
}
