//! `escape train`: by default the services on one machine (a replay, a learner and actors
//! over loopback gRPC, [`train_cluster`]); with `--in-process` (and for PPO) the same
//! environment pool, the replay's table and rate limiter and the same learner in one loop
//! (`escape_learner::local`), with a progress line, a learning-curve CSV and periodic
//! checkpoints. Both read the same `[replay]`, `[actor]` and `[learner]` sections.

use crate::config::Config;
use anyhow::{Context, Result, bail};
use escape_actor::TaskPool;
use escape_actor::remote::{ActorArgs, ActorStats};
use escape_learner::local::{PpoRunner, PpoStart, SacTrainer};
use escape_learner::service::{LearnerArgs, LearnerStats};
use escape_policy::PolicyConfig;
use escape_policy::weights::encode_actor;
use escape_proto::service::Shutdown;
use escape_replay::ReplayCore;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;
use std::time::Instant;
use tokio::net::TcpListener;

mod curve;
mod periodic;
use curve::{Curve, Row};
use escape_eval::periodic::{EvalPoint, PeriodicEval};
use periodic::signal_stop;

/// The periodic evaluation of `--eval-*` and `--stop-at`.
fn periodic_eval(args: &TrainArgs) -> Result<PeriodicEval> {
    PeriodicEval::new(
        args.eval_scenarios.clone(),
        args.eval_per_category,
        args.eval_temperature,
        args.stop_at.clone(),
    )
}

#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// Method: ours (mask + guide), sac-am (mask only), sac-hy (guide only), sac (neither),
    /// ppo (on-policy, the same network, mask on; [ppo] in the config).
    #[arg(long, default_value = "ours")]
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

