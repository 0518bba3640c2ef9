//! `curve.csv`: one layout for every run of [`crate::Training`] (the services, `--in-process`
//! and PPO), a cell left empty where a loop has no such figure (PPO has no temperature, SAC
//! no value loss, only the services a staleness and a replay size). The same rows go to
//! TensorBoard event files in `<out>/tensorboard/` (`tensorboard --logdir <out>`), with
//! env steps and updates per second beside them, stepped by env steps.

use anyhow::{Context, Result};
use std::io::Write;
use std::path::Path;

/// The header, and with it the columns.
pub const HEADER: &str = "seconds,env_steps,updates,episodes,success_recent,entropy,alpha,critic_loss,\
guided_fraction,staleness,replay_size,policy_loss,value_loss,approx_kl,clip_fraction,explained_variance,\
episode_return";

/// One row: where the run is, and the figures of its last update.
#[derive(Debug, Clone, Default)]
pub struct Row {
    pub seconds: f64,
    pub env_steps: u64,
    pub updates: u64,
    pub episodes: u64,
    pub success_recent: f64,
    pub entropy: f32,
    pub alpha: Option<f32>,
    pub critic_loss: Option<f32>,
    pub guided_fraction: Option<f64>,
    pub staleness: Option<f64>,
    pub replay_size: Option<u64>,
    pub policy_loss: Option<f32>,
    pub value_loss: Option<f32>,
    /// PPO: the approximate KL of the last minibatch, the share of ratios clipped, and the
    /// share of the returns' variance the values explain.
    pub approx_kl: Option<f32>,
    pub clip_fraction: Option<f32>,
    pub explained_variance: Option<f32>,
    /// The mean return of the last episodes (the same ones as success_recent).
    pub episode_return: Option<f64>,
}

/// `curve.csv` of a run folder, appended to, and its TensorBoard events.
pub struct Curve {
    csv: std::fs::File,
    events: Option<escape_eval::tensorboard::EventWriter>,
    /// (seconds, env steps, updates) of the last row, for the rates.
    last: Option<(f64, u64, u64)>,
}

impl Curve {
    /// Opens `<out>/curve.csv`: a new file with the header when `fresh` (a run that starts
    /// from nothing) or there is none; otherwise appends (a resumed run's curve goes on). A
    /// curve of an older layout is kept beside it as `curve.before.csv` and a new one begun.
    pub fn open(out: &Path, fresh: bool) -> Result<Self> {
        let path = out.join("curve.csv");
        let header = std::fs::read_to_string(&path).ok().and_then(|t| t.lines().next().map(str::to_string));
        let start = match header {
            _ if fresh => true,
            None => true,
            Some(h) if h == HEADER => false,
            Some(_) => {
                let old = out.join("curve.before.csv");
                std::fs::rename(&path, &old).with_context(|| format!("moving {} aside", path.display()))?;
                eprintln!(
                    "escape train: {} has another column layout (an older build's): kept as {}, a new curve begins",
                    path.display(),
                    old.display()
                );
                true
            }
        };
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(!start)
            .write(true)
            .truncate(start)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        if start {
            writeln!(f, "{HEADER}")?;
        }
        let dir = out.join("tensorboard");
        let events = match escape_eval::tensorboard::EventWriter::create(&dir) {
            Ok(w) => Some(w),
            Err(e) => {
                eprintln!(
                    "escape train: no TensorBoard events ({}: {e}); curve.csv is written",
                    dir.display()
                );
                None
            }
        };
        Ok(Self { csv: f, events, last: None })
    }

    /// Appends `r` (and flushes: a curve is read while the run goes on).
    pub fn write(&mut self, r: &Row) -> Result<()> {
        fn cell<T>(v: Option<T>, f: impl Fn(T) -> String) -> String {
            v.map(f).unwrap_or_default()
        }
        writeln!(
            self.csv,
            "{:.1},{},{},{},{:.4},{:.4},{},{},{},{},{},{},{},{},{},{},{}",
            r.seconds,
            r.env_steps,
            r.updates,
            r.episodes,
            r.success_recent,
            r.entropy,
            cell(r.alpha, |v| format!("{v:.4}")),
            cell(r.critic_loss, |v| format!("{v:.5}")),
            cell(r.guided_fraction, |v| format!("{v:.4}")),
            cell(r.staleness, |v| format!("{v:.1}")),
            cell(r.replay_size, |v| v.to_string()),
            cell(r.policy_loss, |v| format!("{v:.5}")),
            cell(r.value_loss, |v| format!("{v:.5}")),
            cell(r.approx_kl, |v| format!("{v:.5}")),
            cell(r.clip_fraction, |v| format!("{v:.4}")),
            cell(r.explained_variance, |v| format!("{v:.4}")),
            cell(r.episode_return, |v| format!("{v:.3}")),
        )?;
        self.csv.flush()?;
        let rates = match self.last.replace((r.seconds, r.env_steps, r.updates)) {
            Some((s, e, u)) if r.seconds > s => {
                let dt = r.seconds - s;
                Some(((r.env_steps.saturating_sub(e)) as f64 / dt, (r.updates.saturating_sub(u)) as f64 / dt))
            }
            _ => None,
        };
        if let Some(w) = &mut self.events {
            let o = |v: Option<f32>| v.map_or(f64::NAN, f64::from);
            let scalars = [
                ("train/success_recent", r.success_recent),
                ("train/episode_return", r.episode_return.unwrap_or(f64::NAN)),
                ("train/episodes", r.episodes as f64),
                ("train/updates", r.updates as f64),
                ("train/entropy", r.entropy as f64),
                ("sac/alpha", o(r.alpha)),
                ("sac/critic_loss", o(r.critic_loss)),
                ("sac/guided_fraction", r.guided_fraction.unwrap_or(f64::NAN)),
                ("ppo/policy_loss", o(r.policy_loss)),
                ("ppo/value_loss", o(r.value_loss)),
                ("ppo/approx_kl", o(r.approx_kl)),
                ("ppo/clip_fraction", o(r.clip_fraction)),
                ("ppo/explained_variance", o(r.explained_variance)),
                ("cluster/staleness", r.staleness.unwrap_or(f64::NAN)),
                ("cluster/replay_size", r.replay_size.map_or(f64::NAN, |v| v as f64)),
                ("perf/env_steps_per_s", rates.map_or(f64::NAN, |r| r.0)),
                ("perf/updates_per_s", rates.map_or(f64::NAN, |r| r.1)),
            ];
            if let Err(e) = w.scalars(r.env_steps, &scalars) {
                eprintln!(
                    "escape train: TensorBoard events stopped ({}: {e}); curve.csv goes on",
                    w.path().display()
                );
                self.events = None;
            }
        }
        Ok(())
    }
}
