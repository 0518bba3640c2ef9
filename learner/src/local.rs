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

use crate::SacLearner;
use anyhow::{Context, Result};
use escape_actor::{Adder, EnvPool, Stepped, Task};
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
        let limiter = RateLimiter::new(
            replay.samples_per_insert,
            replay.min_size,
            replay.error_buffer,
            replay.capacity as u64,
            batch as u64,
        )
        .context("the in-process replay")?;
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

/// SAC trained in one loop: the pool steps, its transitions go into the local replay, and
/// the learner takes every batch the limiter allows.
pub struct SacTrainer {
    pub learner: SacLearner,
    pub replay: LocalReplay,
    pub shape: ObservationShape,
    pub pool: EnvPool,
    guided: bool,
    actor: escape_config::ActorConfig,
    rng: ChaCha8Rng,
}

impl SacTrainer {
    /// A fresh network of `policy` (seeded), `envs` environments, the `[replay]` table; A*
    /// guidance on the `[actor]` schedule (by update count) when `guided`.
    pub fn new(config: &Config, policy: PolicyConfig, guided: bool, envs: usize, seed: u64) -> Result<Self> {
        let pool = EnvPool::new(config, &policy, envs, seed)?;
        let shape = pool.shape();
        let replay =
            LocalReplay::new(&config.replay, policy.batch, shape, escape_config::field_bounds(config))?;
        Ok(Self {
            learner: SacLearner::new(escape_policy::Sac::seeded(policy, shape, seed)),
            replay,
            shape,
            pool,
            guided,
            actor: config.actor.clone(),
            rng: ChaCha8Rng::seed_from_u64(seed),
        })
    }

    /// As [`SacTrainer::new`], on the run folder `out`: the learner resumed from
    /// `<out>/learner.ckpt` when it is there, with its versions above the folder's mark and
    /// the environment counters of its checkpoint ([`SacLearner::open`], as the services'
    /// learner starts). The table is in memory: a resumed run fills it again to `min_size`
    /// before it updates. Also the version mark, and whether it resumed.
    pub fn open(
        config: &Config,
        policy: PolicyConfig,
        guided: bool,
        envs: usize,
        seed: u64,
        out: &std::path::Path,
    ) -> Result<(Self, crate::VersionMark, bool)> {
        let mut t = Self::new(config, policy.clone(), guided, envs, seed)?;
        let o = SacLearner::open(
            out,
            &policy,
            t.shape,
            seed,
            config.learner.max_skipped_updates,
            &config.learner.device,
        )?;
        t.learner = o.learner;
        t.pool.env_steps = o.counters.get("env_steps").copied().unwrap_or(0);
        t.pool.episodes = o.counters.get("episodes").copied().unwrap_or(0);
        Ok((t, o.mark, o.resumed))
    }

    /// The probability that an episode starting now is guided.
    pub fn guide_probability(&self) -> f64 {
        if self.guided { self.actor.guide_probability(self.learner.sac.updates) } else { 0.0 }
    }

    /// Steps every environment once (new tasks from `next_task` where an episode ended)
    /// into the replay; returns how many steps were taken.
    pub fn step(&mut self, next_task: &mut dyn FnMut(&mut ChaCha8Rng) -> Task) -> Result<usize> {
        let p = self.guide_probability();
        self.pool.reset_finished(&mut self.rng, next_task, Some(p))?;
        let s = &self.learner.sac;
        let policy = Policy::from_actor(&s.actor, s.config.clone(), self.shape);
        let steps = self.pool.step(&policy, &mut self.rng)?;
        let version = self.learner.version();
        for s in &steps {
            self.replay.add(s, version)?;
        }
        Ok(steps.len())
    }

    /// Updates on every batch the limiter allows now; the last applied update's figures, if
    /// any. Fails once the learner gives up on non-finite updates.
    pub fn train(&mut self) -> Result<Option<UpdateStats>> {
        let mut last = None;
        while let Some(batch) = self.replay.next_batch(&mut self.rng) {
            if let Some(s) = self.learner.update(&batch)? {
                last = Some(s);
            }
        }
        Ok(last)
    }
}

/// PPO's on-policy loop over the same environments (`[ppo]`).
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
        let n = self.pool.len();
        let shape = self.ppo.shape;
        let mut r = escape_policy::ppo::Rollout { envs: n, steps, ..Default::default() };
        for _ in 0..steps {
            self.pool.reset_finished(&mut self.rng, next_task, None)?;
            let policy = Policy::from_actor(&self.ppo.actor, self.ppo.config.clone(), shape);
            let (l, t, m) = self.pool.observations();
            let values = self.ppo.values(&l, &t, &m, n);
            r.lidar.extend(l);
            r.target.extend(t);
            r.mask.extend(m);
            let stepped = self.pool.step(&policy, &mut self.rng)?;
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
        Ok(r)
    }
}