/// `escape train --method ppo`: rollouts of `[ppo] rollout` steps per environment, then
/// PPO epochs. Resumes from `<out>/ppo.ckpt` (the actor, the critic, both optimisers and
/// the counters) when it is there; otherwise starts fresh or, with `--init-weights`, from
/// trained actor weights (the critic learns alone first, `ppo.critic_warmup` rollouts).
fn run_ppo(args: &TrainArgs, config: &Config, policy: PolicyConfig, tasks: &TaskPool) -> Result<ExitCode> {
    let eval = periodic_eval(args)?;
    let envs = args.envs.unwrap_or(config.actor.envs);
    let (mut runner, started) =
        PpoRunner::open(config, policy.clone(), envs, args.seed, &args.out, args.init_weights.as_deref())?;
    let (ckpt, weights) = (args.out.join("ppo.ckpt"), args.out.join("actor.weights"));
    let (mut trained_s, mut warmup) = (0.0f64, 0usize);
    match started {
        PpoStart::Resumed { trained_s: t } => {
            trained_s = t;
            eprintln!(
                "escape train: resuming {} at {} PPO updates, {} env steps, {:.1} min trained{}",
                ckpt.display(),
                runner.ppo.updates,
                runner.pool.env_steps,
                trained_s / 60.0,
                if args.init_weights.is_some() {
                    " (--init-weights ignored: the checkpoint goes on)"
                } else {
                    ""
                }
            );
        }
        PpoStart::FromWeights { version } => {
            warmup = config.ppo.critic_warmup;
            eprintln!(
                "escape train: the actor starts from {} (version {version}); the critic learns alone for {warmup} rollouts",
                args.init_weights.as_deref().unwrap_or(std::path::Path::new("?")).display()
            );
        }
        PpoStart::Fresh => {}
    }
    let mut curve = Curve::open(&args.out, runner.ppo.updates == 0 && runner.pool.env_steps == 0)?;
    let start = Instant::now();
    let limit = args.minutes * 60.0;
    let save = |runner: &PpoRunner, trained: f64| -> Result<()> {
        runner.save(&args.out, trained)?;
        if args.average > 0 {
            escape_learner::local::keep_copy(&args.out, runner.ppo.updates)?;
        }
        Ok(())
    };
    if args.eval_every > 0.0 || !args.stop_at.is_empty() {
        eprintln!("escape train: evaluating every {} min on {}", args.eval_every, eval.describe());
    }
    let (mut last_save, mut last_eval, mut paused) = (0.0f64, 0.0f64, 0.0f64);
    let mut reached = None;
    let mut rollouts = 0u64;
    let stop = signal_stop();
    loop {
        // Minutes of training in all, the pauses for evaluation left out.
        let elapsed = start.elapsed().as_secs_f64();
        let trained = trained_s + elapsed - paused;
        if stop.is_triggered() {
            eprintln!("escape train: stopping on a signal (the weights and ppo.ckpt are written now)");
            break;
        }
        if elapsed >= limit
            || (args.env_steps > 0 && runner.pool.env_steps >= args.env_steps)
            || (args.max_updates > 0 && runner.ppo.updates >= args.max_updates)
        {
            break;
        }
        // The weights and the checkpoint, every learner.checkpoint_every_s: a long PPO run
        // can be evaluated while it trains, and a crash loses at most one interval (a
        // signal, none: the loop stops and saves).
        if elapsed - last_save >= config.learner.checkpoint_every_s.max(1) as f64 {
            last_save = elapsed;
            save(&runner, trained)?;
        }
        if args.eval_every > 0.0 && elapsed - last_eval >= args.eval_every * 60.0 && rollouts > 0 {
            last_eval = elapsed;
            let t = Instant::now();
            let w =
                encode_actor(&runner.ppo.actor, &runner.ppo.config, &runner.ppo.shape, runner.ppo.updates)?;
            let at = EvalPoint {
                trained_s: trained,
                env_steps: runner.pool.env_steps,
                updates: runner.ppo.updates,
            };
            let (q, done) = eval.run(config, &policy, &w, &args.out, at)?;
            paused += t.elapsed().as_secs_f64();
            if done {
                reached = Some((trained, q.success, q.spl.unwrap_or(f64::NAN)));
                break;
            }
        }
        let mut next = |rng: &mut ChaCha8Rng| tasks.pick(rng).clone();
        let rollout = runner.collect(&mut next, config.ppo.rollout)?;
        let mut rng = ChaCha8Rng::seed_from_u64(args.seed ^ runner.ppo.updates);
        let critic_only = warmup > 0;
        warmup = warmup.saturating_sub(1);
        let stats = runner.ppo.update(&rollout, &mut rng, critic_only);
        rollouts += 1;
        let elapsed = start.elapsed().as_secs_f64();
        let (pool, updates) = (&runner.pool, runner.ppo.updates);
        eprintln!(
            "[{elapsed:>6.0} s] env steps {:>8} ({:.0}/s)  updates {updates:>6}  episodes {:>5}  success(last {}) {:.2}  entropy {:.2}  value loss {:.4}  KL {:.4}  clipped {:.2}  expl. var {:.2}{}",
            pool.env_steps,
            pool.env_steps as f64 / (trained_s + elapsed - paused).max(1e-9),
            pool.episodes,
            pool.recent.len(),
            pool.recent.success_rate(),
            stats.entropy,
            stats.value_loss,
            stats.approx_kl,
            stats.clip_fraction,
            stats.explained_variance,
            if critic_only { "  (critic warm-up)" } else { "" }
        );
        curve.write(&Row {
            seconds: trained_s + elapsed - paused,
            env_steps: pool.env_steps,
            updates,
            episodes: pool.episodes,
            success_recent: pool.recent.success_rate(),
            entropy: stats.entropy,
            policy_loss: Some(stats.policy_loss),
            value_loss: Some(stats.value_loss),
            approx_kl: (!critic_only).then_some(stats.approx_kl),
            clip_fraction: (!critic_only).then_some(stats.clip_fraction),
            explained_variance: Some(stats.explained_variance),
            episode_return: pool.recent.mean_return(),
            ..Row::default()
        })?;
    }
    let trained = trained_s + start.elapsed().as_secs_f64() - paused;
    save(&runner, trained)?;
    eprintln!(
        "done: {} env steps, {} PPO minibatch updates, {:.1} min trained; weights {}, checkpoint {} (resume: run the same command again)",
        runner.pool.env_steps,
        runner.ppo.updates,
        trained / 60.0,
        weights.display(),
        ckpt.display()
    );
    if args.average > 0 {
        escape_learner::local::write_average(&args.out, args.average, config, &policy)?;
    }
    eval.report(reached, trained, runner.pool.env_steps);
    Ok(ExitCode::SUCCESS)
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
    if !args.in_process && !args.method.on_policy() {
        return train_cluster(args, envs, config);
    }
    let policy = args.method.policy(config.policy.clone());
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let t0 = Instant::now();
    let tasks = escape_actor::training_tasks(config, &args.categories, 2)?;
    eprintln!(
        "escape train: method {}, {} training scenarios ({}), generated in {:.1} s; writing to {}",
        args.method,
        tasks.len(),
        tasks.describe(),
        t0.elapsed().as_secs_f64(),
        args.out.display()
    );
    escape_sim::files::write_atomic(
        &args.out.join("config.toml"),
        config.run_toml(args.method.name(), policy.clone()).as_bytes(),
    )?;
    if args.method.on_policy() {
        return run_ppo(args, config, policy, &tasks);
    }
    let mut trainer =
        SacTrainer::open(config, policy, args.method.guided(), envs, args.seed, &args.out, args.max_updates)?;
    let resumed = trainer.learning.resumed;
    if resumed {
        eprintln!(
            "escape train: resuming {} at update {} (weights v{}), {} env steps; the in-memory replay fills again first",
            args.out.join("learner.ckpt").display(),
            trainer.learner().sac.updates,
            trainer.learner().version(),
            trainer.pool().env_steps
        );
    }
    let mut curve = Curve::open(&args.out, !resumed)?;
    let start = Instant::now();
    let limit = args.minutes * 60.0;
    let mut last_print = 0.0f64;
    let mut stats = escape_policy::UpdateStats::default();
    let ckpt = args.out.join("learner.ckpt");
    let eval = periodic_eval(args)?;
    let (mut last_eval, mut paused, mut reached) = (0.0f64, 0.0f64, None);
    let stop = signal_stop();
    loop {
        let elapsed = start.elapsed().as_secs_f64();
        let updates = trainer.learner().sac.updates;
        if args.eval_every > 0.0 && elapsed - last_eval >= args.eval_every * 60.0 && updates > 0 {
            last_eval = elapsed;
            let t = Instant::now();
            if let Some(w) = trainer.learner().weights()? {
                let at =
                    EvalPoint { trained_s: elapsed - paused, env_steps: trainer.pool().env_steps, updates };
                let (q, done) = eval.run(config, &trainer.learner().sac.config, &w.data, &args.out, at)?;
                if done {
                    reached = Some((elapsed - paused, q.success, q.spl.unwrap_or(f64::NAN)));
                    break;
                }
            }
            paused += t.elapsed().as_secs_f64();
        }
        if stop.is_triggered() {
            eprintln!("escape train: stopping on a signal (the checkpoint is written now)");
            break;
        }
        if elapsed >= limit
            || (args.env_steps > 0 && trainer.pool().env_steps >= args.env_steps)
            || trainer.learning.reached_max()
        {
            break;
        }
        let mut next = |rng: &mut ChaCha8Rng| tasks.pick(rng).clone();
        trainer.step(&mut next)?;
        match trainer.train() {
            Ok(Some(s)) => stats = s,
            Ok(None) => {}
            Err(e) => {
                // Diverged: the last good parameters are written before it stops.
                trainer.finish()?;
                return Err(e);
            }
        }
        let elapsed = start.elapsed().as_secs_f64();
        // A row every 5 s, and the last one when the run reaches its --env-steps.
        let finishing = args.env_steps > 0 && trainer.pool().env_steps >= args.env_steps;
        if elapsed - last_print >= 5.0 || finishing {
            last_print = elapsed;
            let (pool, updates) = (trainer.pool(), trainer.learner().sac.updates);
            let guided = pool.guided_steps as f64 / pool.env_steps.max(1) as f64;
            eprintln!(
                "[{elapsed:>6.0} s] env steps {:>8} ({:.0}/s)  updates {updates:>6} ({:.1}/s)  episodes {:>5}  success(last {}) {:.2}  alpha {:.3}  entropy {:.2}  guided {guided:.2}",
                pool.env_steps,
                pool.env_steps as f64 / elapsed,
                updates as f64 / elapsed,
                pool.episodes,
                pool.recent.len(),
                pool.recent.success_rate(),
                stats.alpha,
                stats.entropy,
            );
            curve.write(&Row {
                seconds: elapsed,
                env_steps: pool.env_steps,
                updates,
                episodes: pool.episodes,
                success_recent: pool.recent.success_rate(),
                entropy: stats.entropy,
                alpha: Some(stats.alpha),
                critic_loss: Some(stats.critic_loss),
                guided_fraction: Some(guided),
                episode_return: pool.recent.mean_return(),
                ..Row::default()
            })?;
        }
    }
    let (env_steps, updates, episodes, success) = {
        let p = trainer.pool();
        (p.env_steps, trainer.learner().sac.updates, p.episodes, p.recent.success_rate())
    };
    trainer.finish()?;
    eprintln!(
        "done: {} env steps, {} updates, {} episodes in {:.0} s; recent success {:.2}; checkpoint {}",
        env_steps,
        updates,
        episodes,
        start.elapsed().as_secs_f64(),
        success,
        ckpt.display()
    );
    eval.report(reached, start.elapsed().as_secs_f64() - paused, env_steps);
    Ok(ExitCode::SUCCESS)
}

