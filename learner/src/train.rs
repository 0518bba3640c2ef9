//! `escape train`'s run, without its command line: what every run shares (the run folder
//! and its `config.toml`, the training tasks, the line that says how it trains, the final
//! checkpoint and the time to quality), and the choice of run by method: PPO's rollouts and
//! updates in one process ([`crate::local::PpoTrainer`]), SAC `--in-process`
//! ([`crate::local::SacRun`]) or SAC on the services over loopback gRPC
//! ([`crate::cluster::Cluster`]); every one driven by the one [`Training`] driver.

use crate::Learner;
use crate::cluster::{Cluster, ClusterArgs};
use crate::curve::Curve;
use crate::local::{PpoTrainer, SacRun, SacTrainer};
use crate::ppo::PpoStart;
use crate::training::{Outcome, Schedule, Training};
use anyhow::{Context, Result, bail};
use escape_config::Config;
use escape_eval::periodic::PeriodicEval;
use escape_proto::service::Shutdown;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

/// What a training run is asked for (`escape train`'s flags, each documented there).
#[derive(Debug, Clone)]
pub struct TrainPlan {
    pub method: escape_policy::Method,
    pub minutes: f64,
    /// 0 = no limit.
    pub env_steps: u64,
    /// Environments per actor (default: `actor.envs`).
    pub envs: Option<usize>,
    pub categories: Vec<String>,
    pub out: PathBuf,
    pub seed: u64,
    pub actors: usize,
    /// 0 = no limit.
    pub max_updates: u64,
    /// Minutes between periodic evaluations (0 = never).
    pub eval_every: f64,
    pub eval_per_category: usize,
    pub eval_scenarios: Option<PathBuf>,
    pub eval_temperature: f32,
    /// `[success, spl]` or `[success]` or empty.
    pub stop_at: Vec<f64>,
    pub init_weights: Option<PathBuf>,
    /// Copies averaged at the end (PPO; 0 = off).
    pub average: usize,
    pub in_process: bool,
    /// PPO on the services over loopback (a replay as a queue, a learner, `actors` actors),
    /// as the cluster trains it; SAC always trains so unless `in_process`.
    pub services: bool,
}

/// The driver of `--minutes`, `--env-steps`, `--eval-*` and `--stop-at`.
fn training(args: &TrainPlan, config: &Config, policy: escape_policy::PolicyConfig) -> Result<Training> {
    let eval = PeriodicEval::new(
        args.eval_scenarios.clone(),
        args.eval_per_category,
        args.eval_temperature,
        args.stop_at.clone(),
    )?;
    let schedule = Schedule {
        minutes: args.minutes,
        env_steps: args.env_steps,
        eval_every: args.eval_every,
        out: args.out.clone(),
    };
    Ok(Training::new(schedule, eval, config.clone(), policy))
}

/// Ctrl-C or SIGTERM for the runs without a runtime (PPO, `--in-process`): they stop at
/// the end of the rollout or step in hand and write their checkpoint, so a stop loses
/// nothing trained (as the services do).
fn signal_stop() -> Shutdown {
    let stop = Shutdown::new();
    stop.on_signals_in_thread();
    stop
}

/// `escape train`'s run: checks what was asked, starts the run `args.method` trains by
/// (PPO's loop, `--in-process`'s loop, or the loopback cluster), drives it to a stop and
/// writes its final checkpoint and the time to quality.
pub fn run(args: &TrainPlan, config: &Config) -> Result<()> {
    let envs = args.envs.unwrap_or(config.actor.envs);
    if envs == 0 {
        bail!("--envs must be at least 1");
    }
    if !args.method.on_policy() && args.init_weights.is_some() {
        bail!(
            "--init-weights works with --method ppo only (method {} here; a SAC run resumes from its learner.ckpt)",
            args.method
        );
    }
    if args.average > 0 && !args.method.on_policy() {
        bail!(
            "--average works with --method ppo only (method {} here); average a SAC run's copies with `escape average`",
            args.method
        );
    }
    // A run folder of the other kind is never trained over (its actor.weights would be).
    let (mine, theirs, kind, method) = if args.method.on_policy() {
        ("ppo.ckpt", "learner.ckpt", "a SAC run", "ours")
    } else {
        ("learner.ckpt", "ppo.ckpt", "a PPO run", "ppo")
    };
    if args.out.join(theirs).exists() && !args.out.join(mine).exists() {
        bail!(
            "--out {} holds {kind} ({theirs}): resume it with --method {method} (or the method its config.toml names), or pick another --out",
            args.out.display()
        );
    }
    if args.services && args.in_process {
        bail!("--services and --in-process: pick one (the services over loopback, or one loop)");
    }
    if args.services && (args.init_weights.is_some() || args.average > 0) {
        bail!("--init-weights and --average train PPO in one process: leave out --services");
    }
    if !args.in_process && !args.method.on_policy() {
        return train_cluster(args, envs, config);
    }
    if args.services {
        // PPO's rollouts through the replay as a queue: each transition learned from once,
        // one update's worth waiting and a few batches in flight per actor (beyond them the
        // actors wait), so that rows are two or three updates old when learned from, inside
        // `ppo.max_lag`; unless the config sets up the queue itself.
        let mut config = config.clone();
        if !config.replay.queue {
            config.replay.queue = true;
            config.replay.prioritized = false;
            config.replay.capacity = config.queue_rows() as usize;
            config.actor.max_unacked = config.actor.max_unacked.min(4);
        }
        config.validate_rest().context("--services: the config with replay.queue")?;
        return train_cluster(args, envs, &config);
    }
    let policy = args.method.policy(config.policy.clone());
    let training = training(args, config, policy.clone())?;
    let tasks = prepare(args, config, &policy, "")?;
    let stop = signal_stop();
    if args.method.on_policy() {
        let limits = (args.max_updates, args.average);
        let mut run = PpoTrainer::open(
            config,
            policy,
            envs,
            args.seed,
            &args.out,
            args.init_weights.as_deref(),
            tasks,
            limits,
        )?;
        let ckpt = run.learning.checkpoint_path().display().to_string();
        match run.start {
            PpoStart::Resumed => eprintln!(
                "escape train: resuming {ckpt} at {} PPO updates, {} env steps, {:.1} min trained{}",
                run.learning.updates(),
                run.pool.env_steps,
                run.learning.counters.trained_s() / 60.0,
                if args.init_weights.is_some() {
                    " (--init-weights ignored: the checkpoint goes on)"
                } else {
                    ""
                }
            ),
            PpoStart::FromWeights { version } => eprintln!(
                "escape train: the actor starts from {} (version {version}); the critic learns alone for {} rollouts",
                args.init_weights.as_deref().unwrap_or(std::path::Path::new("?")).display(),
                run.learning.learner.warmup
            ),
            PpoStart::Fresh => {}
        }
        let mut curve = Curve::open(&args.out, run.start != PpoStart::Resumed)?;
        let outcome = training.drive(&mut run, &mut curve, &stop);
        return finish(&training, outcome, |t| run.finish(t, config));
    }
    let trainer =
        SacTrainer::open(config, policy, args.method.guided(), envs, args.seed, &args.out, args.max_updates)?;
    if trainer.learning.resumed {
        eprintln!(
            "escape train: resuming {} at update {} (weights v{}), {} env steps; the in-memory replay fills again first",
            trainer.learning.checkpoint_path().display(),
            trainer.learning.updates(),
            trainer.learner().version(),
            trainer.pool().env_steps
        );
    }
    let mut curve = Curve::open(&args.out, !trainer.learning.resumed)?;
    let mut run = SacRun::new(trainer, tasks);
    let outcome = training.drive(&mut run, &mut curve, &stop);
    finish(&training, outcome, |t| run.finish(t))
}

