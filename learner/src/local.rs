//! The learner fed from memory (`escape train --in-process`, and PPO): the environments of
//! an [`EnvPool`], a local replay table and the learner take turns on one thread.
//!
//! [`LocalReplay`] is the local batch source: the replay server's table, filled and read in
//! the same quantised form as over the wire, behind the same [`RateLimiter`] as the server,
//! built from the same `[replay]` section (capacity, min_size, samples_per_insert,
//! error_buffer). So the in-process trainer and the services update at one ratio: with
//! SPEC's samples-per-insert 16 at batch 256, one update per 16 environment steps once
//! `min_size` transitions are in, after a first run of updates as wide as the band
//! (`error_buffer`) allows — as a learner does that finds a full enough server table.

use crate::curve::Row;
use crate::learning::{BatchSource, Learning};
use crate::ppo::{PpoLearner, PpoStart, PpoUpdate};
use crate::training::{At, Run, Stop, Turn};
use crate::{Learner, SacLearner};
use anyhow::{Context, Result};
use escape_actor::{Actor, Adder, EnvPool, Stepped, Task, TaskPool, WeightsSource};
use escape_config::{Config, ReplayConfig};
use escape_policy::inference::Policy;
use escape_policy::{Batch, ObservationShape, PolicyConfig, UpdateStats};
use escape_replay::codec;
use escape_replay::limiter::RateLimiter;
use escape_replay::table::{Layout, Sampler, Table};
use escape_replay::wire;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// A replay table in memory, fed and sampled through the server's rate limiter; every
/// transition checked on insert by the server's own codec.
pub struct LocalReplay {
    table: Table,
    limiter: RateLimiter,
    batch: usize,
    bounds: escape_replay::FieldBounds,
    /// Transitions inserted with the A* guide acting, and cut off by the step limit (the
    /// server's `guided_inserted` and `truncated_inserted`).
    pub guided: u64,
    pub truncated: u64,
}

impl LocalReplay {
    /// The table and limiter of `[replay]` for batches of `batch` (the limiter refuses a
    /// band that could deadlock, as the server does).
    pub fn new(
        replay: &ReplayConfig,
        batch: usize,
        shape: ObservationShape,
        bounds: escape_replay::FieldBounds,
    ) -> Result<Self> {
        let limiter = RateLimiter::of(replay, batch as u64).context("the in-process replay")?;
        let sampler = Sampler::of(replay.prioritized, replay.priority_exponent);
        let layout = Layout { beams: shape.beams, actions: shape.actions };
        Ok(Self {
            table: Table::new(layout, replay.capacity, sampler),
            limiter,
            batch,
            bounds,
            guided: 0,
            truncated: 0,
        })
    }

    pub fn len(&self) -> usize {
        self.table.len()
    }

    pub fn is_empty(&self) -> bool {
        self.table.len() == 0
    }

    /// The limiter's insert and sample counts (transitions).
    pub fn counts(&self) -> (u64, u64) {
        (self.limiter.inserts, self.limiter.samples)
    }

    /// The next batch, if the limiter allows a sample now (the table holds `min_size` and
    /// the learner is not ahead of the ratio); `None` means: step the environments.
    pub fn next_batch(&mut self, rng: &mut ChaCha8Rng) -> Option<Batch> {
        if !self.limiter.can_sample(self.batch as u64, self.table.len() as u64) {
            return None;
        }
        self.limiter.samples += self.batch as u64;
        Some(wire::columns(&self.table.sample(self.batch, rng)))
    }
}

/// The local adder: straight into the table (the in-process loop never waits here: it
/// updates until the limiter allows no more samples before it steps again).
impl Adder for LocalReplay {
    fn add(&mut self, s: &Stepped, version: u64) -> Result<()> {
        let t = escape_actor::transition(s, version);
        // A transition of our own simulator that the server would refuse is a bug here, not
        // bad input: stop, naming the field, rather than train on it.
        let record = codec::validate(&t, 0, self.table.layout(), self.bounds).map_err(|r| {
            anyhow::anyhow!("the in-process replay refused a transition: {}: {}", r.field, r.reason)
        })?;
        self.table.push(&record);
        self.limiter.inserts += 1;
        self.guided += t.guided as u64;
        self.truncated += t.truncated as u64;
        Ok(())
    }

