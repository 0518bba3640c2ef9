//! `escape bench learner`: SAC updates per second at the configured batch (the default
//! network and the paper-sized one), actor inference latency at batch 1 and 64, and, with a
//! [`PyTorchReference`], the same update in PyTorch measured in the same run
//! (`scripts/sac_update_pytorch.py`: the same layout, parameter count checked, the same
//! batch), so the ratio is between two figures of one machine at one moment.

use crate::{Learner, SacLearner};
use anyhow::{Context, Result, bail};
use escape_policy::inference::Policy;
use escape_policy::{Batch, ObservationShape, PolicyConfig, Sac};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;
use std::path::PathBuf;
use std::time::Instant;

/// How to run the PyTorch reference script.
#[derive(Debug, Clone)]
pub struct PyTorchReference {
    /// The Python interpreter that has `torch`.
    pub python: String,
    /// `scripts/sac_update_pytorch.py`.
    pub script: PathBuf,
}

/// One network's figures.
#[derive(Debug, Clone)]
pub struct Figure {
    pub label: &'static str,
    pub config: PolicyConfig,
    pub parameters: usize,
    /// escape's update rate, one entry per round.
    pub updates_per_s: Vec<f64>,
    /// PyTorch's, one entry per round (empty without a reference).
    pub pytorch_per_s: Vec<f64>,
    pub pytorch_version: Option<String>,
}

impl Figure {
    /// escape's rate over PyTorch's, round by round (each pair measured back to back).
    pub fn ratios(&self) -> Vec<f64> {
        self.updates_per_s.iter().zip(&self.pytorch_per_s).map(|(a, b)| a / b).collect()
    }
}

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() { f64::NAN } else { v[v.len() / 2] }
}

/// A batch of random observations of `shape`, 80% of the actions valid, 5% terminal.
fn random_batch(b: usize, shape: &ObservationShape, rng: &mut ChaCha8Rng) -> Batch {
    let fill = |n: usize, rng: &mut ChaCha8Rng| (0..n).map(|_| rng.random::<f32>()).collect::<Vec<f32>>();
    let mut batch = Batch { size: b, ..Batch::default() };
    batch.lidar = fill(b * shape.beams, rng);
    batch.next_lidar = fill(b * shape.beams, rng);
    batch.target = fill(b * shape.target, rng);
    batch.next_target = fill(b * shape.target, rng);
    batch.mask = (0..b * shape.actions).map(|_| if rng.random::<f32>() < 0.8 { 1.0 } else { 0.0 }).collect();
    batch.next_mask = batch.mask.clone();
    batch.action = (0..b).map(|_| rng.random_range(0..shape.actions) as i64).collect();
    batch.reward = fill(b, rng);
    batch.terminated = (0..b).map(|_| (rng.random::<f32>() < 0.05) as u8 as f32).collect();
    batch
}

