//! `escape train`: the command line. The run itself (the run folder, the choice of loop by
//! method, the one driver, the final checkpoint) is `escape_learner::train`: PPO's rollouts
//! and updates in one process by default; with a SAC `--method` the services on one
//! machine (a replay, a learner and actors over loopback gRPC, `escape_learner::cluster`)
//! or, with `--in-process`, the same parts in one loop (`escape_learner::local`). All read
//! the same `[replay]`, `[actor]` and `[learner]` sections.

use crate::config::Config;
use anyhow::{Result, bail};
use escape_learner::train::TrainPlan;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// Method: ppo (the shipped method: on-policy, the transformer network, mask on; [ppo]
    /// in the config; trains in one process, or on the services with --services), or discrete
    /// SAC on the services: ours (mask +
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
    /// schedule). PPO trains this way unless --services.
    #[arg(long)]
    pub in_process: bool,
    /// PPO on the services, as the cluster trains it: a replay as a queue (`replay.queue`),
    /// a learner and --actors actors over loopback gRPC (docs/DISTRIBUTED.md, "PPO across
    /// processes"). SAC methods train on the services unless --in-process.
    #[arg(long)]
    pub services: bool,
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
    let plan = TrainPlan {
        method: args.method,
        minutes: args.minutes,
        env_steps: args.env_steps,
        envs: args.envs,
        categories: args.categories.clone(),
        out: args.out.clone(),
        seed: args.seed,
        actors: args.actors,
        max_updates: args.max_updates,
        eval_every: args.eval_every,
        eval_per_category: args.eval_per_category,
        eval_scenarios: args.eval_scenarios.clone(),
        eval_temperature: args.eval_temperature,
        stop_at: args.stop_at.clone(),
        init_weights: args.init_weights.clone(),
        average: args.average,
        services: args.services,
        in_process: args.in_process,
    };
    escape_learner::train::run(&plan, config)?;
    Ok(ExitCode::SUCCESS)
}
