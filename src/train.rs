//! `escape train`: by default the services on one machine (a replay, a learner and actors
//! over loopback gRPC, see `services.rs`); with `--in-process` (and for PPO) one loop in
//! which environments on the training set with the hybrid A* guide, an in-memory replay
//! buffer and the SAC learner take turns, with a progress line, a learning-curve CSV and
//! periodic checkpoints.

use crate::config::Config;
use anyhow::{Context, Result, bail};
use escape_actor::{EnvPool, Task, TaskPool};
use escape_policy::inference::Policy;
use escape_policy::weights::{Counters, encode_actor, save_checkpoint};
use escape_policy::{Batch, ObservationShape, PolicyConfig, Sac};
use escape_sim::Observation;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// Method: ours (mask + guide), sac-am (mask only), sac-hy (guide only), sac (neither),
    /// ppo (on-policy, the same network, mask on).
    #[arg(long, default_value = "ours")]
    pub method: escape_policy::Method,
    /// Stop after this many minutes of wall clock.
    #[arg(long, default_value_t = 60.0)]
    pub minutes: f64,
    /// Stop after this many environment steps (0 = no limit).
    #[arg(long, default_value_t = 0)]
    pub env_steps: u64,
    /// Environments stepped together (their actions come from one batched inference).
    #[arg(long, default_value_t = 8)]
    pub envs: usize,
    /// Train on these categories of the training set (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "simple,N,N+C,N+C+S,N+C+S+L")]
    pub categories: Vec<String>,
    /// Output folder: learner.ckpt, actor.weights, curve.csv, config.toml.
    #[arg(long, default_value = "runs/default")]
    pub out: PathBuf,
    /// Environment steps per SAC update (the inverse of the update ratio; SPEC's
    /// samples-per-insert 16 at batch 256 is 16).
    #[arg(long, default_value_t = 16)]
    pub steps_per_update: u64,
    /// Transitions collected before the first update.
    #[arg(long, default_value_t = 5000)]
    pub learning_starts: usize,
    /// Replay capacity, transitions.
    #[arg(long, default_value_t = 200_000)]
    pub replay: usize,
    /// Probability that an episode is guided by A* at the start of training, falling
    /// linearly to `guide_end` at the end.
    #[arg(long, default_value_t = 0.5)]
    pub guide_start: f64,
    #[arg(long, default_value_t = 0.1)]
    pub guide_end: f64,
    /// Seed of the run (environments, replay sampling, exploration).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Actor processes' worth of environments (each an actor with --envs environments,
    /// streaming to the replay over loopback gRPC).
    #[arg(long, default_value_t = 1)]
    pub actors: usize,
    /// Stop after this many learner updates in all (0 = no limit).
    #[arg(long, default_value_t = 0)]
    pub max_updates: u64,
    /// Evaluate the newest weights greedily every this many minutes (0 = never), on
    /// --eval-per-category episodes per category of the test set; written to eval.csv.
    #[arg(long, default_value_t = 10.0)]
    pub eval_every: f64,
    #[arg(long, default_value_t = 10)]
    pub eval_per_category: usize,
    /// Train in one loop without the services: environments, an in-memory replay and the
    /// learner take turns on one thread (--steps-per-update, --learning-starts, --replay
    /// and --guide-start/--guide-end apply here; the services read [replay] and [actor]).
    /// PPO always trains this way.
    #[arg(long)]
    pub in_process: bool,
}

/// The in-process trainer's replay: the replay server's table (escape-replay), in memory,
/// with uniform sampling, fed and read in the same quantised form as over the wire.
pub struct Replay {
    table: escape_replay::table::Table,
}

impl Replay {
    pub fn new(capacity: usize, beams: usize, actions: usize) -> Self {
        let layout = escape_replay::table::Layout { beams, actions };
        Self {
            table: escape_replay::table::Table::new(layout, capacity, escape_replay::table::Sampler::Uniform),
        }
    }

    pub fn len(&self) -> usize {
        self.table.len()
    }

    pub fn is_empty(&self) -> bool {
        self.table.len() == 0
    }

    pub fn push(
        &mut self,
        obs: &Observation,
        action: usize,
        reward: f32,
        terminated: bool,
        next: &Observation,
    ) {
        let (o, n) = (crate::wire::observation(obs), crate::wire::observation(next));
        self.table.push(&escape_replay::table::Record {
            lidar_q16: &o.lidar_q16,
            target: &o.target,
            mask_q8: &o.mask_q8,
            action: action as u8,
            reward,
            terminated,
            next_lidar_q16: &n.lidar_q16,
            next_target: &n.target,
            next_mask_q8: &n.mask_q8,
            weights_version: 0,
            priority: 0.0,
        });
    }