    fn flush(&mut self) -> Result<()> {
        Ok(())
    }
}

/// The local weights source: the learner's own actor, at its version now.
struct Current<'a>(&'a SacLearner);

impl WeightsSource for Current<'_> {
    fn with_policy(&mut self, act: &mut dyn FnMut(&Policy, u64) -> Result<()>) -> Result<bool> {
        let s = &self.0.sac;
        act(&Policy::from_actor(&s.actor, s.config.clone(), s.shape), self.0.version())?;
        Ok(true)
    }
}

/// The local batch source: whatever the rate limiter allows now.
impl BatchSource for (&mut LocalReplay, &mut ChaCha8Rng) {
    fn next_batch(&mut self, _version: u64) -> Option<(Batch, f64)> {
        self.0.next_batch(self.1).map(|b| (b, 0.0))
    }
}

/// SAC trained in one loop: the one actor loop ([`Actor::step`], the learner's own weights)
/// steps the pool into the local replay, and the one learner loop ([`Learning::run`])
/// takes every batch the limiter allows — the parts of the services, wired in one thread.
pub struct SacTrainer {
    pub learning: Learning,
    pub replay: LocalReplay,
    pub actor: Actor,
}

impl SacTrainer {
    /// A trainer on the run folder `out`: the learner resumed from `<out>/learner.ckpt`
    /// when it is there, with its versions above the folder's mark and the environment
    /// counters of its checkpoint ([`SacLearner::open`], as the services' learner starts),
    /// else a fresh network of `policy` (seeded); `envs` environments, the `[replay]`
    /// table; A* guidance on the `[actor]` schedule when `guided`; at most `max_updates`
    /// updates in all (0: no limit). The table is in memory: a resumed run fills it again
    /// to `min_size` before it updates.
    pub fn open(
        config: &Config,
        policy: PolicyConfig,
        guided: bool,
        envs: usize,
        seed: u64,
        out: &std::path::Path,
        max_updates: u64,
    ) -> Result<Self> {
        let mut pool = EnvPool::new(config, &policy, envs, seed)?;
        let shape = pool.shape();
        let replay =
            LocalReplay::new(&config.replay, policy.batch, shape, escape_config::field_bounds(config))?;
        let o = SacLearner::open(out, &policy, shape, seed, &config.learner)?;
        pool.env_steps = o.counters.env_steps;
        pool.episodes = o.counters.episodes;
        let learning = Learning::start(o, out, &config.learner, max_updates, Box::new(|_| {}))?;
        Ok(Self { learning, replay, actor: Actor::new(pool, seed, guided, config.actor.clone()) })
    }

    pub fn pool(&self) -> &EnvPool {
        &self.actor.pool
    }

    pub fn learner(&self) -> &SacLearner {
        &self.learning.learner
    }

    /// The probability that an episode starting now is guided.
    pub fn guide_probability(&self) -> f64 {
        self.actor.guide_probability(self.learning.learner.version())
    }

    /// Steps every environment once (new tasks from `next_task` where an episode ended)
    /// into the replay; returns how many steps were taken.
    pub fn step(&mut self, next_task: &mut dyn FnMut(&mut ChaCha8Rng) -> Task) -> Result<usize> {
        let steps = self.actor.step(&mut Current(&self.learning.learner), next_task, &mut self.replay)?;
        let pool = &self.actor.pool;
        self.learning.counters.env_steps = pool.env_steps;
        self.learning.counters.episodes = pool.episodes;
        Ok(steps.map_or(0, |s| s.len()))
    }

