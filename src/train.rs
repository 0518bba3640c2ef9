//! `escape train`: the command line and the wiring. Every run goes through the one driver
//! ([`escape_learner::Training`]: stop conditions, the periodic evaluation of the live
//! weights, progress lines, `curve.csv` and TensorBoard) and the one learner loop
//! (`escape_learner::learning::Learning`), with one of three runs: by default the services
//! on one machine (a replay, a learner and actors over loopback gRPC,
//! `escape_learner::cluster`); with `--in-process` the same environment pool, the replay's
//! table and rate limiter and the same learner in one loop (`escape_learner::local`); PPO's
//! rollouts and updates (`--method ppo`). All read the same `[replay]`, `[actor]` and
//! `[learner]` sections.

use crate::config::Config;
use anyhow::{Context, Result, bail};
use escape_eval::periodic::PeriodicEval;
use escape_learner::Learner;
use escape_learner::cluster::{Cluster, ClusterArgs};
use escape_learner::curve::Curve;
use escape_learner::local::{PpoTrainer, SacRun, SacTrainer};
use escape_learner::ppo::PpoStart;
use escape_learner::training::{Schedule, Training};
use escape_proto::service::Shutdown;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

/// The driver of `--minutes`, `--env-steps`, `--eval-*` and `--stop-at`.
fn training(args: &TrainArgs, config: &Config, policy: escape_policy::PolicyConfig) -> Result<Training> {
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

#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// Method: ppo (the shipped method: on-policy, the transformer network, mask on; [ppo]
    /// in the config; trains in one process), or discrete SAC on the services: ours (mask +
    /// guide, the paper's), sac-am (mask only), sac-hy (guide only), sac (neither).
    #[arg(long, default_value = "ppo")]
    pub method: escape_policy::Method,
    /// Stop after this many minutes of wall clock.
    #[arg(long, default_value_t = 60.0)]
    pub minutes: f64,
    /// Stop after this many environment steps (0 = no limit).
    #[arg(long, default_value_t = 0)]
    pub env_steps: u64,
    /// Environments stepped together per actor, one batched inference (overrides actor.envs).
    #[arg(long)]
    pub envs: Option<usize>,
    /// Train on these categories of the training set (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "simple,N,N+C,N+C+S,N+C+S+L")]
    pub categories: Vec<String>,
    /// Output folder: learner.ckpt, actor.weights, curve.csv, config.toml.
    #[arg(long, default_value = "runs/default")]
    pub out: PathBuf,
    /// Seed of the run (environments, replay sampling, exploration).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Actor processes' worth of environments (each an actor with --envs environments,
    /// streaming to the replay over loopback gRPC).
    #[arg(long, default_value_t = 1)]
    pub actors: usize,
    /// Stop after this many learner updates in all (0 = no limit).
    #[arg(long, default_value_t = 0)]
    pub max_updates: u64,
    /// Evaluate the newest weights every this many minutes of training (0 = never), on
    /// --eval-per-category episodes per group of the test set (or of --eval-scenarios),
    /// greedy unless --eval-temperature; a row of eval.csv each (every method, every loop).
    #[arg(long, default_value_t = 10.0)]
    pub eval_every: f64,
    /// Episodes per category (or per family of --eval-scenarios) in each periodic evaluation.
    #[arg(long, default_value_t = 10)]
    pub eval_per_category: usize,
    /// Evaluate periodically on the scenario files under DIR (e.g. the suite of `escape
    /// scenarios suite`), --eval-per-category episodes per family, instead of the test set.
    #[arg(long, value_name = "DIR")]
    pub eval_scenarios: Option<PathBuf>,
    /// The periodic evaluation samples at this temperature (1 = the policy itself, the
    /// served mode); 0 = greedy.
    #[arg(long, default_value_t = 0.0)]
    pub eval_temperature: f32,
    /// Time to quality: stop when a periodic evaluation reaches SUCCESS (and SPL, when
    /// given), and print the minutes it took (the time to quality of BENCHMARKS.md).
    #[arg(long, value_name = "SUCCESS[,SPL]", value_delimiter = ',', num_args = 1..=2)]
    pub stop_at: Vec<f64>,
    /// Start the actor from these weights (fine-tuning; its critic first learns alone for
    /// `ppo.critic_warmup` rollouts). Ignored when --out holds a checkpoint to resume
    /// (--method ppo).
    #[arg(long, value_name = "FILE")]
    pub init_weights: Option<PathBuf>,
    /// Weight averaging (PPO): keep a copy of the actor weights at every checkpoint
    /// (`learner.checkpoint_every_s`) and at the end in `<out>/copies/`, and write
    /// `<out>/average.weights`, the parameter-by-parameter mean of the last N copies, with
    /// the inputs listed in `<out>/average.txt` (0 = off). The shipped recipe uses 8.
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub average: usize,
    /// Train in one loop without the services: the environments, a replay table in memory
    /// and the learner take turns on one thread, at the ratio of the same rate limiter
    /// ([replay] min_size, samples_per_insert, error_buffer, capacity; the [actor] guide
    /// schedule). PPO always trains this way.
    #[arg(long)]
    pub in_process: bool,
    /// Flags of the old in-process loop, now config values: refused with the `--set` to use.
    #[arg(long = "learning-starts", hide = true)]
    pub old_learning_starts: Option<String>,
    #[arg(long = "replay", hide = true)]
    pub old_replay: Option<String>,
    #[arg(long = "steps-per-update", hide = true)]
    pub old_steps_per_update: Option<String>,
    #[arg(long = "guide-start", hide = true)]
    pub old_guide_start: Option<String>,
    #[arg(long = "guide-end", hide = true)]
    pub old_guide_end: Option<String>,
}

impl TrainArgs {
    /// An old flag's replacement, if one was given.
    fn old_flag(&self) -> Option<String> {
        let old = [
            (&self.old_learning_starts, "--learning-starts", "--set replay.min_size="),
            (&self.old_replay, "--replay", "--set replay.capacity="),
            (
                &self.old_steps_per_update,
                "--steps-per-update",
                "--set replay.samples_per_insert=(policy.batch / ",
            ),
            (&self.old_guide_start, "--guide-start", "--set actor.guide_start="),
            (&self.old_guide_end, "--guide-end", "--set actor.guide_end="),
        ];
        old.into_iter().find_map(|(v, flag, set)| {
            v.as_ref().map(|v| {
                let close = if set.ends_with("/ ") { ")" } else { "" };
                format!(
                    "{flag} is gone: `escape train` reads [replay] and [actor] in every mode; use {set}{v}{close} \
                     (docs/TRAINING.md)"
                )
            })
        })
    }
}

pub fn run(args: &TrainArgs, config: &Config) -> Result<ExitCode> {
    if let Some(why) = args.old_flag() {
        bail!("{why}");
    }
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
    if !args.in_process && !args.method.on_policy() {
        return train_cluster(args, envs, config);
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
    args: &TrainArgs,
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
    outcome: Result<escape_learner::training::Outcome>,
    close: impl FnOnce(Option<f64>) -> Result<()>,
) -> Result<ExitCode> {
    match outcome {
        Ok(o) => {
            close(Some(o.trained_s))?;
            training.report(&o);
            Ok(ExitCode::SUCCESS)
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
/// loopback gRPC in one process (`escape_learner::cluster`), driven by the one driver on a
/// thread of its own while the parts run on the runtime, stopped in order (actors, learner,
/// replay) on Ctrl-C or at a limit.
fn train_cluster(args: &TrainArgs, envs: usize, config: &Config) -> Result<ExitCode> {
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
        Ok(ExitCode::SUCCESS)
    })
}