    pub fn sample(&self, n: usize, rng: &mut ChaCha8Rng) -> Batch {
        crate::wire::columns(&self.table.sample(n, rng))
    }
}

/// The training loop's parts, so that tests can drive it on their own tasks.
pub struct Trainer {
    pub sac: Sac,
    pub replay: Replay,
    pub shape: ObservationShape,
    pub pool: EnvPool,
    rng: ChaCha8Rng,
}

impl Trainer {
    pub fn new(config: &Config, policy: PolicyConfig, envs: usize, replay: usize, seed: u64) -> Result<Self> {
        let pool = EnvPool::new(config, &policy, envs, seed)?;
        let shape = pool.shape();
        Ok(Self {
            sac: Sac::seeded(policy, shape, seed),
            replay: Replay::new(replay.max(1000), shape.beams, shape.actions),
            shape,
            pool,
            rng: ChaCha8Rng::seed_from_u64(seed),
        })
    }

    /// Steps every environment once (new tasks from `next_task` where an episode ended),
    /// and returns how many steps were taken.
    pub fn step(
        &mut self,
        next_task: &mut dyn FnMut(&mut ChaCha8Rng) -> Task,
        guide_probability: f64,
    ) -> usize {
        self.pool
            .reset_finished(&mut self.rng, next_task, Some(guide_probability))
            .expect("training tasks start free");
        let policy = Policy::from_actor(&self.sac.actor, self.sac.config.clone(), self.shape);
        let steps = self.pool.step(&policy, &mut self.rng).expect("observations have the policy's shape");
        for s in &steps {
            self.replay.push(&s.obs, s.action, s.reward, s.terminated, &s.next);
        }
        steps.len()
    }

    pub fn update(&mut self) -> escape_policy::UpdateStats {
        let batch = self.replay.sample(self.sac.config.batch, &mut self.rng);
        self.sac.update(&batch)
    }
}

/// PPO's on-policy loop over the same environments.
pub struct PpoRunner {
    pub ppo: escape_policy::ppo::Ppo,
    pub pool: EnvPool,
    rng: ChaCha8Rng,
}

impl PpoRunner {
    pub fn new(config: &Config, policy: PolicyConfig, envs: usize, seed: u64) -> Result<Self> {
        let pool = EnvPool::new(config, &policy, envs, seed)?;
        let ppo = escape_policy::ppo::Ppo::seeded(
            policy,
            escape_policy::ppo::PpoConfig::default(),
            pool.shape(),
            seed,
        );
        Ok(Self { ppo, pool, rng: ChaCha8Rng::seed_from_u64(seed) })
    }

    /// Collects `steps` steps of every environment with the current policy.
    pub fn collect(
        &mut self,
        next_task: &mut dyn FnMut(&mut ChaCha8Rng) -> Task,
        steps: usize,
    ) -> escape_policy::ppo::Rollout {
        let n = self.pool.len();
        let shape = self.ppo.shape;
        let mut r = escape_policy::ppo::Rollout { envs: n, steps, ..Default::default() };
        for _ in 0..steps {
            self.pool.reset_finished(&mut self.rng, next_task, None).expect("training tasks start free");
            let policy = Policy::from_actor(&self.ppo.actor, self.ppo.config.clone(), shape);
            let (l, t, m) = self.pool.observations();
            let values = self.ppo.values(&l, &t, &m, n);
            r.lidar.extend(l);
            r.target.extend(t);
            r.mask.extend(m);
            let stepped = self.pool.step(&policy, &mut self.rng).expect("policy-shaped observations");
            for (i, s) in stepped.iter().enumerate() {
                r.action.push(s.action as i64);
                r.log_prob.push(s.prob.max(1e-12).ln());
                r.value.push(values[i]);
                r.reward.push(s.reward);
                r.done.push(s.outcome.is_some());
            }
            let (l, t, m) = escape_actor::pool::flatten(stepped.iter().map(|s| &s.next));
            let next_values = self.ppo.values(&l, &t, &m, n);
            for (i, s) in stepped.iter().enumerate() {
                r.next_value.push(if s.terminated { 0.0 } else { next_values[i] });
            }
        }
        r
    }
}

