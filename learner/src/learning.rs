//! The one learner loop (Acme's `Learner.step()` run in a loop), for every [`Learner`]: data from a
//! [`BatchSource`] — the replay server over gRPC ([`crate::service`]) or the table in
//! memory of `escape train --in-process` ([`crate::local::LocalReplay`]) — through
//! [`Learner::update`] (SAC's batches; PPO's rollouts, [`crate::local::PpoTrainer`]), with everything a run does around its updates: the weights
//! published every `learner.publish_every` updates (after the version mark covers them),
//! checkpoints with the run's counters (the first one early, then every
//! `learner.checkpoint_every_s`), a stop at `max_updates`, and one last publication and
//! checkpoint when it ends ([`Learning::finish`]). `escape learner`, `escape train` (the
//! one-machine cluster), `escape train --in-process` and `escape train --method ppo` are
//! this loop with another learner, another source and another place for the weights to go;
//! each resumes through its learner's `open` ([`crate::SacLearner::open`],
//! [`crate::ppo::PpoLearner::open`]).

use crate::{Learner, Opened, RunCounters, SacLearner};
use anyhow::{Result, anyhow};
use escape_config::LearnerConfig;
use escape_policy::Batch;
use escape_proto::v1::Weights;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Where a learner's data comes from (Acme's dataset iterator): SAC's batches (the
/// default), PPO's rollouts.
pub trait BatchSource<D = Batch> {
    /// The next batch and its staleness (the learner's weights version `version` minus the
    /// mean version of the weights that stepped its transitions), or None: no batch now (a
    /// local table whose rate limiter wants environment steps first) or never again (the
    /// stream from the replay ended).
    fn next_batch(&mut self, version: u64) -> Option<(D, f64)>;
}

/// Where published weights go: the watch channel every actor and evaluator follows, or
/// nowhere (the in-process loop steps with the learner's own actor).
pub type Publish = Box<dyn FnMut(&Weights) + Send>;

/// Why [`Learning::run`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stopped {
    /// The source had no batch (now, or any more).
    Drained,
    /// `max_updates` updates in all.
    MaxUpdates,
    /// The caller's stop condition (a shutdown).
    Asked,
}

/// A learner running: the [`Learner`], its version mark, the counters of its checkpoints,
/// and the publication and checkpoint schedule.
pub struct Learning<L: Learner = SacLearner> {
    pub learner: L,
    mark: crate::VersionMark,
    /// Written with every checkpoint: those it resumed with, kept up to date by the caller
    /// where it counts them (environment steps, episodes, seconds trained).
    pub counters: RunCounters,
    /// Whether it resumed from a checkpoint.
    pub resumed: bool,
    /// The weights published last.
    pub published: Weights,
    /// The last applied update's figures and its batch's staleness.
    pub last: Option<(L::Stats, f64)>,
    /// Checkpoints written by this run.
    pub checkpoints: u64,
    /// Whether the last checkpoint was the early first one (before `checkpoint_every_s`).
    pub last_was_early: bool,
    publish: Publish,
    publish_every: u64,
    max_updates: u64,
    ckpt: PathBuf,
    weights_path: PathBuf,
    every: Duration,
    next_every: Duration,
    last_ckpt: Instant,
}

impl<L: Learner> Learning<L> {
    /// Starts `opened` on the run folder `out` (its checkpoint, [`Learner::CHECKPOINT`], and
    /// `actor.weights` are written there): its first weights covered by the mark and published at once.
    pub fn start(
        opened: Opened<L>,
        out: &Path,
        config: &LearnerConfig,
        max_updates: u64,
        mut publish: Publish,
    ) -> Result<Self> {
        let Opened { learner, mut mark, counters, resumed } = opened;
        let first =
            learner.weights()?.ok_or_else(|| anyhow!("the learner's first weights are not finite"))?;
        mark.cover(first.version)?;
        publish(&first);
        let every = Duration::from_secs(config.checkpoint_every_s.max(1));
        Ok(Self {
            learner,
            mark,
            counters,
            resumed,
            published: first,
            last: None,
            checkpoints: 0,
            last_was_early: false,
            publish,
            publish_every: config.publish_every.max(1),
            max_updates,
            ckpt: out.join(L::CHECKPOINT),
            weights_path: out.join("actor.weights"),
            every,
            // The first checkpoint comes early (a crash in the first minutes then loses
            // seconds of updates, not all of them); then every `checkpoint_every_s`.
            next_every: every.min(Duration::from_secs(30)),
            last_ckpt: Instant::now(),
        })
    }