    /// Updates on every batch the limiter allows now (checkpoints and `max_updates` as the
    /// services' learner); the last applied update's figures, if any. Fails once the
    /// learner gives up on non-finite updates.
    pub fn train(&mut self) -> Result<Option<UpdateStats>> {
        let before = self.learning.updates();
        // One random stream for the environments and the sampling, as one loop has.
        self.learning.run(&mut (&mut self.replay, &mut self.actor.rng), &|| false, &mut |_| {})?;
        Ok(self.learning.last.filter(|_| self.learning.updates() > before).map(|(s, _)| s))
    }

    /// The end of the run: the final checkpoint (see [`Learning::finish`]).
    pub fn finish(self) -> Result<()> {
        self.learning.finish()
    }
}

/// `escape train --in-process`: a [`SacTrainer`] on tasks drawn from `tasks`, as a [`Run`]
/// of the one driver (a progress line every 5 s).
pub struct SacRun {
    pub trainer: SacTrainer,
    tasks: std::sync::Arc<TaskPool>,
    stats: UpdateStats,
}

impl SacRun {
    pub fn new(trainer: SacTrainer, tasks: std::sync::Arc<TaskPool>) -> Self {
        Self { trainer, tasks, stats: UpdateStats::default() }
    }

    /// The end of the run (`trained_s` in all; None: as the last turn counted it): the final
    /// checkpoint, and a closing line.
    pub fn finish(mut self, trained_s: Option<f64>) -> Result<()> {
        let t = &mut self.trainer;
        if let Some(s) = trained_s {
            t.learning.counters.set_trained_s(s);
        }
        let trained_s = t.learning.counters.trained_s();
        let (env_steps, updates, episodes) = (t.pool().env_steps, t.learning.updates(), t.pool().episodes);
        let success = t.pool().recent.success_rate();
        let ckpt = t.learning.checkpoint_path().to_path_buf();
        self.trainer.finish()?;
        eprintln!(
            "done: {env_steps} env steps, {updates} updates, {episodes} episodes in {trained_s:.0} s of training; recent success {success:.2}; checkpoint {}",
            ckpt.display()
        );
        Ok(())
    }
}

impl Run for SacRun {
    fn at(&self) -> At {
        At { env_steps: self.trainer.pool().env_steps, updates: self.trainer.learning.updates() }
    }

    fn trained_before_s(&self) -> f64 {
        self.trainer.learning.counters.trained_s()
    }

    fn turn(&mut self, trained_s: f64) -> Result<Turn> {
        if self.trainer.learning.reached_max() {
            return Ok(Turn::Done(Stop::MaxUpdates));
        }
        self.trainer.learning.counters.set_trained_s(trained_s);
        let tasks = std::sync::Arc::clone(&self.tasks);
        let mut next = |rng: &mut ChaCha8Rng| tasks.pick(rng).clone();
        self.trainer.step(&mut next)?;
        if let Some(s) = self.trainer.train()? {
            self.stats = s;
        }
        Ok(Turn::Go)
    }

    fn print_every_s(&self) -> f64 {
        5.0
    }

    fn progress(&mut self, elapsed_s: f64, trained_s: f64) -> (String, Row) {
        let (pool, updates) = (self.trainer.pool(), self.trainer.learning.updates());
        let guided = pool.guided_steps as f64 / pool.env_steps.max(1) as f64;
        let s = &self.stats;
        let line = format!(
            "env steps {:>8} ({:.0}/s)  updates {updates:>6} ({:.1}/s)  episodes {:>5}  success(last {}) {:.2}  alpha {:.3}  entropy {:.2}  guided {guided:.2}",
            pool.env_steps,
            pool.env_steps as f64 / elapsed_s.max(1e-9),
            updates as f64 / elapsed_s.max(1e-9),
            pool.episodes,
            pool.recent.len(),
            pool.recent.success_rate(),
            s.alpha,
            s.entropy,
        );
        let row = Row {
            alpha: Some(s.alpha),
            critic_loss: Some(s.critic_loss),
            guided_fraction: Some(guided),
            ..pool_row(pool, updates, trained_s, s.entropy)
        };
        (line, row)
    }

