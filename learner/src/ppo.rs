//! PPO behind the [`Learner`] seam: [`PpoLearner`] learns from a rollout
//! ([`escape_policy::ppo::Rollout`]: `[ppo] rollout` steps of every environment, collected
//! with its own weights), epochs of clipped-surrogate minibatches per update, with the
//! bookkeeping SAC has: versions that only grow (the folder's [`VersionMark`]), nothing
//! non-finite applied, published or checkpointed, the checkpoint (`ppo.ckpt`: both networks,
//! both optimisers, the [`RunCounters`]) and `actor.weights` each written atomically.

use crate::{Diverged, Learner, Opened, RunCounters, VersionMark};
use anyhow::{Context, Result};
use escape_policy::ppo::{Ppo, PpoStats, Rollout};
use escape_policy::{ObservationShape, PolicyConfig, PpoConfig};
use escape_proto::v1::Weights;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use std::time::Instant;

/// The figures of one PPO update, and whether only the critic learned in it.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PpoUpdate {
    pub stats: PpoStats,
    /// The critic's warm-up after a start from trained actor weights: the actor untouched.
    pub critic_only: bool,
}

/// PPO and its bookkeeping.
pub struct PpoLearner {
    pub ppo: Ppo,
    /// The config hash of the network it trains.
    pub hash: u64,
    /// Published version = updates + this (see [`crate::SacLearner::version_offset`]).
    pub version_offset: u64,
    /// Rollouts still to come in which only the critic learns.
    pub warmup: usize,
    /// The run's seed: the minibatch order of an update is drawn from `seed ^ updates`, so a
    /// resumed run shuffles as the uninterrupted one would.
    seed: u64,
}

/// How a PPO run began ([`PpoLearner::open`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PpoStart {
    /// From nothing.
    Fresh,
    /// From `ppo.ckpt`.
    Resumed,
    /// The actor from trained weights of `version` (its critic still to learn alone for
    /// `ppo.critic_warmup` rollouts).
    FromWeights { version: u64 },
}

impl PpoLearner {
    pub fn new(ppo: Ppo, seed: u64) -> Self {
        let hash = escape_policy::config_hash(&ppo.config, &ppo.shape);
        Self { ppo, hash, version_offset: 0, warmup: 0, seed }
    }

    /// A PPO learner on the folder `out`: resumed from `<out>/ppo.ckpt` (the actor, the
    /// critic, both optimisers and the counters) when it is there; otherwise, with `init`,
    /// the actor from those trained weights (fine-tuning: its versions go on from the
    /// weights' own, so that a server holding them takes the fine-tuned ones as newer, and
    /// the critic learns alone first); otherwise fresh from `seed`. Its versions continue
    /// above every one the folder may have published.
    pub fn open(
        out: &Path,
        config: &PpoConfig,
        policy: PolicyConfig,
        shape: ObservationShape,
        seed: u64,
        init: Option<&Path>,
    ) -> Result<(Opened<Self>, PpoStart)> {
        let ckpt = out.join(Self::CHECKPOINT);
        // A fresh network only where one is kept (decoding a checkpoint seeds its own).
        let fresh = |policy: &PolicyConfig| Ppo::seeded(policy.clone(), config.clone(), shape, seed);
        let (mut learner, counters, start) = if ckpt.exists() {
            let bytes = std::fs::read(&ckpt).with_context(|| format!("reading {}", ckpt.display()))?;
            let (ppo, map) = Ppo::decode_checkpoint(&bytes, policy, config.clone(), shape, seed)
                .with_context(|| {
                    format!("{} (delete it, or pick another --out, to start afresh)", ckpt.display())
                })?;
            (Self::new(ppo, seed), RunCounters::of(&map), PpoStart::Resumed)
        } else if let Some(init) = init {
            let bytes =
                std::fs::read(init).with_context(|| format!("reading --init-weights {}", init.display()))?;
            let mut ppo = fresh(&policy);
            let (actor, version) = escape_policy::weights::decode_actor(&bytes, &policy, &shape, &ppo.device)
                .with_context(|| format!("--init-weights {}", init.display()))?;
            ppo.actor = actor;
            ppo.updates = version;
            let mut l = Self::new(ppo, seed);
            l.warmup = config.critic_warmup;
            (l, RunCounters::default(), PpoStart::FromWeights { version })
        } else {
            (Self::new(fresh(&policy), seed), RunCounters::default(), PpoStart::Fresh)
        };
        let (mark, offset) = VersionMark::open_above(out, learner.ppo.updates, counters.version_offset)?;
        learner.version_offset = offset;
        let resumed = start == PpoStart::Resumed;
        Ok((Opened { learner, mark, counters, resumed }, start))
    }

    fn non_finite(&self) -> usize {
        escape_policy::sac::non_finite(&self.ppo.actor) + escape_policy::sac::non_finite(&self.ppo.critic)
    }
}

impl Learner for PpoLearner {
    type Data = Rollout;
    type Stats = PpoUpdate;
    const CHECKPOINT: &'static str = "ppo.ckpt";

    /// Epochs of minibatch updates on `rollout` (the critic alone while it warms up). PPO
    /// keeps no copy to go back to: an update that leaves a non-finite number is
    /// [`Diverged`] at once, and the files keep the last good checkpoint.
    fn update(&mut self, rollout: &Rollout) -> Result<Option<PpoUpdate>, Diverged> {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ self.ppo.updates);
        let critic_only = self.warmup > 0;
        self.warmup = self.warmup.saturating_sub(1);
        let t = Instant::now();
        let stats = self.ppo.update(rollout, &mut rng, critic_only);
        escape_proto::service::LEARNER_UPDATE_SECONDS.observe(t.elapsed());
        let finite = [stats.policy_loss, stats.value_loss, stats.entropy].iter().all(|x| x.is_finite());
        if !finite || self.non_finite() > 0 {
            return Err(Diverged {
                run: 1,
                max: 1,
                last: format!("non-finite PPO update ({stats:?})"),
                updates: self.ppo.updates,
            });
        }
        Ok(Some(PpoUpdate { stats, critic_only }))
    }

    fn updates(&self) -> u64 {
        self.ppo.updates
    }

    fn version(&self) -> u64 {
        self.ppo.updates + self.version_offset
    }

    fn weights(&self) -> Result<Option<Weights>> {
        let p = &self.ppo;
        crate::publishable(&p.actor, &p.config, &p.shape, (self.version(), self.hash, p.updates))
    }

    fn save(
        &self,
        ckpt: &Path,
        weights_path: &Path,
        counters: &RunCounters,
        weights: &Weights,
    ) -> Result<()> {
        let bad = self.non_finite();
        if bad > 0 {
            anyhow::bail!(
                "not checkpointing PPO update {}: {bad} parameters are not finite",
                self.ppo.updates
            );
        }
        let counters = RunCounters { version_offset: self.version_offset, ..*counters }.to_map();
        crate::write_checkpoint((ckpt, &self.ppo.encode_checkpoint(&counters)?), weights_path, weights)
    }
}