/// Runs the reference script for `pc` and returns (updates/s, torch version).
fn pytorch(
    reference: &PyTorchReference,
    pc: &PolicyConfig,
    shape: &ObservationShape,
    parameters: usize,
    seconds: f64,
) -> Result<(f64, String)> {
    let activation = match pc.activation {
        escape_policy::Activation::Relu => "relu",
        escape_policy::Activation::Gelu => "gelu",
    };
    let out = std::process::Command::new(&reference.python)
        .arg(&reference.script)
        .args(["--d-model", &pc.d_model.to_string(), "--layers", &pc.layers.to_string()])
        .args(["--heads", &pc.heads.to_string(), "--d-ff", &pc.d_ff.to_string()])
        .args(["--hidden", &pc.hidden.to_string(), "--beams", &shape.beams.to_string()])
        .args(["--target", &shape.target.to_string(), "--actions", &shape.actions.to_string()])
        .args(["--batch", &pc.batch.to_string(), "--seconds", &seconds.to_string(), "--json"])
        .args(["--activation", activation])
        .stderr(std::process::Stdio::inherit())
        .output()
        .with_context(|| {
            format!("--pytorch: could not run {} {}", reference.python, reference.script.display())
        })?;
    if out.status.code() == Some(3) {
        bail!("--pytorch: {} has no torch (pip install torch)", reference.python);
    }
    if !out.status.success() {
        bail!("--pytorch: {} {} failed ({})", reference.python, reference.script.display(), out.status);
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().rev().find(|l| l.trim_start().starts_with('{')).unwrap_or("");
    let v: serde_json::Value = serde_json::from_str(line)
        .with_context(|| format!("--pytorch: the reference printed no JSON line: {text:?}"))?;
    let theirs = v["parameters"].as_u64().unwrap_or(0) as usize;
    if theirs != parameters {
        bail!(
            "--pytorch: the reference's network has {theirs} parameters and escape's {parameters}: the layouts \
             differ, so the figures would not compare"
        );
    }
    let ups = v["updates_per_s"].as_f64().context("--pytorch: no updates_per_s in the reference's JSON")?;
    let version = format!("PyTorch {} ({} threads)", v["torch"].as_str().unwrap_or("?"), v["threads"]);
    Ok((ups, version))
}

/// `escape bench learner`: `rounds` alternations of escape's update and (with `reference`)
/// PyTorch's, per network; prints every figure and the medians.
pub fn run(
    config: &escape_config::Config,
    seconds: f64,
    device: &str,
    reference: Option<&PyTorchReference>,
    rounds: usize,
    autodiff: bool,
) -> Result<Vec<Figure>> {
    let shape = escape_config::shape_of(config);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let dev = escape_policy::device::open_autodiff(device).context("--device")?;
    println!(
        "escape bench learner: device {device} ({}), {} CPU threads available",
        escape_policy::device::describe(&dev),
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    let mut figures = Vec::new();
    for (label, pc) in [("default ([policy])", config.policy.clone()), ("paper-sized", PolicyConfig::paper())]
    {
        let b = pc.batch;
        let batch = random_batch(b, &shape, &mut rng);
        // The learner's update as the services run it: checked, with its state kept to go
        // back to.
        let mut learner = SacLearner::new(Sac::seeded_on(pc.clone(), shape, 0, &dev)?);
        if autodiff || !config.learner.fused {
            learner.sac.fused = false;
        }
        let path = if learner.sac.fused { "fused CPU passes" } else { "burn autodiff" };
        let parameters = {
            use burn::module::Module;
            learner.sac.actor.num_params()
        };
        let mut fig = Figure {
            label,
            config: pc.clone(),
            parameters,
            updates_per_s: Vec::new(),
            pytorch_per_s: Vec::new(),
            pytorch_version: None,
        };
        let _ = learner.update(&batch); // warm-up
        for round in 0..rounds.max(1) {
            let t = Instant::now();
            let mut n = 0;
            while t.elapsed().as_secs_f64() < seconds || n < 3 {
                let _ = learner.update(&batch);
                n += 1;
            }
            let ups = n as f64 / t.elapsed().as_secs_f64();
            fig.updates_per_s.push(ups);
            let mut line = format!("  {label}, round {}: escape {ups:.1} SAC updates/s", round + 1);
            if let Some(r) = reference {
                let (theirs, version) = pytorch(r, &pc, &shape, parameters, seconds)?;
                line += &format!("; {version} {theirs:.1} (escape {:.2}x)", ups / theirs);
                fig.pytorch_per_s.push(theirs);
                fig.pytorch_version = Some(version);
            }
            if rounds > 1 || reference.is_some() {
                println!("{line}");
            }
        }
        let policy = Policy::from_actor(&learner.sac.actor, pc.clone(), shape);
        let lat = |rows: usize| {
            let (l, tg, m) = (
                batch.lidar[..rows * shape.beams].to_vec(),
                batch.target[..rows * shape.target].to_vec(),
                batch.mask[..rows * shape.actions].to_vec(),
            );
            let _ = policy.act_batch::<ChaCha8Rng>(&l, &tg, &m, rows, None);
            let mut times = Vec::new();
            let t0 = Instant::now();
            while t0.elapsed().as_secs_f64() < seconds.min(2.0) || times.len() < 5 {
                let t = Instant::now();
                let _ = black_box(policy.act_batch::<ChaCha8Rng>(&l, &tg, &m, rows, None));
                times.push(t.elapsed().as_secs_f64() * 1e3);
            }
            times.sort_by(f64::total_cmp);
            times[times.len() / 2]
        };
        let (l1, l64) = (lat(1), lat(64));
        let ups = median(&fig.updates_per_s);
        let mut line = format!(
            "  {label}: d_model {} layers {} heads {} d_ff {} hidden {}, {parameters} parameters per network: \
             {ups:.1} SAC updates/s at batch {b} ({path})",
            pc.d_model, pc.layers, pc.heads, pc.d_ff, pc.hidden
        );
        if let Some(version) = &fig.pytorch_version {
            let theirs = median(&fig.pytorch_per_s);
            let ratios = fig.ratios();
            line += &format!(" against {version} {theirs:.1}: escape {:.2}x PyTorch", median(&ratios));
            if rounds > 1 {
                let lo = ratios.iter().copied().fold(f64::INFINITY, f64::min);
                let hi = ratios.iter().copied().fold(0.0, f64::max);
                line += &format!(
                    " (medians of {rounds} rounds; the ratio is the median of the rounds' ratios, \
                     {lo:.2}x-{hi:.2}x)"
                );
            }
        }
        println!("{line}; inference median {l1:.3} ms at batch 1, {l64:.3} ms at batch 64");
        figures.push(fig);
    }
    Ok(figures)
}

/// One figure of `escape bench ppo`: a PPO update of a rollout the size the actors send
/// (`ppo.rollout` x `actor.envs` rows), and the acting step at `actor.envs`.
#[derive(Debug, Clone, Copy)]
pub struct PpoFigure {
    /// Rows of one update.
    pub rows: usize,
    /// Minibatch updates in one update (epochs x ceil(rows / minibatch)).
    pub minibatches: usize,
    /// Milliseconds per update (median over the run).
    pub update_ms: f64,
    /// Rows learned per second: the most environment steps/s on-policy training can use.
    pub rows_per_s: f64,
    /// The actors' batched inference at `actor.envs`, milliseconds (median).
    pub act_ms: f64,
}

/// `escape bench ppo`: PPO updates of the configured network on a random rollout of
/// `ppo.rollout` x `actor.envs` rows for `seconds`, and the acting step — the figures the
/// cluster's cost model rests on (BENCHMARKS.md, "Time to quality on the cluster").
pub fn ppo(config: &escape_config::Config, seconds: f64) -> Result<PpoFigure> {
    use escape_policy::ppo::{Ppo, Rollout};
    let shape = escape_config::shape_of(config);
    let (envs, steps) = (config.actor.envs, config.ppo.rollout);
    if envs == 0 || steps == 0 {
        bail!("actor.envs and ppo.rollout must be at least 1");
    }
    let rows = envs * steps;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let b = random_batch(rows, &shape, &mut rng);
    let valid =
        |r: usize| b.mask[r * shape.actions..(r + 1) * shape.actions].iter().filter(|m| **m > 0.0).count();
    let rollout = Rollout {
        envs,
        steps,
        action: (0..rows)
            .map(|r| {
                let m = &b.mask[r * shape.actions..(r + 1) * shape.actions];
                m.iter().position(|v| *v > 0.0).unwrap_or(0) as i64
            })
            .collect(),
        log_prob: (0..rows).map(|r| -(valid(r).max(1) as f32).ln()).collect(),
        value: vec![0.0; rows],
        reward: b.reward.clone(),
        done: b.terminated.iter().map(|t| *t > 0.0).collect(),
        next_value: vec![0.0; rows],
        lidar: b.lidar,
        target: b.target,
        mask: b.mask,
    };
    let mut ppo = Ppo::seeded(config.policy.clone(), config.ppo.clone(), shape, 0);
    let minibatches = config.ppo.epochs * rows.div_ceil(config.ppo.minibatch.max(1));
    println!(
        "escape bench ppo: an update of {rows} rows (ppo.rollout {steps} x actor.envs {envs}), {} epochs of minibatches of {}: {minibatches} minibatch updates; {} CPU threads available",
        config.ppo.epochs,
        config.ppo.minibatch,
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    let _ = ppo.update(&rollout, &mut rng, false); // warm-up
    let mut times = Vec::new();
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < seconds || times.len() < 3 {
        let t = Instant::now();
        black_box(ppo.update(&rollout, &mut rng, false));
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let update_ms = median(&times);
    let policy = Policy::from_actor(&ppo.actor, config.policy.clone(), shape);
    let (l, tg, m) = (
        &rollout.lidar[..envs * shape.beams],
        &rollout.target[..envs * shape.target],
        &rollout.mask[..envs * shape.actions],
    );
    let mut acts = Vec::new();
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < seconds.min(2.0) || acts.len() < 5 {
        let t = Instant::now();
        black_box(policy.act_batch::<ChaCha8Rng>(l, tg, m, envs, None).context("the acting step")?);
        acts.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let fig = PpoFigure {
        rows,
        minibatches,
        update_ms,
        rows_per_s: rows as f64 / (update_ms / 1e3),
        act_ms: median(&acts),
    };
    println!(
        "  {} updates: {:.1} ms an update (median), {:.0} rows learned/s ({:.1} minibatch updates/s); acting at batch {envs}: {:.3} ms ({:.0} env steps/s of inference)",
        times.len(),
        fig.update_ms,
        fig.rows_per_s,
        minibatches as f64 / (update_ms / 1e3),
        fig.act_ms,
        envs as f64 / (fig.act_ms / 1e3)
    );
    Ok(fig)
}