/// The one-machine cluster of `escape train`: a replay, a learner and `--actors` actors over
/// loopback gRPC in one process (the code of `escape replay | learner | actor`), with a
/// progress line, curve.csv, periodic evaluation (eval.csv), stopped in order (actors,
/// learner, replay) on Ctrl-C or at a limit.
fn train_cluster(args: &TrainArgs, envs: usize, config: &Config) -> Result<ExitCode> {
    escape_proto::service::init_logs();
    if args.actors == 0 {
        bail!("--actors must be at least 1");
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    // What every role derives from the config and the method, derived once here.
    let plan = escape_config::Plan::of(config, args.method)?;
    escape_sim::files::write_atomic(
        &args.out.join("config.toml"),
        config.run_toml(args.method.name(), plan.policy.clone()).as_bytes(),
    )?;
    let t0 = Instant::now();
    let tasks = Arc::new(escape_actor::training_tasks(config, &args.categories, 2)?);
    eprintln!(
        "escape train: method {}, {} training scenarios ({}) in {:.1} s; 1 replay, 1 learner, {} actor(s) x {} envs on loopback; writing to {}",
        args.method,
        tasks.len(),
        tasks.describe(),
        t0.elapsed().as_secs_f64(),
        args.actors,
        envs,
        args.out.display()
    );
    let rt = escape_proto::service::runtime()?;
    rt.block_on(async {
        let shutdown = Shutdown::new();
        shutdown.on_signals();
        // The parts stop in order, each on its own signal: the actors first (their held
        // batches are acknowledged by the still-running replay), then the learner (its final
        // checkpoint), then the replay (its final checkpoint holds everything acknowledged).
        let (actors_sd, learner_sd, replay_sd) = (Shutdown::new(), Shutdown::new(), Shutdown::new());
        let core = ReplayCore::start(escape_config::replay_options(config, Some(args.out.join("replay.ckpt")), args.seed)?)?;
        let replay_listener = TcpListener::bind("127.0.0.1:0").await?;
        let replay_addr = replay_listener.local_addr()?.to_string();
        let learner_listener = TcpListener::bind("127.0.0.1:0").await?;
        let learner_addr = learner_listener.local_addr()?.to_string();
        let replay_task = tokio::spawn(escape_replay::serve(Arc::clone(&core), replay_listener, replay_sd.clone()));
        let lstats = Arc::new(LearnerStats::default());
        let learner_task = tokio::spawn(escape_learner::service::run(
            LearnerArgs {
                replay: replay_addr.clone(),
                listen: learner_addr.clone(),
                metrics: None,
                out: args.out.clone(),
                method: args.method,
                max_updates: args.max_updates,
                seed: args.seed,
            },
            config.clone(),
            plan.clone(),
            learner_listener,
            learner_sd.clone(),
            Arc::clone(&lstats),
        ));
        // The periodic evaluation follows the learner's published weights, as an actor does.
        let (live_tx, live) = tokio::sync::watch::channel(None);
        if args.eval_every > 0.0 {
            let (url, stop) = (escape_proto::service::endpoint_url(&learner_addr), actors_sd.clone());
            tokio::spawn(async move {
                if let Some(why) = escape_proto::service::follow_weights(&url, (0, 0), &live_tx, &stop, |_| {}).await
                {
                    tracing::warn!("periodic evaluation: {why}");
                }
            });
        }
        let mut actor_tasks = Vec::new();
        let mut astats = Vec::new();
        for id in 0..args.actors {
            let stats = Arc::new(ActorStats::default());
            astats.push(Arc::clone(&stats));
            actor_tasks.push(tokio::spawn(escape_actor::remote::run(
                ActorArgs {
                    replay: replay_addr.clone(),
                    learner: learner_addr.clone(),
                    id: id as u32,
                    method: args.method,
                    categories: args.categories.clone(),
                    envs: Some(envs),
                    metrics: None,
                    max_steps: 0,
                    seed: args.seed,
                    scene_cache: None,
                },
                config.clone(),
                plan.clone(),
                Some(Arc::clone(&tasks)),
                actors_sd.clone(),
                stats,
            )));
        }
        // A resumed run's curve goes on (the learner resumes from the same folder).
        let mut curve = Curve::open(&args.out, false)?;
        let start = Instant::now();
        let limit = args.minutes * 60.0;
        let mut last_eval = Instant::now();
        let eval = periodic_eval(args)?;
        let mut reached = None;
        loop {
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_secs(5)) => {}
                _ = shutdown.wait() => break,
            }
            let elapsed = start.elapsed().as_secs_f64();
            let steps: u64 = astats.iter().map(|s| s.env_steps.load(Ordering::Relaxed)).sum();
            let episodes: u64 = astats.iter().map(|s| s.episodes.load(Ordering::Relaxed)).sum();
            let guided: u64 = astats.iter().map(|s| s.guided_steps.load(Ordering::Relaxed)).sum();
            let (mut n, mut succ) = (0usize, 0.0);
            for s in &astats {
                let (k, r) = s.success_rate();
                n += k;
                succ += r * k as f64;
            }
            let success = if n > 0 { succ / n as f64 } else { 0.0 };
            let updates = lstats.updates.load(Ordering::Relaxed);
            let resumed_from = lstats.resumed_from.load(Ordering::Relaxed);
            let version = lstats.version.load(Ordering::Relaxed);
            let (st, staleness) = *lstats.last.lock().unwrap_or_else(|p| p.into_inner());
            let info = core.info();
            let actor_version = astats.iter().map(|s| s.weights_version.load(Ordering::Relaxed)).min().unwrap_or(0);
            eprintln!(
                "[{elapsed:>6.0} s] env steps {steps:>8} ({:.0}/s)  updates {updates:>6} ({:.1}/s)  weights v{version} (actors v{actor_version}, staleness {staleness:.0})  replay {}  episodes {episodes}  success(last {n}) {success:.2}  alpha {:.3}  guided {:.2}  rate limiter: inserts held {:.0}%, samples held {:.0}%",
                steps as f64 / elapsed.max(1e-9),
                (updates - resumed_from) as f64 / elapsed.max(1e-9),
                info.size,
                st.alpha,
                guided as f64 / steps.max(1) as f64,
                // The share of the time the replay's rate limiter held an insert back
                // (the actors wait for the learner: learner-bound when near 100%), and held
                // the learner's sample back (it waits for the actors: actor-bound).
                100.0 * info.insert_blocked_seconds / elapsed.max(1e-9),
                100.0 * info.sample_blocked_seconds / elapsed.max(1e-9),
            );
            curve.write(&Row {
                seconds: elapsed,
                env_steps: steps,
                updates,
                episodes,
                success_recent: success,
                entropy: st.entropy,
                alpha: Some(st.alpha),
                critic_loss: Some(st.critic_loss),
                guided_fraction: Some(guided as f64 / steps.max(1) as f64),
                staleness: Some(staleness),
                replay_size: Some(info.size),
                episode_return: {
                    let r: Vec<f64> = astats.iter().filter_map(|s| s.mean_return()).collect();
                    (!r.is_empty()).then(|| r.iter().sum::<f64>() / r.len() as f64)
                },
                ..Row::default()
            })?;
            if args.eval_every > 0.0 && last_eval.elapsed().as_secs_f64() >= args.eval_every * 60.0 {
                last_eval = Instant::now();
                // The learner's live weights (as its actors get them: at most
                // `learner.publish_every` updates behind the counters the row is stamped
                // with), never a checkpoint file that may be minutes old; evaluated off the
                // runtime's threads while the parts keep training.
                let read = live.borrow().as_ref().map(|w| w.data.to_vec());
                if read.is_none() {
                    eprintln!("escape train: periodic evaluation skipped: the learner has published no weights yet");
                }
                if let Some(w) = read {
                    let (config, eval, out) = (config.clone(), eval.clone(), args.out.clone());
                    let policy = plan.policy.clone();
                    let at = EvalPoint { trained_s: elapsed, env_steps: steps, updates };
                    let r = tokio::task::spawn_blocking(move || eval.run(&config, &policy, &w, &out, at)).await?;
                    match r {
                        Ok((q, true)) => {
                            reached = Some((elapsed, q.success, q.spl.unwrap_or(f64::NAN)));
                            break;
                        }
                        Ok(_) => {}
                        Err(e) => tracing::warn!("periodic evaluation failed: {e:#}"),
                    }
                }
            }
            if elapsed >= limit || (args.env_steps > 0 && steps >= args.env_steps) {
                break;
            }
            if learner_task.is_finished() || replay_task.is_finished() || actor_tasks.iter().any(|t| t.is_finished())
            {
                eprintln!("escape train: a part stopped on its own; stopping the others");
                break;
            }
        }
        eprintln!("escape train: stopping the actors, then the learner, then the replay (checkpoints are written as each stops)");
        core.admit_all();
        actors_sd.trigger();
        let mut failed = Vec::new();
        for (i, t) in actor_tasks.into_iter().enumerate() {
            if let Err(e) = t.await? {
                failed.push(format!("actor {i}: {e:#}"));
            }
        }
        let (sent, acked): (u64, u64) = astats
            .iter()
            .map(|s| (s.sent.load(Ordering::Relaxed), s.acked.load(Ordering::Relaxed)))
            .fold((0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
        eprintln!("escape train: actors stopped ({acked} of {sent} transitions sent acknowledged)");
        learner_sd.trigger();
        if let Err(e) = learner_task.await? {
            failed.push(format!("learner: {e:#}"));
        }
        replay_sd.trigger();
        if let Err(e) = replay_task.await? {
            failed.push(format!("replay: {e:#}"));
        }
        if !failed.is_empty() {
            bail!("{}", failed.join("; "));
        }
        let steps: u64 = astats.iter().map(|s| s.env_steps.load(Ordering::Relaxed)).sum();
        eprintln!(
            "done: {steps} env steps, {} updates in {:.0} s; checkpoint {} (resume: run the same command again)",
            lstats.updates.load(Ordering::Relaxed),
            start.elapsed().as_secs_f64(),
            args.out.join("learner.ckpt").display()
        );
        eval.report(reached, start.elapsed().as_secs_f64(), steps);
        Ok(ExitCode::SUCCESS)
    })
}
