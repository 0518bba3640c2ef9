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
use crate::learning::{BatchSource, Learning};
use anyhow::{Context, Result};
use escape_actor::{Actor, Adder, EnvPool, Stepped, Task, WeightsSource};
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
        let o = SacLearner::open(
            out,
            &policy,
            shape,
            seed,
            config.learner.max_skipped_updates,
            &config.learner.device,
        )?;
        pool.env_steps = o.counters.get("env_steps").copied().unwrap_or(0);
        pool.episodes = o.counters.get("episodes").copied().unwrap_or(0);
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
        self.learning.counters.insert("env_steps".into(), pool.env_steps);
        self.learning.counters.insert("episodes".into(), pool.episodes);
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

/// How a PPO run began ([`PpoRunner::open`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PpoStart {
    /// From nothing.
    Fresh,
    /// From `ppo.ckpt`, after `trained_s` seconds of training.
    Resumed { trained_s: f64 },
    /// The actor from trained weights of `version` (its critic still to learn).
    FromWeights { version: u64 },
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

    /// A PPO run on the folder `out`: resumed from `<out>/ppo.ckpt` (the actor, the critic,
    /// both optimisers and the counters) when it is there; otherwise, with `init`, the actor
    /// from those trained weights (fine-tuning: its versions go on from the weights' own, so
    /// that a server holding them takes the fine-tuned ones as newer); otherwise fresh.
    pub fn open(
        config: &Config,
        policy: PolicyConfig,
        envs: usize,
        seed: u64,
        out: &std::path::Path,
        init: Option<&std::path::Path>,
    ) -> Result<(Self, PpoStart)> {
        let mut runner = Self::new(config, policy.clone(), envs, seed)?;
        let ckpt = out.join("ppo.ckpt");
        if ckpt.exists() {
            let bytes = std::fs::read(&ckpt).with_context(|| format!("reading {}", ckpt.display()))?;
            let (ppo, counters) = escape_policy::ppo::Ppo::decode_checkpoint(
                &bytes,
                policy,
                config.ppo.clone(),
                runner.ppo.shape,
                seed,
            )
            .with_context(|| {
                format!("{} (delete it, or pick another --out, to start afresh)", ckpt.display())
            })?;
            runner.ppo = ppo;
            runner.pool.env_steps = counters.get("env_steps").copied().unwrap_or(0);
            runner.pool.episodes = counters.get("episodes").copied().unwrap_or(0);
            let trained_s = counters.get("trained_ms").copied().unwrap_or(0) as f64 / 1000.0;
            return Ok((runner, PpoStart::Resumed { trained_s }));
        }
        if let Some(init) = init {
            let bytes =
                std::fs::read(init).with_context(|| format!("reading --init-weights {}", init.display()))?;
            let (actor, version) =
                escape_policy::weights::decode_actor(&bytes, &policy, &runner.ppo.shape, &runner.ppo.device)
                    .with_context(|| format!("--init-weights {}", init.display()))?;
            runner.ppo.actor = actor;
            runner.ppo.updates = version;
            return Ok((runner, PpoStart::FromWeights { version }));
        }
        Ok((runner, PpoStart::Fresh))
    }

    /// Writes `<out>/actor.weights` (stamped with the update count) and `<out>/ppo.ckpt`
    /// (with the counters and `trained_s`, the seconds trained), each atomically.
    pub fn save(&self, out: &std::path::Path, trained_s: f64) -> Result<()> {
        let p = &self.ppo;
        let w = escape_policy::weights::encode_actor(&p.actor, &p.config, &p.shape, p.updates)?;
        escape_sim::files::write_atomic(&out.join("actor.weights"), &w)?;
        let counters: escape_policy::weights::Counters = [
            ("env_steps".to_string(), self.pool.env_steps),
            ("episodes".to_string(), self.pool.episodes),
            ("trained_ms".to_string(), (trained_s * 1000.0) as u64),
        ]
        .into_iter()
        .collect();
        escape_sim::files::write_atomic(&out.join("ppo.ckpt"), &p.encode_checkpoint(&counters)?)?;
        Ok(())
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
