//! # escape-learner
//!
//! What a learner does, as a library. [`Learner`] is the seam (Acme's `Learner`): an
//! update on what the method learns from, the version of its weights, the weights, a
//! checkpoint with the typed [`RunCounters`]. Two methods stand behind it:
//! [`SacLearner`], discrete SAC on replay batches, and [`ppo::PpoLearner`], PPO on
//! rollouts. Each does what every learner of this project does around an update: time it
//! (the `escape_learner_update_seconds` histogram), refuse non-finite numbers, publish
//! versioned actor weights (version = updates + an offset that only grows, with the
//! network's config hash) and write its checkpoint beside `actor.weights`.
//! [`learning::Learning`] is the one learner loop every run goes through (publish,
//! checkpoint with the run's counters, `max_updates`, the final checkpoint), generic over
//! the [`Learner`]; [`training::Training`] is the one driver of `escape train` (stop
//! conditions, the periodic evaluation of the live weights, progress lines, `curve.csv` and
//! TensorBoard rows) over a [`training::Run`]. SAC learns from one of two sources:
//!
//! - [`service`]: the distributed learner (`escape learner`): batches sampled from the
//!   replay server over gRPC and prefetched while an update computes; weights broadcast to
//!   every watcher (`escape.v1.Learner/WatchWeights`); periodic and final checkpoints;
//!   resume from `learner.ckpt`.
//! - [`local`]: the same learner fed from a table in memory through the replay server's
//!   rate limiter ([`local::LocalReplay`]), with the environments of an
//!   [`escape_actor::EnvPool`] stepping between updates (`escape train --in-process`);
//!   and PPO's on-policy loop ([`local::PpoRunner`]) over the same pool.
//!
//! Invariants: a published weights version is the number of updates that made it plus an
//! offset that only grows (updates lost to a crash, or taken back because they were not
//! finite), so versions only grow and never repeat, across crashes too ([`VersionMark`]);
//! nothing non-finite is applied, published or checkpointed; a checkpoint and its
//! `actor.weights` are written atomically (a reader sees the old file or the new one, never
//! a torn one).

pub mod bench;
pub mod cluster;
pub mod curve;
pub mod learning;
pub mod local;
pub mod ppo;
pub mod queued;
pub mod service;
pub mod train;
pub mod training;

use anyhow::{Context, Result};
use escape_policy::sac::SacState;
use escape_policy::weights::{Counters, encode_actor, encode_checkpoint};
use escape_policy::{Batch, Sac, UpdateStats};
use escape_proto::v1::Weights;
use std::path::Path;
use std::time::Instant;
pub use training::Training;

/// What a learner is to the loop that runs it ([`learning::Learning`]): Acme's `Learner`
/// (an update, the weights, a checkpoint) with this project's version rule.
pub trait Learner {
    /// What one update learns from: a replay batch (SAC) or a rollout (PPO).
    type Data;
    /// The figures of one update.
    type Stats: Copy + std::fmt::Debug;
    /// The checkpoint's file name in the run folder.
    const CHECKPOINT: &'static str;
    /// One update on `data`: None when it was not applied (refused, or not finite and taken
    /// back); [`Diverged`] once the learner gives up on such updates.
    fn update(&mut self, data: &Self::Data) -> Result<Option<Self::Stats>, Diverged>;
    /// The updates applied, in all (those it resumed with included).
    fn updates(&self) -> u64;
    /// The version its weights have now: updates plus an offset that only grows.
    fn version(&self) -> u64;
    /// The actor's weights now, stamped with [`Self::version`]; None if any is not finite
    /// (then nothing is published).
    fn weights(&self) -> Result<Option<Weights>>;
    /// Writes the checkpoint (with `counters` and the version offset) to `ckpt` and
    /// `weights` to `weights_path`, each atomically; a learner with non-finite parameters
    /// writes nothing (an error).
    fn save(&self, ckpt: &Path, weights_path: &Path, counters: &RunCounters, weights: &Weights)
    -> Result<()>;
}

/// The counters a run keeps in its checkpoint, typed (on disk a name → number map,
/// [`Counters`]; the names are spelled here only). A checkpoint of an older build that lacks
/// one reads 0.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RunCounters {
    /// Environment steps taken, in all.
    pub env_steps: u64,
    /// Episodes finished, in all.
    pub episodes: u64,
    /// Milliseconds of training, the pauses for evaluation left out.
    pub trained_ms: u64,
    /// The learner's version offset (see [`SacLearner::version_offset`]).
    pub version_offset: u64,
}

