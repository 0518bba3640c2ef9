//! The one driver of `escape train` (Sample Factory's runner, Acme's environment loop
//! around a learner): [`Training::drive`] owns what every run shares — the stop conditions
//! (a signal, `--minutes`, `--env-steps`, `--stop-at`; `--max-updates` is the learner's,
//! [`crate::learning::Learning`]), the periodic evaluation of the learner's **live**
//! weights (never a checkpoint file that may be minutes old), the progress line and the
//! row of `curve.csv` and TensorBoard. What differs between runs is a [`Run`]:
//!
//! - [`crate::local::SacRun`]: SAC in one loop (`escape train --in-process`);
//! - [`crate::local::PpoTrainer`]: PPO's rollouts and updates (`escape train --method ppo`);
//! - [`crate::cluster::Cluster`]: a replay, a learner and actors over loopback gRPC in one
//!   process (`escape train`), where a turn is a wait while the parts train.
//!
//! Time is *trained* time: a run that stops to be evaluated leaves the pause out, and a
//! resumed run goes on from the seconds its checkpoint holds; rows, evaluations and the time
//! to quality are stamped with it.

use crate::curve::{Curve, Row};
use anyhow::Result;
use escape_config::Config;
use escape_eval::periodic::{EvalPoint, PeriodicEval};
use escape_policy::PolicyConfig;
use escape_proto::service::Shutdown;
use std::path::PathBuf;
use std::time::Instant;

/// Where a run stands: what the stop conditions and the evaluation rows read.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct At {
    pub env_steps: u64,
    pub updates: u64,
}

/// What one turn of a run came to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Turn {
    /// Go on.
    Go,
    /// The run cannot go on, and why (`max_updates` reached, a part of the cluster stopped).
    Done(Stop),
}

/// Why a run stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stop {
    /// Ctrl-C or SIGTERM.
    Signal,
    /// `--minutes` of wall clock.
    Minutes,
    /// `--env-steps`.
    EnvSteps,
    /// `--max-updates`.
    MaxUpdates,
    /// A periodic evaluation reached `--stop-at`.
    Quality,
    /// A part of the cluster stopped on its own.
    PartStopped,
}

/// A training run as [`Training`] drives it.
pub trait Run {
    /// Where it stands now.
    fn at(&self) -> At;
    /// Seconds trained before this process started (a resumed run's; 0 when fresh).
    fn trained_before_s(&self) -> f64 {
        0.0
    }
    /// One turn, `trained_s` into the run: in one process, environment steps and the updates
    /// they allow (or a rollout and its update); in the cluster, a wait while its parts train.
    fn turn(&mut self, trained_s: f64) -> Result<Turn>;
    /// The progress line and the curve row of where it stands (`elapsed_s` of wall clock in
    /// this process, `trained_s` in the run).
    fn progress(&mut self, elapsed_s: f64, trained_s: f64) -> (String, Row);
    /// Seconds between progress lines (0: after every turn).
    fn print_every_s(&self) -> f64 {
        0.0
    }
    /// Seconds between curve rows (and their TensorBoard scalars): at most
    /// [`Run::print_every_s`]; 0: a row after every turn (PPO: a row per rollout, a line
    /// every few seconds).
    fn curve_every_s(&self) -> f64 {
        self.print_every_s()
    }
    /// The learner's weights now (or as it last published them), to be evaluated; None if
    /// it has none yet.
    fn live_weights(&self) -> Result<Option<Vec<u8>>>;
    /// Whether it trains on while it is evaluated (the cluster's parts) or waits for the
    /// evaluation (one process: the pause is left out of the trained time).
    fn trains_while_evaluated(&self) -> bool {
        false
    }
}

/// The limits and the evaluation schedule of a run (`escape train`'s flags, as values).
#[derive(Debug, Clone)]
pub struct Schedule {
    /// Minutes of wall clock in this process.
    pub minutes: f64,
    /// Environment steps in all (0: no limit).
    pub env_steps: u64,
    /// Minutes between periodic evaluations (0: none).
    pub eval_every: f64,
    /// The run folder (`eval.csv` goes there).
    pub out: PathBuf,
}

/// How a run ended.
#[derive(Debug, Clone, Copy)]
pub struct Outcome {
    pub stop: Stop,
    pub at: At,
    /// Seconds trained in all.
    pub trained_s: f64,
    /// The evaluation that reached `--stop-at`: (trained seconds, success, SPL).
    pub reached: Option<(f64, f64, f64)>,
}