    fn live_weights(&self) -> Result<Option<Vec<u8>>> {
        Ok(self.trainer.learner().weights()?.map(|w| w.data.to_vec()))
    }
}

/// PPO's collector over the environments of an [`EnvPool`]: rollouts of `steps` steps of
/// every environment with a PPO actor (the tests' loop without a run folder; a run is a
/// [`PpoTrainer`]).
pub struct PpoRunner {
    pub ppo: escape_policy::ppo::Ppo,
    pub pool: EnvPool,
    rng: ChaCha8Rng,
}

impl PpoRunner {
    pub fn new(config: &Config, policy: PolicyConfig, envs: usize, seed: u64) -> Result<Self> {
        let pool = EnvPool::new(config, &policy, envs, seed)?;
        let ppo = escape_policy::ppo::Ppo::seeded(policy, config.ppo.clone(), pool.shape(), seed);
        Ok(Self { ppo, pool, rng: ChaCha8Rng::seed_from_u64(seed) })
    }

    /// Collects `steps` steps of every environment with the current policy.
    pub fn collect(
        &mut self,
        next_task: &mut dyn FnMut(&mut ChaCha8Rng) -> Task,
        steps: usize,
    ) -> Result<escape_policy::ppo::Rollout> {
        collect(&self.ppo, &mut self.pool, &mut self.rng, next_task, steps)
    }
}

/// `steps` steps of every environment of `pool` with `ppo`'s actor, as a rollout.
pub fn collect(
    ppo: &escape_policy::ppo::Ppo,
    pool: &mut EnvPool,
    rng: &mut ChaCha8Rng,
    next_task: &mut dyn FnMut(&mut ChaCha8Rng) -> Task,
    steps: usize,
) -> Result<escape_policy::ppo::Rollout> {
    let n = pool.len();
    let shape = ppo.shape;
    let mut r = escape_policy::ppo::Rollout { envs: n, steps, ..Default::default() };
    for _ in 0..steps {
        pool.reset_finished(rng, next_task, None)?;
        let policy = Policy::from_actor(&ppo.actor, ppo.config.clone(), shape);
        let (l, t, m) = pool.observations();
        let values = ppo.values(&l, &t, &m, n);
        r.lidar.extend(l);
        r.target.extend(t);
        r.mask.extend(m);
        let stepped = pool.step(&policy, rng)?;
        for (i, s) in stepped.iter().enumerate() {
            r.action.push(s.action as i64);
            r.log_prob.push(s.prob.max(1e-12).ln());
            r.value.push(values[i]);
            r.reward.push(s.reward);
            r.done.push(s.outcome.is_some());
        }
        let (l, t, m) = escape_actor::pool::flatten(stepped.iter().map(|s| &s.next));
        let next_values = ppo.values(&l, &t, &m, n);
        for (i, s) in stepped.iter().enumerate() {
            r.next_value.push(if s.terminated { 0.0 } else { next_values[i] });
        }
    }
    Ok(r)
}

/// `escape train --method ppo`: rollouts of `[ppo] rollout` steps per environment, each
/// an update of [`PpoLearner`] through the one learner loop ([`Learning`]: the version
/// mark, checkpoints every `learner.checkpoint_every_s` with the run's counters, the final
/// one), as a [`Run`] of the one driver. With `average > 0`, a copy of the weights at every
/// regular checkpoint and at the end (`<out>/copies/`, see [`keep_copy`]).
pub struct PpoTrainer {
    pub learning: Learning<PpoLearner>,
    pub pool: EnvPool,
    /// How it began.
    pub start: PpoStart,
    rng: ChaCha8Rng,
    tasks: std::sync::Arc<TaskPool>,
    rollout: usize,
    average: usize,
    out: std::path::PathBuf,
    last: Option<PpoUpdate>,
}