impl RunCounters {
    const NAMES: [&'static str; 4] = ["env_steps", "episodes", "trained_ms", "version_offset"];

    /// The counters of a checkpoint's map (names it does not know are left: a newer
    /// build's).
    pub fn of(map: &Counters) -> Self {
        let g = |k: &str| map.get(k).copied().unwrap_or(0);
        Self {
            env_steps: g(Self::NAMES[0]),
            episodes: g(Self::NAMES[1]),
            trained_ms: g(Self::NAMES[2]),
            version_offset: g(Self::NAMES[3]),
        }
    }

    /// The map a checkpoint stores.
    pub fn to_map(&self) -> Counters {
        let values = [self.env_steps, self.episodes, self.trained_ms, self.version_offset];
        Self::NAMES.iter().zip(values).map(|(k, v)| (k.to_string(), v)).collect()
    }

    /// Seconds of training.
    pub fn trained_s(&self) -> f64 {
        self.trained_ms as f64 / 1000.0
    }

    /// Sets the seconds of training (kept in milliseconds).
    pub fn set_trained_s(&mut self, seconds: f64) {
        self.trained_ms = (seconds * 1000.0) as u64;
    }
}

/// Discrete SAC and its bookkeeping, the same for both batch sources.
pub struct SacLearner {
    pub sac: Sac,
    /// The config hash of the network it trains (actors of another network refuse it).
    pub hash: u64,
    /// Published version = updates + this: raised past every version published before a
    /// crash (see [`VersionMark`]) and by every update taken back, so versions never repeat.
    pub version_offset: u64,
    /// Updates not applied (a non-finite batch, loss or result), in all.
    pub skipped: u64,
    /// Of those, how many in a row just now.
    pub skipped_in_a_row: u64,
    /// After this many skipped updates in a row the learner gives up (0: never).
    pub max_skipped_in_a_row: u64,
    /// Batches refused before any of them reached the networks: malformed (size 0, a field
    /// of the wrong length, an action outside the table, a mask outside [0, 1]). They say
    /// nothing of the learner's numbers, so they do not count towards giving up.
    pub refused: u64,
    /// The state before the last update that gave finite numbers: the last one known good.
    good: Option<SacState>,
}

/// An update the learner did not apply, once it has given up on them.
#[derive(Debug, thiserror::Error)]
#[error(
    "{run} updates in a row were not finite (learner.max_skipped_updates = {max}), the last: {last}; \
     the learner stops with its last good parameters (update {updates}). Look for transitions the replay \
     should not have taken, or lower policy.lr"
)]
pub struct Diverged {
    pub run: u64,
    pub max: u64,
    pub last: String,
    pub updates: u64,
}

impl SacLearner {
    pub fn new(sac: Sac) -> Self {
        let hash = escape_policy::config_hash(&sac.config, &sac.shape);
        Self {
            sac,
            hash,
            version_offset: 0,
            skipped: 0,
            skipped_in_a_row: 0,
            max_skipped_in_a_row: 100,
            refused: 0,
            good: None,
        }
    }
}

impl Learner for SacLearner {
    type Data = Batch;
    type Stats = UpdateStats;
    const CHECKPOINT: &'static str = "learner.ckpt";

    fn updates(&self) -> u64 {
        self.sac.updates
    }

    fn version(&self) -> u64 {
        self.sac.updates + self.version_offset
    }

