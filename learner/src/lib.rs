//! # escape-learner
//!
//! What a learner does, as a library. [`SacLearner`] is discrete SAC with what every
//! learner of this project does around an update: time it (the
//! `escape_learner_update_seconds` histogram), say when a loss is not finite, publish
//! versioned actor weights ([`SacLearner::weights`]: version = updates, with the network's
//! config hash) and write the checkpoint beside `actor.weights` ([`SacLearner::save`]).
//! [`learning::Learning`] is the one learner loop every run of it goes through (publish,
//! checkpoint with the run's counters, `max_updates`, the final checkpoint), over a
//! [`learning::BatchSource`]; it learns from one of two:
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
pub mod learning;
pub mod local;
pub mod service;

use anyhow::{Context, Result};
use escape_policy::sac::SacState;
use escape_policy::weights::{Counters, encode_actor, encode_checkpoint};
use escape_policy::{Batch, Sac, UpdateStats};
use escape_proto::v1::Weights;
use std::path::Path;
use std::time::Instant;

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

    /// The version the weights have now.
    pub fn version(&self) -> u64 {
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
    pub fn update(&mut self, batch: &Batch) -> Result<Option<UpdateStats>, Diverged> {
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
    pub fn weights(&self) -> Result<Option<Weights>> {
        let s = &self.sac;
        let bad = escape_policy::sac::non_finite(&s.actor);
        if bad > 0 {
            tracing::error!("not publishing update {}: {bad} actor parameters are not finite", s.updates);
            return Ok(None);
        }
        let version = self.version();
        let data = encode_actor(&s.actor, &s.config, &s.shape, version)?;
        Ok(Some(Weights { version, config_hash: self.hash, data: data.into() }))
    }

    /// Writes the checkpoint (with `counters` and the version offset) to `ckpt` and
    /// `weights` (as from [`Self::weights`]) to `weights_path`, each atomically. A learner
    /// with non-finite parameters writes nothing (an error).
    pub fn save(
        &self,
        ckpt: &Path,
        weights_path: &Path,
        counters: &Counters,
        weights: &Weights,
    ) -> Result<()> {
        let bad = self.sac.non_finite_parameters();
        if bad > 0 {
            anyhow::bail!("not checkpointing update {}: {bad} parameters are not finite", self.sac.updates);
        }
        let mut counters = counters.clone();
        counters.insert("version_offset".into(), self.version_offset);
        escape_sim::files::write_atomic(ckpt, &encode_checkpoint(&self.sac, &counters)?)
            .with_context(|| format!("writing {}", ckpt.display()))?;
        escape_sim::files::write_atomic(weights_path, &weights.data)?;
        Ok(())
    }
}

/// A SAC learner opened on its run folder: the one way both batch sources start one.
pub struct Opened {
    pub learner: SacLearner,
    /// The folder's version mark, to cover every version before it is published.
    pub mark: VersionMark,
    /// The counters of the checkpoint it resumed (`env_steps`, `episodes`, ...; empty when
    /// fresh), to be written back with the next checkpoint.
    pub counters: Counters,
    /// Whether it resumed from `<out>/learner.ckpt`.
    pub resumed: bool,
}

impl SacLearner {
    /// Resumes from `<out>/learner.ckpt` when it is there, otherwise a fresh network of
    /// `policy` from `seed`; its versions continue above every one this folder's learner may
    /// have published, those a crash lost after the checkpoint included (`<out>/versions`).
    pub fn open(
        out: &Path,
        policy: &escape_policy::PolicyConfig,
        shape: escape_policy::ObservationShape,
        seed: u64,
        max_skipped_in_a_row: u64,
        device: &str,
    ) -> Result<Opened> {
        let ckpt = out.join("learner.ckpt");
        let resumed = ckpt.exists();
        let dev = escape_policy::device::open_autodiff(device).context("learner.device")?;
        if !escape_policy::device::is_cpu(&dev) {
            tracing::info!("learner on device {device} ({})", escape_policy::device::describe(&dev));
        }
        let (sac, mut counters) = if resumed {
            escape_policy::weights::load_checkpoint(&ckpt, policy, &shape, &dev)
                .with_context(|| format!("resuming from {}", ckpt.display()))?
        } else {
            (Sac::seeded_on(policy.clone(), shape, seed, &dev)?, Counters::new())
        };
        let mut learner = SacLearner::new(sac);
        learner.max_skipped_in_a_row = max_skipped_in_a_row;
        let (mark, marked) = VersionMark::open(out)?;
        let saved_offset = counters.remove("version_offset").unwrap_or(0);
        let floor = marked.map_or(0, |m| m + 1);
        learner.version_offset = saved_offset.max(floor.saturating_sub(learner.sac.updates));
        if learner.version_offset > saved_offset {
            tracing::warn!(
                "resuming at update {} below version mark {}: versions continue from {} (none is issued twice)",
                learner.sac.updates,
                marked.unwrap_or(0),
                learner.version()
            );
        }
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