impl PpoTrainer {
    /// A PPO run on the folder `out` ([`PpoLearner::open`]: resumed from `<out>/ppo.ckpt`, or
    /// the actor from `init`, or fresh), `envs` environments on tasks drawn from `tasks`.
    #[expect(clippy::too_many_arguments, reason = "a run's parts, each named at its one caller")]
    pub fn open(
        config: &Config,
        policy: PolicyConfig,
        envs: usize,
        seed: u64,
        out: &std::path::Path,
        init: Option<&std::path::Path>,
        tasks: std::sync::Arc<TaskPool>,
        (max_updates, average): (u64, usize),
    ) -> Result<Self> {
        let mut pool = EnvPool::new(config, &policy, envs, seed)?;
        let (opened, start) = PpoLearner::open(out, &config.ppo, policy, pool.shape(), seed, init)?;
        pool.env_steps = opened.counters.env_steps;
        pool.episodes = opened.counters.episodes;
        let learning = Learning::start(opened, out, &config.learner, max_updates, Box::new(|_| {}))?;
        Ok(Self {
            learning,
            pool,
            start,
            rng: ChaCha8Rng::seed_from_u64(seed),
            tasks,
            rollout: config.ppo.rollout,
            average,
            out: out.to_path_buf(),
            last: None,
        })
    }

    /// The end of the run (`trained_s` in all; None: as the last turn counted it): the final
    /// checkpoint, and with `average` the last copy and `<out>/average.weights`.
    pub fn finish(mut self, trained_s: Option<f64>, config: &Config) -> Result<()> {
        if let Some(s) = trained_s {
            self.learning.counters.set_trained_s(s);
        }
        let trained_s = self.learning.counters.trained_s();
        let (env_steps, updates) = (self.pool.env_steps, self.learning.updates());
        let policy = self.learning.learner.ppo.config.clone();
        self.learning.finish()?;
        eprintln!(
            "done: {env_steps} env steps, {updates} PPO minibatch updates, {:.1} min trained; weights {}, checkpoint {} (resume: run the same command again)",
            trained_s / 60.0,
            self.out.join("actor.weights").display(),
            self.out.join(PpoLearner::CHECKPOINT).display()
        );
        if self.average > 0 {
            keep_copy(&self.out, updates)?;
            write_average(&self.out, self.average, config, &policy)?;
        }
        Ok(())
    }
}

impl Run for PpoTrainer {
    /// A line every 5 s (a rollout takes a fifth of a second on 2 cores: a line each would
    /// be 18,000 lines an hour), a curve row per rollout.
    fn print_every_s(&self) -> f64 {
        5.0
    }

    fn curve_every_s(&self) -> f64 {
        0.0
    }

    fn at(&self) -> At {
        At { env_steps: self.pool.env_steps, updates: self.learning.updates() }
    }

    fn trained_before_s(&self) -> f64 {
        self.learning.counters.trained_s()
    }

    fn turn(&mut self, trained_s: f64) -> Result<Turn> {
        if self.learning.reached_max() {
            return Ok(Turn::Done(Stop::MaxUpdates));
        }
        let tasks = std::sync::Arc::clone(&self.tasks);
        let mut next = |rng: &mut ChaCha8Rng| tasks.pick(rng).clone();
        let ppo = &self.learning.learner.ppo;
        let rollout = collect(ppo, &mut self.pool, &mut self.rng, &mut next, self.rollout)?;
        let c = &mut self.learning.counters;
        (c.env_steps, c.episodes) = (self.pool.env_steps, self.pool.episodes);
        c.set_trained_s(trained_s);
        let checkpoints = self.learning.checkpoints;
        self.last = self.learning.step(&rollout, 0.0)?;
        if self.average > 0 && self.learning.checkpoints > checkpoints && !self.learning.last_was_early {
            keep_copy(&self.out, self.learning.updates())?;
        }
        Ok(Turn::Go)
    }