/// What every run starts with: the run folder, its `config.toml` (with the network `policy`
/// the method trains) and the training tasks, said in a line (`parts` ends it: how it trains).
fn prepare(
    args: &TrainPlan,
    config: &Config,
    policy: &escape_policy::PolicyConfig,
    parts: &str,
) -> Result<Arc<escape_actor::TaskPool>> {
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    escape_sim::files::write_atomic(
        &args.out.join("config.toml"),
        config.run_toml(args.method.name(), policy.clone()).as_bytes(),
    )?;
    let t0 = Instant::now();
    let tasks = Arc::new(escape_actor::training_tasks(config, &args.categories, 2)?);
    eprintln!(
        "escape train: method {}, {} training scenarios ({}) in {:.1} s{parts}; writing to {}",
        args.method,
        tasks.len(),
        tasks.describe(),
        t0.elapsed().as_secs_f64(),
        args.out.display()
    );
    Ok(tasks)
}

/// The end of a run in one process: its final checkpoint (also after a failure: a diverged
/// SAC learner writes its last good parameters), then the time to quality.
fn finish(
    training: &Training,
    outcome: Result<Outcome>,
    close: impl FnOnce(Option<f64>) -> Result<()>,
) -> Result<()> {
    match outcome {
        Ok(o) => {
            close(Some(o.trained_s))?;
            training.report(&o);
            Ok(())
        }
        Err(e) => {
            if let Err(c) = close(None) {
                eprintln!("escape train: no final checkpoint: {c:#}");
            }
            Err(e)
        }
    }
}

/// The one-machine cluster of `escape train`: a replay, a learner and `--actors` actors over
/// loopback gRPC in one process ([`crate::cluster`]), driven by the one driver on a
/// thread of its own while the parts run on the runtime, stopped in order (actors, learner,
/// replay) on Ctrl-C or at a limit.
fn train_cluster(args: &TrainPlan, envs: usize, config: &Config) -> Result<()> {
    escape_proto::service::init_logs();
    if args.actors == 0 {
        bail!("--actors must be at least 1");
    }
    // What every role derives from the config and the method, derived once here.
    let plan = escape_config::Plan::of(config, args.method)?;
    let training = training(args, config, plan.policy.clone())?;
    let parts = format!("; 1 replay, 1 learner, {} actor(s) x {envs} envs on loopback", args.actors);
    let tasks = prepare(args, config, &plan.policy, &parts)?;
    let cargs = ClusterArgs {
        out: args.out.clone(),
        seed: args.seed,
        actors: args.actors,
        envs,
        categories: args.categories.clone(),
        max_updates: args.max_updates,
        follow_weights: args.eval_every > 0.0,
    };
    let rt = escape_proto::service::runtime()?;
    rt.block_on(async {
        let asked = Shutdown::new();
        asked.on_signals();
        let mut cluster = Cluster::start(&cargs, config, &plan, tasks, asked.clone()).await?;
        // A resumed run's curve goes on (the learner resumes from the same folder).
        let mut curve = Curve::open(&args.out, false)?;
        let (cluster, outcome) = tokio::task::spawn_blocking(move || {
            let o = training.drive(&mut cluster, &mut curve, &asked);
            (cluster, o.map(|o| (o, training)))
        })
        .await?;
        let stopped = cluster.stop().await;
        let (o, training) = outcome?;
        stopped?;
        training.report(&o);
        Ok(())
    })
}