/// `escape train --method ppo`: rollouts of 128 steps per environment, then PPO epochs.
fn run_ppo(args: &TrainArgs, config: &Config, policy: PolicyConfig, tasks: &TaskPool) -> Result<ExitCode> {
    let mut runner = PpoRunner::new(config, policy, args.envs, args.seed)?;
    let mut curve = std::fs::File::create(args.out.join("curve.csv"))?;
    writeln!(curve, "seconds,env_steps,updates,episodes,success_recent,policy_loss,entropy,value_loss")?;
    let start = Instant::now();
    let limit = args.minutes * 60.0;
    loop {
        let elapsed = start.elapsed().as_secs_f64();
        if elapsed >= limit || (args.env_steps > 0 && runner.pool.env_steps >= args.env_steps) {
            break;
        }
        let mut next = |rng: &mut ChaCha8Rng| tasks.pick(rng).clone();
        let rollout = runner.collect(&mut next, 128);
        let mut rng = ChaCha8Rng::seed_from_u64(args.seed ^ runner.ppo.updates);
        let stats = runner.ppo.update(&rollout, &mut rng);
        let elapsed = start.elapsed().as_secs_f64();
        eprintln!(
            "[{elapsed:>6.0} s] env steps {:>8} ({:.0}/s)  updates {:>6}  episodes {:>5}  success(last {}) {:.2}  entropy {:.2}  value loss {:.4}",
            runner.pool.env_steps,
            runner.pool.env_steps as f64 / elapsed,
            runner.ppo.updates,
            runner.pool.episodes,
            runner.pool.recent.len(),
            runner.pool.recent.success_rate(),
            stats.entropy,
            stats.value_loss
        );
        writeln!(
            curve,
            "{elapsed:.1},{},{},{},{:.4},{:.5},{:.4},{:.5}",
            runner.pool.env_steps,
            runner.ppo.updates,
            runner.pool.episodes,
            runner.pool.recent.success_rate(),
            stats.policy_loss,
            stats.entropy,
            stats.value_loss
        )?;
        curve.flush()?;
    }
    let w = encode_actor(&runner.ppo.actor, &runner.ppo.config, &runner.ppo.shape, runner.ppo.updates)?;
    escape_sim::scenario::write_atomic(&args.out.join("actor.weights"), &w)?;
    eprintln!(
        "done: {} env steps, {} PPO minibatch updates; weights {}",
        runner.pool.env_steps,
        runner.ppo.updates,
        args.out.join("actor.weights").display()
    );
    Ok(ExitCode::SUCCESS)
}

