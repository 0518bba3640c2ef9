//! The periodic evaluation of a training run, the same for every loop of `escape train`
//! (the services, PPO, `--in-process`): the newest weights on a set of scenes, a line
//! printed, a row of one `eval.csv` layout, and whether the run reached its `--stop-at`
//! quality (the time to quality of BENCHMARKS.md). `escape eval --follow` is the same
//! evaluation as a role of its own, following a learner's broadcast.

use anyhow::{Context, Result, bail};
use escape_config::Config;
use escape_policy::PolicyConfig;
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

/// One periodic evaluation of a training run: the set, the mode and the episodes per group,
/// and the quality that stops the run (`--stop-at`). Every loop (the services, PPO,
/// `--in-process`) evaluates through [`PeriodicEval::run`], into one `eval.csv` layout.
#[derive(Clone)]
pub struct PeriodicEval {
    dir: Option<PathBuf>,
    per_group: usize,
    temperature: Option<f32>,
    stop_at: Vec<f64>,
    /// The run's TensorBoard events for the evaluations (`<out>/tensorboard/`), opened at
    /// the first one.
    events: std::sync::Arc<std::sync::Mutex<Events>>,
}

/// The evaluations' TensorBoard file: not yet opened, written, or given up on (said once).
#[derive(Default)]
enum Events {
    #[default]
    Unopened,
    Open(crate::tensorboard::EventWriter),
    Off,
}

/// Where a run stands when it is evaluated.
#[derive(Clone, Copy)]
pub struct EvalPoint {
    /// Seconds of training (a PPO run's across resumes, the evaluation pauses left out).
    pub trained_s: f64,
    pub env_steps: u64,
    pub updates: u64,
}

const EVAL_CSV_HEADER: &str = "trained_seconds,env_steps,updates,set,mode,episodes,success,spl,groups";

impl PeriodicEval {
    /// Evaluations on the scenario files under `dir` (None: the test set), `per_group`
    /// episodes per family or category, greedy at temperature 0 (else sampled at it),
    /// stopping the run at `stop_at` = [success] or [success, SPL] (empty: never). The
    /// errors name `escape train`'s flags.
    pub fn new(dir: Option<PathBuf>, per_group: usize, temperature: f32, stop_at: Vec<f64>) -> Result<Self> {
        let t = temperature;
        if !(t.is_finite() && t >= 0.0) {
            bail!("--eval-temperature {t}: must be 0 (greedy) or above");
        }
        if per_group == 0 {
            bail!("--eval-per-category must be at least 1");
        }
        check_scenes("--eval-scenarios", dir.as_deref())?;
        check_goal("--stop-at", &stop_at)?;
        Ok(Self { dir, per_group, temperature: (t > 0.0).then_some(t), stop_at, events: Default::default() })
    }

    /// Evaluates actor weights `w` (on every core), prints a line, appends the row to
    /// `<out>/eval.csv`; also whether the run reached `--stop-at`.
    pub fn run(
        &self,
        config: &Config,
        policy: &PolicyConfig,
        w: &[u8],
        out: &std::path::Path,
        at: EvalPoint,
    ) -> Result<(crate::policy::SetEval, bool)> {
        let t = Instant::now();
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        let q = crate::policy::eval_set(
            config,
            policy,
            w,
            self.dir.as_deref(),
            self.per_group,
            self.temperature,
            threads,
        )?;
        let spl = q.spl.unwrap_or(f64::NAN);
        eprintln!(
            "[{:>6.0} s trained] eval of v{} on {}: success {:.3}, SPL {spl:.3} ({} episodes in {:.0} s; {})",
            at.trained_s,
            q.version,
            self.describe(),
            q.success,
            q.episodes,
            t.elapsed().as_secs_f64(),
            q.groups.iter().map(|(g, r)| format!("{g} {r:.2}")).collect::<Vec<_>>().join(", ")
        );
        let path = out.join("eval.csv");
        let new = !path.exists();
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        if new {
            writeln!(f, "{EVAL_CSV_HEADER}")?;
        }
        let columns = set_columns(self.dir.as_deref(), self.temperature, &q);
        writeln!(f, "{:.1},{},{},{columns}", at.trained_s, at.env_steps, at.updates)?;
        {
            let mut events = self.events.lock().unwrap_or_else(|p| p.into_inner());
            if matches!(*events, Events::Unopened) {
                *events = match crate::tensorboard::EventWriter::create(&out.join("tensorboard")) {
                    Ok(w) => Events::Open(w),
                    Err(e) => {
                        eprintln!("no TensorBoard events for the evaluations: {e}");
                        Events::Off
                    }
                };
            }
            if let Events::Open(w) = &mut *events {
                let groups: Vec<(String, f64)> =
                    q.groups.iter().map(|(g, r)| (format!("eval/success/{g}"), *r)).collect();
                let mut scalars: Vec<(&str, f64)> = vec![("eval/success", q.success), ("eval/spl", spl)];
                scalars.extend(groups.iter().map(|(g, r)| (g.as_str(), *r)));
                if let Err(e) = w.scalars(at.env_steps, &scalars) {
                    eprintln!("TensorBoard events for the evaluations stopped: {e}");
                    *events = Events::Off;
                }
            }
        }
        let reached = reaches(&self.stop_at, q.success, spl);
        Ok((q, reached))
    }