    /// One update on `batch`, timed into the update-latency histogram. An update that would
    /// leave the learner with non-finite numbers (a batch with NaN or infinity in it, a loss
    /// that is not finite: the parameters it started from were already bad, or the batch
    /// blew up) is not applied: the learner goes back to its last good state (logged,
    /// counted in `skipped`) and answers None. After `max_skipped_in_a_row` of them in a
    /// row it gives up with [`Diverged`].
    ///
    /// A malformed batch ([`Batch::check`]: empty, a field of the wrong length, an action
    /// outside the table) is refused before it reaches burn: logged, counted in `refused`,
    /// None; it does not count towards giving up.
    fn update(&mut self, batch: &Batch) -> Result<Option<UpdateStats>, Diverged> {
        let problem = match batch.check(&self.sac.shape) {
            Err(e @ escape_policy::BatchError::NotFinite { .. }) => Some(e.to_string()),
            Err(e) => {
                self.refused += 1;
                if self.refused.is_power_of_two() {
                    tracing::error!(
                        "batch refused before update {}: {e} ({} refused in all); the replay sent a batch \
                         these networks cannot take",
                        self.sac.updates + 1,
                        self.refused
                    );
                }
                return Ok(None);
            }
            Ok(()) => {
                let before = self.sac.snapshot();
                let t = Instant::now();
                let s = self.sac.update(batch);
                escape_proto::service::LEARNER_UPDATE_SECONDS.observe(t.elapsed());
                let finite =
                    [s.critic_loss, s.actor_loss, s.alpha, s.entropy, s.q_mean].iter().all(|x| x.is_finite());
                if finite {
                    self.good = Some(before);
                    self.skipped_in_a_row = 0;
                    return Ok(Some(s));
                }
                // The parameters this update started from gave non-finite numbers (or the
                // batch did): back to the last state known good.
                let updates = self.sac.updates;
                self.sac.restore(self.good.clone().unwrap_or(before));
                self.version_offset += updates - self.sac.updates;
                Some(format!("non-finite update ({s:?})"))
            }
        };
        let why = problem.unwrap_or_default();
        self.skipped += 1;
        self.skipped_in_a_row += 1;
        if self.skipped_in_a_row == 1 || self.skipped_in_a_row.is_power_of_two() {
            tracing::error!(
                "update {} skipped ({} in a row, {} in all): {why}; the last good parameters kept",
                self.sac.updates + 1,
                self.skipped_in_a_row,
                self.skipped
            );
        }
        if self.max_skipped_in_a_row > 0 && self.skipped_in_a_row >= self.max_skipped_in_a_row {
            return Err(Diverged {
                run: self.skipped_in_a_row,
                max: self.max_skipped_in_a_row,
                last: why,
                updates: self.sac.updates,
            });
        }
        Ok(None)
    }

    /// The actor's weights now, as the learner publishes them (version = updates + offset);
    /// None if any of them is not finite (then nothing is published).
    fn weights(&self) -> Result<Option<Weights>> {
        let s = &self.sac;
        publishable(&s.actor, &s.config, &s.shape, (self.version(), self.hash, s.updates))
    }

    fn save(
        &self,
        ckpt: &Path,
        weights_path: &Path,
        counters: &RunCounters,
        weights: &Weights,
    ) -> Result<()> {
        let bad = self.sac.non_finite_parameters();
        if bad > 0 {
            anyhow::bail!("not checkpointing update {}: {bad} parameters are not finite", self.sac.updates);
        }
        let counters = RunCounters { version_offset: self.version_offset, ..*counters }.to_map();
        write_checkpoint((ckpt, &encode_checkpoint(&self.sac, &counters)?), weights_path, weights)
    }
}

/// `actor`'s weights at `version` (with the network's config `hash`) as a learner publishes
/// them; None, logged, if any parameter is not finite (at update `updates`).
fn publishable(
    actor: &escape_policy::network::PolicyNet,
    config: &escape_policy::PolicyConfig,
    shape: &escape_policy::ObservationShape,
    (version, hash, updates): (u64, u64, u64),
) -> Result<Option<Weights>> {
    let bad = escape_policy::sac::non_finite(actor);
    if bad > 0 {
        tracing::error!("not publishing update {updates}: {bad} actor parameters are not finite");
        return Ok(None);
    }
    let data = encode_actor(actor, config, shape, version)?;
    Ok(Some(Weights { version, config_hash: hash, data: data.into() }))
}

/// A checkpoint's bytes to their file, then the weights beside it, each atomically.
fn write_checkpoint((ckpt, bytes): (&Path, &[u8]), weights_path: &Path, weights: &Weights) -> Result<()> {
    escape_sim::files::write_atomic(ckpt, bytes).with_context(|| format!("writing {}", ckpt.display()))?;
    escape_sim::files::write_atomic(weights_path, &weights.data)?;
    Ok(())
}

/// A learner opened on its run folder: the one way every run starts one.
pub struct Opened<L> {
    pub learner: L,
    /// The folder's version mark, to cover every version before it is published.
    pub mark: VersionMark,
    /// The counters of the checkpoint it resumed (zero when fresh), to be written back,
    /// kept up to date, with the next checkpoint.
    pub counters: RunCounters,
    /// Whether it resumed from `<out>/learner.ckpt`.
    pub resumed: bool,
}

impl<L> Opened<L> {
    /// The same opening, its learner wrapped (or replaced) by `f`.
    pub fn map<M>(self, f: impl FnOnce(L) -> M) -> Opened<M> {
        let Opened { learner, mark, counters, resumed } = self;
        Opened { learner: f(learner), mark, counters, resumed }
    }
}