/// The driver: a schedule, the periodic evaluation, and what it evaluates with.
pub struct Training {
    pub schedule: Schedule,
    pub eval: PeriodicEval,
    config: Config,
    policy: PolicyConfig,
}

impl Training {
    pub fn new(schedule: Schedule, eval: PeriodicEval, config: Config, policy: PolicyConfig) -> Self {
        Self { schedule, eval, config, policy }
    }

    fn evaluating(&self) -> bool {
        self.schedule.eval_every > 0.0
    }

    /// Runs `run` until a stop condition holds, writing its progress into `curve`.
    pub fn drive(&self, run: &mut dyn Run, curve: &mut Curve, stop: &Shutdown) -> Result<Outcome> {
        let s = &self.schedule;
        if self.evaluating() {
            eprintln!("escape train: evaluating every {} min on {}", s.eval_every, self.eval.describe());
        }
        let before = run.trained_before_s();
        let start = Instant::now();
        let first = run.at().updates;
        let (mut paused, mut last_eval, mut last_print) = (0.0f64, 0.0f64, f64::NEG_INFINITY);
        let mut last_row = f64::NEG_INFINITY;
        let trained = |paused: f64| before + start.elapsed().as_secs_f64() - paused;
        let done = |stop: Stop, at: At, trained_s: f64, reached: Option<(f64, f64, f64)>| {
            Ok(Outcome { stop, at, trained_s, reached })
        };
        loop {
            if stop.is_triggered() {
                eprintln!("escape train: stopping on a signal (the checkpoints are written now)");
                return done(Stop::Signal, run.at(), trained(paused), None);
            }
            let at = run.at();
            let elapsed = start.elapsed().as_secs_f64();
            if self.evaluating() && elapsed - last_eval >= s.eval_every * 60.0 && at.updates > first {
                last_eval = elapsed;
                let t = Instant::now();
                let q = self.evaluate(run, at, trained(paused));
                if !run.trains_while_evaluated() {
                    paused += t.elapsed().as_secs_f64();
                }
                if let Some(reached) = q {
                    return done(Stop::Quality, at, reached.0, Some(reached));
                }
            }
            if elapsed >= s.minutes * 60.0 {
                return done(Stop::Minutes, at, trained(paused), None);
            }
            if s.env_steps > 0 && at.env_steps >= s.env_steps {
                return done(Stop::EnvSteps, at, trained(paused), None);
            }
            if let Turn::Done(why) = run.turn(trained(paused))? {
                return done(why, run.at(), trained(paused), None);
            }
            let elapsed = start.elapsed().as_secs_f64();
            // A line every print_every_s, and the last one when the run reaches --env-steps.
            let finishing = s.env_steps > 0 && run.at().env_steps >= s.env_steps;
            let line_due = elapsed - last_print >= run.print_every_s() || finishing;
            if line_due || elapsed - last_row >= run.curve_every_s().min(run.print_every_s()) {
                last_row = elapsed;
                let (line, row) = run.progress(elapsed, trained(paused));
                if line_due {
                    last_print = elapsed;
                    eprintln!("[{elapsed:>6.0} s] {line}");
                }
                curve.write(&row)?;
            }
        }
    }

    /// One periodic evaluation of the live weights: Some((trained seconds, success, SPL))
    /// when it reached `--stop-at`. A failed evaluation is said and the run goes on.
    fn evaluate(&self, run: &dyn Run, at: At, trained_s: f64) -> Option<(f64, f64, f64)> {
        let w = match run.live_weights() {
            Ok(Some(w)) => w,
            Ok(None) => {
                eprintln!(
                    "escape train: periodic evaluation skipped: the learner has no finite weights published yet"
                );
                return None;
            }
            Err(e) => {
                eprintln!("escape train: periodic evaluation skipped: {e:#}");
                return None;
            }
        };
        let point = EvalPoint { trained_s, env_steps: at.env_steps, updates: at.updates };
        match self.eval.run(&self.config, &self.policy, &w, &self.schedule.out, point) {
            Ok((q, true)) => Some((trained_s, q.success, q.spl.unwrap_or(f64::NAN))),
            Ok(_) => None,
            Err(e) => {
                eprintln!("escape train: periodic evaluation failed: {e:#} (training goes on)");
                tracing::warn!("periodic evaluation failed: {e:#}");
                None
            }
        }
    }

    /// The closing line of `--stop-at`.
    pub fn report(&self, o: &Outcome) {
        self.eval.report(o.reached, o.trained_s, o.at.env_steps);
    }
}