    /// The closing line of a run with `--stop-at`: the time to quality, or that it was not reached.
    pub fn report(&self, reached: Option<(f64, f64, f64)>, trained_s: f64, env_steps: u64) {
        match reached {
            Some((t, success, spl)) => eprintln!(
                "time to quality: success {success:.3} and SPL {spl:.3} on {} after {:.1} min of training ({env_steps} env steps)",
                self.describe(),
                t / 60.0,
            ),
            None if !self.stop_at.is_empty() => eprintln!(
                "time to quality: --stop-at {:?} not reached in {:.1} min of training",
                self.stop_at,
                trained_s / 60.0
            ),
            None => {}
        }
    }

    pub fn describe(&self) -> String {
        format!(
            "{} ({}/group, {})",
            self.dir.as_ref().map_or("the test set".into(), |d| d.display().to_string()),
            self.per_group,
            self.temperature.map_or("greedy".into(), |t| format!("sampled at T = {t}"))
        )
    }
}

/// A scene set given by `flag` must exist (None: the test set).
pub fn check_scenes(flag: &str, dir: Option<&std::path::Path>) -> Result<()> {
    if let Some(d) = dir
        && !d.exists()
    {
        bail!(
            "{flag} {}: no such file or folder (make the suite: escape scenarios suite --out suite)",
            d.display()
        );
    }
    Ok(())
}

/// A quality to reach, `[success]` or `[success, SPL]` (`--stop-at`, the follower's
/// `--target`): at most two values, each between 0 and 1.
pub fn check_goal(flag: &str, goal: &[f64]) -> Result<()> {
    if goal.len() > 2 {
        bail!("{flag} takes SUCCESS or SUCCESS,SPL, not {} values", goal.len());
    }
    if let Some(bad) = goal.iter().find(|v| !(v.is_finite() && (0.0..=1.0).contains(*v))) {
        bail!("{flag} {bad}: success and SPL are between 0 and 1");
    }
    Ok(())
}

/// Whether `success` and `spl` reach `goal` (empty: never).
pub fn reaches(goal: &[f64], success: f64, spl: f64) -> bool {
    goal.first().is_some_and(|g| success >= *g) && goal.get(1).is_none_or(|g| spl >= *g)
}

/// The columns `set,mode,episodes,success,spl,groups` of an evaluation of the set `dir`
/// (None: the test set) at `temperature` (None: greedy): `escape train`'s eval.csv and the
/// follower's CSV of a set.
pub fn set_columns(
    dir: Option<&std::path::Path>,
    temperature: Option<f32>,
    q: &crate::policy::SetEval,
) -> String {
    format!(
        "{},{},{},{:.4},{:.4},{}",
        dir.map_or("test".into(), |d| d.display().to_string()),
        temperature.map_or("greedy".into(), |t| format!("sampled@{t}")),
        q.episodes,
        q.success,
        q.spl.unwrap_or(f64::NAN),
        q.groups.iter().map(|(g, r)| format!("{g}={r:.3}")).collect::<Vec<_>>().join(" ")
    )
}