    fn progress(&mut self, _elapsed_s: f64, trained_s: f64) -> (String, Row) {
        let (pool, updates) = (&self.pool, self.learning.updates());
        let PpoUpdate { stats, critic_only } = self.last.unwrap_or_default();
        let line = format!(
            "env steps {:>8} ({:.0}/s)  updates {updates:>6}  episodes {:>5}  success(last {}) {:.2}  entropy {:.2}  value loss {:.4}  KL {:.4}  clipped {:.2}  expl. var {:.2}{}",
            pool.env_steps,
            pool.env_steps as f64 / trained_s.max(1e-9),
            pool.episodes,
            pool.recent.len(),
            pool.recent.success_rate(),
            stats.entropy,
            stats.value_loss,
            stats.approx_kl,
            stats.clip_fraction,
            stats.explained_variance,
            if critic_only { "  (critic warm-up)" } else { "" }
        );
        let row = Row {
            policy_loss: Some(stats.policy_loss),
            value_loss: Some(stats.value_loss),
            approx_kl: (!critic_only).then_some(stats.approx_kl),
            clip_fraction: (!critic_only).then_some(stats.clip_fraction),
            explained_variance: Some(stats.explained_variance),
            ..pool_row(pool, updates, trained_s, stats.entropy)
        };
        (line, row)
    }

    fn live_weights(&self) -> Result<Option<Vec<u8>>> {
        Ok(self.learning.learner.weights()?.map(|w| w.data.to_vec()))
    }
}

/// The curve row of a run in one process: where its pool stands, `updates`, `seconds`
/// trained, and its last update's `entropy`.
fn pool_row(pool: &EnvPool, updates: u64, seconds: f64, entropy: f32) -> Row {
    Row {
        seconds,
        env_steps: pool.env_steps,
        updates,
        episodes: pool.episodes,
        success_recent: pool.recent.success_rate(),
        entropy,
        episode_return: pool.recent.mean_return(),
        ..Row::default()
    }
}

/// `--average`: a copy of `<out>/actor.weights` as `<out>/copies/actor-<updates>.weights`.
pub fn keep_copy(out: &std::path::Path, updates: u64) -> Result<()> {
    let dir = out.join("copies");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let from = out.join("actor.weights");
    let bytes = std::fs::read(&from).with_context(|| format!("reading {}", from.display()))?;
    escape_sim::files::write_atomic(&dir.join(format!("actor-{updates:010}.weights")), &bytes)?;
    Ok(())
}

/// `--average N`: the mean of the last `n` copies into `<out>/average.weights`.
pub fn write_average(out: &std::path::Path, n: usize, config: &Config, policy: &PolicyConfig) -> Result<()> {
    let dir = out.join("copies");
    let mut copies: Vec<std::path::PathBuf> = std::fs::read_dir(&dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "weights"))
        .collect();
    // The names carry the update count, zero-padded: their order is the run's.
    copies.sort();
    let last = &copies[copies.len().saturating_sub(n)..];
    let mut files = Vec::with_capacity(last.len());
    for p in last {
        files.push((
            p.display().to_string(),
            std::fs::read(p).with_context(|| format!("reading {}", p.display()))?,
        ));
    }
    let named: Vec<(&str, &[u8])> = files.iter().map(|(n, b)| (n.as_str(), b.as_slice())).collect();
    let mean = escape_policy::weights::average_actors(&named, policy, &escape_config::shape_of(config))?;
    escape_sim::files::write_atomic(&out.join("average.weights"), &mean)?;
    let list: String = last.iter().map(|p| format!("{}\n", p.display())).collect();
    escape_sim::files::write_atomic(&out.join("average.txt"), list.as_bytes())?;
    if last.len() < n {
        eprintln!("escape train: --average {n}: the run wrote {} copies; averaged them all", last.len());
    }
    eprintln!(
        "escape train: wrote {} (the mean of the last {} copies; average.txt lists them)",
        out.join("average.weights").display(),
        last.len()
    );
    Ok(())
}