impl SacLearner {
    /// Resumes from `<out>/learner.ckpt` when it is there, otherwise a fresh network of
    /// `policy` from `seed`; its versions continue above every one this folder's learner may
    /// have published, those a crash lost after the checkpoint included (`<out>/versions`).
    /// `learner` gives the device, the fused update's switch and the bound on skipped
    /// updates.
    pub fn open(
        out: &Path,
        policy: &escape_policy::PolicyConfig,
        shape: escape_policy::ObservationShape,
        seed: u64,
        learner: &escape_config::LearnerConfig,
    ) -> Result<Opened<Self>> {
        let (max_skipped_in_a_row, device) = (learner.max_skipped_updates, learner.device.as_str());
        let ckpt = out.join(<Self as Learner>::CHECKPOINT);
        let resumed = ckpt.exists();
        let dev = escape_policy::device::open_autodiff(device).context("learner.device")?;
        if !escape_policy::device::is_cpu(&dev) {
            tracing::info!("learner on device {device} ({})", escape_policy::device::describe(&dev));
        }
        let (sac, counters) = if resumed {
            let (sac, map) = escape_policy::weights::load_checkpoint(&ckpt, policy, &shape, &dev)
                .with_context(|| format!("resuming from {}", ckpt.display()))?;
            (sac, RunCounters::of(&map))
        } else {
            (Sac::seeded_on(policy.clone(), shape, seed, &dev)?, RunCounters::default())
        };
        let fused = sac.fused && learner.fused;
        let mut learner = SacLearner::new(sac);
        learner.sac.fused = fused;
        learner.max_skipped_in_a_row = max_skipped_in_a_row;
        let (mark, offset) = VersionMark::open_above(out, learner.sac.updates, counters.version_offset)?;
        learner.version_offset = offset;
        Ok(Opened { learner, mark, counters, resumed })
    }
}

/// A durable high-water mark of the weights versions a learner may have published
/// (`versions` in its folder): written, with fsync, ahead of the versions it covers, in
/// steps of [`VersionMark::STEP`]. A learner that restarts from an older checkpoint after a
/// crash starts its versions above the mark, so no version is ever issued twice with
/// different weights, and actors holding the newest pre-crash weights take the new ones at
/// once.
pub struct VersionMark {
    path: std::path::PathBuf,
    reserved: u64,
}

impl VersionMark {
    pub const STEP: u64 = 1000;

    /// The mark in `dir` and the version offset a learner resumed at `updates` with
    /// `saved_offset` takes: raised so that its versions continue above every one the folder
    /// may have published (warned when raised: a crash lost updates after the checkpoint).
    pub fn open_above(dir: &Path, updates: u64, saved_offset: u64) -> Result<(Self, u64)> {
        let (mark, marked) = Self::open(dir)?;
        let floor = marked.map_or(0, |m| m + 1);
        let offset = saved_offset.max(floor.saturating_sub(updates));
        if offset > saved_offset {
            tracing::warn!(
                "resuming at update {updates} below version mark {}: versions continue from {} (none is issued twice)",
                marked.unwrap_or(0),
                updates + offset
            );
        }
        Ok((mark, offset))
    }

    /// The mark in `dir` (none yet: 0) and whether there was one.
    pub fn open(dir: &Path) -> Result<(Self, Option<u64>)> {
        let path = dir.join("versions");
        let found = match std::fs::read_to_string(&path) {
            Ok(t) => {
                Some(t.trim().strip_prefix("reserved=").and_then(|v| v.parse::<u64>().ok()).ok_or_else(
                    || anyhow::anyhow!("{}: not a version mark ({:?})", path.display(), t.trim()),
                )?)
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(anyhow::anyhow!("{}: {e}", path.display())),
        };
        Ok((Self { path, reserved: found.unwrap_or(0) }, found))
    }

    /// Makes sure the mark covers `version` before it is published.
    pub fn cover(&mut self, version: u64) -> Result<()> {
        if version > self.reserved || self.reserved == 0 {
            self.write(version + Self::STEP)?;
        }
        Ok(())
    }

    /// Sets the mark to exactly `version` (the last one published, at a clean stop).
    pub fn close(&mut self, version: u64) -> Result<()> {
        self.write(version)
    }

    fn write(&mut self, reserved: u64) -> Result<()> {
        escape_sim::files::write_atomic(&self.path, format!("reserved={reserved}\n").as_bytes())?;
        self.reserved = reserved;
        Ok(())
    }
}
