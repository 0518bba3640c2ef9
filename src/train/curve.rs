//! `curve.csv`: one layout for every loop of `escape train` (the services, `--in-process`
//! and PPO), a cell left empty where a loop has no such figure (PPO has no temperature, SAC
//! no value loss, only the services a staleness and a replay size).

use anyhow::{Context, Result};
use std::io::Write;
use std::path::Path;

/// The header, and with it the columns.
pub(super) const HEADER: &str = "seconds,env_steps,updates,episodes,success_recent,entropy,alpha,critic_loss,\
guided_fraction,staleness,replay_size,policy_loss,value_loss";

/// One row: where the run is, and the figures of its last update.
#[derive(Debug, Clone, Default)]
pub(super) struct Row {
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
}

/// `curve.csv` of a run folder, appended to.
pub(super) struct Curve(std::fs::File);

impl Curve {
    /// Opens `<out>/curve.csv`: a new file with the header when `fresh` (a run that starts
    /// from nothing) or there is none; otherwise appends (a resumed run's curve goes on). A
    /// curve of an older layout is kept beside it as `curve.before.csv` and a new one begun.
    pub(super) fn open(out: &Path, fresh: bool) -> Result<Self> {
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
        Ok(Self(f))
    }

    /// Appends `r` (and flushes: a curve is read while the run goes on).
    pub(super) fn write(&mut self, r: &Row) -> Result<()> {
        fn cell<T>(v: Option<T>, f: impl Fn(T) -> String) -> String {
            v.map(f).unwrap_or_default()
        }
        writeln!(
            self.0,
            "{:.1},{},{},{},{:.4},{:.4},{},{},{},{},{},{},{}",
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
        )?;
        self.0.flush()?;
        Ok(())
    }
}