    /// The updates in all (those it resumed with included).
    pub fn updates(&self) -> u64 {
        self.learner.updates()
    }

    /// Where its checkpoint is written.
    pub fn checkpoint_path(&self) -> &Path {
        &self.ckpt
    }

    /// Whether `max_updates` (0: none) is reached.
    pub fn reached_max(&self) -> bool {
        self.max_updates > 0 && self.updates() >= self.max_updates
    }

    /// One update on `data` (of `staleness`), then what follows it: the weights published
    /// each time the updates pass a multiple of `publish_every` (a PPO update is many
    /// minibatch updates), a checkpoint when one is due. None when the update was not
    /// applied (not finite); an error once the learner gives up on such updates.
    pub fn step(&mut self, data: &L::Data, staleness: f64) -> Result<Option<L::Stats>> {
        let before = self.updates();
        let Some(s) = self.learner.update(data)? else { return Ok(None) };
        self.last = Some((s, staleness));
        if self.updates() / self.publish_every > before / self.publish_every {
            self.publish_now()?;
        }
        if self.last_ckpt.elapsed() >= self.next_every {
            self.last_ckpt = Instant::now();
            self.last_was_early = self.next_every < self.every;
            self.next_every = self.every;
            self.checkpoint()?;
        }
        Ok(Some(s))
    }

    /// The loop: an update on every batch `source` gives, until it gives none, `stop` says
    /// so or `max_updates` is reached; `after` sees the learner after every update (applied
    /// or not: the counters a status shows).
    pub fn run(
        &mut self,
        source: &mut dyn BatchSource<L::Data>,
        stop: &dyn Fn() -> bool,
        after: &mut dyn FnMut(&Learning<L>),
    ) -> Result<Stopped> {
        loop {
            if self.reached_max() {
                return Ok(Stopped::MaxUpdates);
            }
            if stop() {
                return Ok(Stopped::Asked);
            }
            let Some((batch, staleness)) = source.next_batch(self.learner.version()) else {
                return Ok(Stopped::Drained);
            };
            if stop() {
                return Ok(Stopped::Asked);
            }
            self.step(&batch, staleness)?;
            after(self);
        }
    }

    /// Publishes the weights now, if they are finite (the mark covers them first).
    fn publish_now(&mut self) -> Result<()> {
        if let Some(w) = self.learner.weights()? {
            self.mark.cover(w.version)?;
            (self.publish)(&w);
            self.published = w;
        }
        Ok(())
    }

    /// Writes the checkpoint and `actor.weights` now (nothing while the weights are not
    /// finite: the last good files stay).
    pub fn checkpoint(&mut self) -> Result<()> {
        if let Some(w) = self.learner.weights()? {
            self.mark.cover(w.version)?;
            self.learner.save(&self.ckpt, &self.weights_path, &self.counters, &w)?;
            self.checkpoints += 1;
            tracing::info!("checkpoint at update {} in {}", self.updates(), self.ckpt.display());
        }
        Ok(())
    }

    /// The end of a run: the newest weights published if they are newer, the final
    /// checkpoint (with the last good weights: never non-finite ones) and the version mark
    /// closed at the last version published.
    pub fn finish(mut self) -> Result<()> {
        // Encoded once: published if newer, and what the checkpoint is written with (a
        // version no newer than the published one is the published weights).
        if let Some(w) = self.learner.weights()?.filter(|w| w.version > self.published.version) {
            self.mark.cover(w.version)?;
            (self.publish)(&w);
            self.published = w;
        }
        self.learner.save(&self.ckpt, &self.weights_path, &self.counters, &self.published)?;
        self.checkpoints += 1;
        self.mark.close(self.learner.version().max(self.published.version))?;
        tracing::info!("final checkpoint at update {} in {}", self.updates(), self.ckpt.display());
        Ok(())
    }
}