pub fn run(args: &TrainArgs, config: &Config) -> Result<ExitCode> {
    if !args.in_process && !args.method.on_policy() {
        crate::learner::policy_for(config, args.method)?;
        return crate::services::train_cluster(
            &crate::services::ClusterPlan {
                method: args.method,
                actors: args.actors,
                envs: args.envs,
                categories: args.categories.clone(),
                out: args.out.clone(),
                minutes: args.minutes,
                env_steps: args.env_steps,
                max_updates: args.max_updates,
                seed: args.seed,
                eval_every_minutes: args.eval_every,
                eval_per_category: args.eval_per_category,
            },
            config,
        );
    }
    let policy = args.method.policy(config.policy.clone());
    let guide_on = args.method.guided();
    if args.envs == 0 || args.steps_per_update == 0 {
        bail!("--envs and --steps-per-update must be at least 1");
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let t0 = Instant::now();
    let tasks = escape_actor::training_tasks(config, &args.categories, 2)?;
    eprintln!(
        "escape train: method {}, {} training scenarios ({}), generated in {:.1} s; writing to {}",
        args.method,
        tasks.len(),
        tasks.describe(),
        t0.elapsed().as_secs_f64(),
        args.out.display()
    );
    std::fs::write(args.out.join("config.toml"), config.run_toml(args.method.name(), policy.clone()))?;
    if args.method.on_policy() {
        return run_ppo(args, config, policy, &tasks);
    }
    let mut trainer = Trainer::new(config, policy, args.envs, args.replay, args.seed)?;
    let mut curve = std::fs::File::create(args.out.join("curve.csv"))?;
    writeln!(
        curve,
        "seconds,env_steps,updates,episodes,success_recent,alpha,entropy,critic_loss,guided_fraction"
    )?;
    let start = Instant::now();
    let limit = args.minutes * 60.0;
    let (mut last_print, mut last_ckpt) = (0.0f64, 0.0f64);
    let mut stats = escape_policy::UpdateStats::default();
    let mut owed = 0.0f64;
    let save = |trainer: &Trainer| -> Result<()> {
        let mut counters = Counters::new();
        counters.insert("env_steps".into(), trainer.pool.env_steps);
        counters.insert("episodes".into(), trainer.pool.episodes);
        save_checkpoint(&args.out.join("learner.ckpt"), &trainer.sac, &counters)?;
        let w = encode_actor(&trainer.sac.actor, &trainer.sac.config, &trainer.shape, trainer.sac.updates)?;
        escape_sim::scenario::write_atomic(&args.out.join("actor.weights"), &w)?;
        Ok(())
    };
    loop {
        let elapsed = start.elapsed().as_secs_f64();
        if elapsed >= limit || (args.env_steps > 0 && trainer.pool.env_steps >= args.env_steps) {
            break;
        }
        let progress = (elapsed / limit).max(if args.env_steps > 0 {
            trainer.pool.env_steps as f64 / args.env_steps as f64
        } else {
            0.0
        });
        let p_guide = if guide_on {
            args.guide_start + (args.guide_end - args.guide_start) * progress.min(1.0)
        } else {
            0.0
        };
        let mut next = |rng: &mut ChaCha8Rng| tasks.pick(rng).clone();
        let n = trainer.step(&mut next, p_guide);
        if trainer.replay.len() >= args.learning_starts {
            owed += n as f64 / args.steps_per_update as f64;
            while owed >= 1.0 {
                stats = trainer.update();
                owed -= 1.0;
            }
        }
        let elapsed = start.elapsed().as_secs_f64();
        if elapsed - last_print >= 5.0 {
            last_print = elapsed;
            let guided = trainer.pool.guided_steps as f64 / trainer.pool.env_steps.max(1) as f64;
            eprintln!(
                "[{:>6.0} s] env steps {:>8} ({:.0}/s)  updates {:>6} ({:.1}/s)  episodes {:>5}  success(last {}) {:.2}  alpha {:.3}  entropy {:.2}  guided {:.2}",
                elapsed,
                trainer.pool.env_steps,
                trainer.pool.env_steps as f64 / elapsed,
                trainer.sac.updates,
                trainer.sac.updates as f64 / elapsed,
                trainer.pool.episodes,
                trainer.pool.recent.len(),
                trainer.pool.recent.success_rate(),
                stats.alpha,
                stats.entropy,
                guided
            );
            writeln!(
                curve,
                "{elapsed:.1},{},{},{},{:.4},{:.4},{:.4},{:.5},{guided:.4}",
                trainer.pool.env_steps,
                trainer.sac.updates,
                trainer.pool.episodes,
                trainer.pool.recent.success_rate(),
                stats.alpha,
                stats.entropy,
                stats.critic_loss
            )?;
            curve.flush()?;
        }
        if elapsed - last_ckpt >= 300.0 {
            last_ckpt = elapsed;
            save(&trainer)?;
        }
    }
    save(&trainer)?;
    eprintln!(
        "done: {} env steps, {} updates, {} episodes in {:.0} s; recent success {:.2}; checkpoint {}",
        trainer.pool.env_steps,
        trainer.sac.updates,
        trainer.pool.episodes,
        start.elapsed().as_secs_f64(),
        trainer.pool.recent.success_rate(),
        args.out.join("learner.ckpt").display()
    );
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;
    use escape_sim::{Env, EnvSpec, Outcome, Pose, World};
    use rand::Rng;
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
            for _ in 0..60 {
                let d = policy.act::<ChaCha8Rng>(&obs.lidar, &obs.target, &obs.mask, None).unwrap();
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

    /// SAC learns the near-target task: greedy, on fresh directions.
    #[test]
    fn learns_to_reach_a_near_target_in_an_open_room() {
        let _turn = BURN_RNG.lock().unwrap_or_else(|e| e.into_inner());
        let config = Config::default();
        // Seed 2: 0/20 untrained. (Seed 5's untrained ReLU network happens to solve 19/20,
        // which the check below would refuse as proving nothing.)
        let mut trainer = Trainer::new(&config, small_policy(), 8, 50_000, 2).unwrap();
        let before = greedy_successes(&trainer.sac.actor, &trainer.sac.config, &config);
        let world = open_room();
        let mut next = |rng: &mut ChaCha8Rng| near_target(&world, rng);
        while trainer.pool.env_steps < 12_000 {
            let n = trainer.step(&mut next, 0.0);
            if trainer.replay.len() >= 500 {
                for _ in 0..(n / 4).max(1) {
                    trainer.update();
                }
            }
        }
        let successes = greedy_successes(&trainer.sac.actor, &trainer.sac.config, &config);
        println!(
            "near-target task: {before}/20 greedy successes untrained, {successes}/20 after {} env steps, {} updates",
            trainer.pool.env_steps, trainer.sac.updates
        );
        assert!(
            before <= 8,
            "the untrained policy already reaches the target {before}/20 times: the task proves nothing"
        );
        assert!(successes >= 16, "only {successes}/20");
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
            let r = runner.collect(&mut next, 64);
            runner.ppo.update(&r, &mut rng);
        }
        let successes = greedy_successes(&runner.ppo.actor, &runner.ppo.config, &config);
        println!(
            "ppo near-target task: {successes}/20 greedy successes after {} env steps",
            runner.pool.env_steps
        );
        assert!(successes >= 14, "only {successes}/20");
    }
}
