//! The one-machine cluster of `escape train`: a replay, a learner and actors over loopback
//! gRPC in one process — the code of `escape replay | learner | actor`, wired once here —
//! as a [`Run`] of the one driver: a turn is five seconds of the parts training, the
//! progress line and curve row read their counters, and the periodic evaluation takes the
//! learner's published weights as an actor gets them. [`Cluster::stop`] stops the parts in
//! order (actors, learner, replay), each writing its checkpoint.

use crate::curve::Row;
use crate::service::{LearnerArgs, LearnerStats};

use crate::training::{At, Run, Stop, Turn};
use anyhow::{Result, bail};
use escape_actor::TaskPool;
use escape_actor::remote::{ActorArgs, ActorStats};
use escape_config::{Config, Plan};
use escape_proto::service::Shutdown;
use escape_proto::v1::Weights;
use escape_replay::ReplayCore;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};
use tokio::net::TcpListener;
use tokio::task::JoinHandle;

/// What the cluster is asked to train.
#[derive(Debug, Clone)]
pub struct ClusterArgs {
    /// The run folder: the replay's and the learner's checkpoints.
    pub out: PathBuf,
    pub seed: u64,
    /// Actors, each with `envs` environments.
    pub actors: usize,
    pub envs: usize,
    /// The training categories the actors draw tasks from.
    pub categories: Vec<String>,
    /// The learner's update limit (0: none).
    pub max_updates: u64,
    /// Whether the learner's broadcast is followed for the periodic evaluation.
    pub follow_weights: bool,
}

/// The parts, running.
pub struct Cluster {
    core: Arc<ReplayCore>,
    replay: JoinHandle<Result<(), tonic::transport::Error>>,
    learner: JoinHandle<Result<()>>,
    actors: Vec<JoinHandle<Result<()>>>,
    astats: Vec<Arc<ActorStats>>,
    lstats: Arc<LearnerStats>,
    live: tokio::sync::watch::Receiver<Option<Arc<Weights>>>,
    /// Each part stops on its own signal (see [`Cluster::stop`]); `asked` is the run's.
    actors_sd: Shutdown,
    learner_sd: Shutdown,
    replay_sd: Shutdown,
    asked: Shutdown,
    out: PathBuf,
    /// The learner's checkpoint file (learner.ckpt, ppo.ckpt).
    checkpoint: &'static str,
    start: Instant,
}

impl Cluster {
    /// Starts a replay, a learner and `args.actors` actors on loopback ports, for `plan`;
    /// `asked` (the run's Ctrl-C) cuts a turn short. Call inside a Tokio runtime.
    pub async fn start(
        args: &ClusterArgs,
        config: &Config,
        plan: &Plan,
        tasks: Arc<TaskPool>,
        asked: Shutdown,
    ) -> Result<Self> {
        if args.actors == 0 {
            bail!("--actors must be at least 1");
        }
        let (actors_sd, learner_sd, replay_sd) = (Shutdown::new(), Shutdown::new(), Shutdown::new());
        let core = ReplayCore::start(escape_config::replay_options(
            config,
            Some(args.out.join("replay.ckpt")),
            args.seed,
        )?)?;
        let replay_listener = TcpListener::bind("127.0.0.1:0").await?;
        let replay_addr = replay_listener.local_addr()?.to_string();
        let learner_listener = TcpListener::bind("127.0.0.1:0").await?;
        let learner_addr = learner_listener.local_addr()?.to_string();
        let replay =
            tokio::spawn(escape_replay::serve(Arc::clone(&core), replay_listener, replay_sd.clone()));
        let lstats = Arc::new(LearnerStats::default());
        let learner = tokio::spawn(crate::service::run(
            LearnerArgs {
                replay: replay_addr.clone(),
                listen: learner_addr.clone(),
                metrics: None,
                out: args.out.clone(),
                method: plan.method,
                max_updates: args.max_updates,
                seed: args.seed,
            },
            crate::service::Sections::of(config),
            plan.clone(),
            learner_listener,
            learner_sd.clone(),
            Arc::clone(&lstats),
        ));
        // The periodic evaluation follows the learner's published weights, as an actor does.
        let (live_tx, live) = tokio::sync::watch::channel(None);
        if args.follow_weights {
            let (url, stop) = (escape_proto::service::endpoint_url(&learner_addr), actors_sd.clone());
            tokio::spawn(async move {
                if let Some(why) =
                    escape_proto::service::follow_weights(&url, (0, 0), &live_tx, &stop, |_| {}).await
                {
                    tracing::warn!("periodic evaluation: {why}");
                }
            });
        }
        let (mut actors, mut astats) = (Vec::new(), Vec::new());
        for id in 0..args.actors {
            let stats = Arc::new(ActorStats::default());
            astats.push(Arc::clone(&stats));
            actors.push(tokio::spawn(escape_actor::remote::run(
                ActorArgs {
                    replay: replay_addr.clone(),
                    learner: learner_addr.clone(),
                    id: id as u32,
                    method: plan.method,
                    categories: args.categories.clone(),
                    envs: Some(args.envs),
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
        Ok(Self {
            core,
            replay,
            learner,
            actors,
            astats,
            lstats,
            live,
            actors_sd,
            learner_sd,
            replay_sd,
            asked,
            out: args.out.clone(),
            checkpoint: if plan.method.on_policy() {
                <crate::ppo::PpoLearner as crate::Learner>::CHECKPOINT
            } else {
                <crate::SacLearner as crate::Learner>::CHECKPOINT
            },
            start: Instant::now(),
        })
    }

    /// The learner's counters.
    pub fn learner_stats(&self) -> &Arc<LearnerStats> {
        &self.lstats
    }

    /// Each actor's counters.
    pub fn actor_stats(&self) -> &[Arc<ActorStats>] {
        &self.astats
    }

    /// The replay's table and counters.
    pub fn replay(&self) -> &Arc<ReplayCore> {
        &self.core
    }

    /// Whether a part has stopped on its own (the learner at `max_updates`, or a failure).
    pub fn part_stopped(&self) -> bool {
        self.learner.is_finished() || self.replay.is_finished() || self.actors.iter().any(|t| t.is_finished())
    }

    fn env_steps(&self) -> u64 {
        self.astats.iter().map(|s| s.env_steps.load(Ordering::Relaxed)).sum()
    }

    /// Stops the parts in order, each on its own signal: the actors first (their held
    /// batches are acknowledged by the still-running replay), then the learner (its final
    /// checkpoint), then the replay (its final checkpoint holds everything acknowledged).
    pub async fn stop(self) -> Result<()> {
        eprintln!(
            "escape train: stopping the actors, then the learner, then the replay (checkpoints are written as each stops)"
        );
        self.core.admit_all();
        self.actors_sd.trigger();
        let mut failed = Vec::new();
        for (i, t) in self.actors.into_iter().enumerate() {
            if let Err(e) = t.await? {
                failed.push(format!("actor {i}: {e:#}"));
            }
        }
        let (sent, acked): (u64, u64) = self
            .astats
            .iter()
            .map(|s| (s.sent.load(Ordering::Relaxed), s.acked.load(Ordering::Relaxed)))
            .fold((0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
        eprintln!("escape train: actors stopped ({acked} of {sent} transitions sent acknowledged)");
        self.learner_sd.trigger();
        if let Err(e) = self.learner.await? {
            failed.push(format!("learner: {e:#}"));
        }
        self.replay_sd.trigger();
        if let Err(e) = self.replay.await? {
            failed.push(format!("replay: {e:#}"));
        }
        if !failed.is_empty() {
            bail!("{}", failed.join("; "));
        }
        let steps: u64 = self.astats.iter().map(|s| s.env_steps.load(Ordering::Relaxed)).sum();
        eprintln!(
            "done: {steps} env steps, {} updates in {:.0} s; checkpoint {} (resume: run the same command again)",
            self.lstats.updates.load(Ordering::Relaxed),
            self.start.elapsed().as_secs_f64(),
            self.out.join(self.checkpoint).display()
        );
        Ok(())
    }
}

impl Run for Cluster {
    fn at(&self) -> At {
        At { env_steps: self.env_steps(), updates: self.lstats.updates.load(Ordering::Relaxed) }
    }

    /// Five seconds of the parts training (less on a stop).
    fn turn(&mut self, _trained_s: f64) -> Result<Turn> {
        let until = Instant::now() + Duration::from_secs(5);
        while Instant::now() < until && !self.asked.is_triggered() {
            std::thread::sleep(Duration::from_millis(50));
        }
        if self.part_stopped() {
            eprintln!("escape train: a part stopped on its own; stopping the others");
            return Ok(Turn::Done(Stop::PartStopped));
        }
        Ok(Turn::Go)
    }

    fn progress(&mut self, elapsed_s: f64, trained_s: f64) -> (String, Row) {
        let (astats, lstats) = (&self.astats, &self.lstats);
        let steps = self.env_steps();
        let episodes: u64 = astats.iter().map(|s| s.episodes.load(Ordering::Relaxed)).sum();
        let guided: u64 = astats.iter().map(|s| s.guided_steps.load(Ordering::Relaxed)).sum();
        let (mut n, mut succ) = (0usize, 0.0);
        for s in astats {
            let (k, r) = s.success_rate();
            n += k;
            succ += r * k as f64;
        }
        let success = if n > 0 { succ / n as f64 } else { 0.0 };
        let updates = lstats.updates.load(Ordering::Relaxed);
        let resumed_from = lstats.resumed_from.load(Ordering::Relaxed);
        let version = lstats.version.load(Ordering::Relaxed);
        let (st, staleness) = *lstats.last.lock().unwrap_or_else(|p| p.into_inner());
        let ppo = *lstats.ppo.lock().unwrap_or_else(|p| p.into_inner());
        let info = self.core.info();
        let actor_version =
            astats.iter().map(|s| s.weights_version.load(Ordering::Relaxed)).min().unwrap_or(0);
        let e = elapsed_s.max(1e-9);
        let line = format!(
            "env steps {steps:>8} ({:.0}/s)  updates {updates:>6} ({:.1}/s)  weights v{version} (actors v{actor_version}, staleness {staleness:.0})  replay {}  episodes {episodes}  success(last {n}) {success:.2}  {}  guided {:.2}  rate limiter: inserts held {:.0}%, samples held {:.0}%",
            steps as f64 / e,
            (updates - resumed_from) as f64 / e,
            info.size,
            match ppo {
                Some(p) => format!(
                    "KL {:.4}  clipped {:.2}  expl. var {:.2}  dropped for lag {}",
                    p.ppo.stats.approx_kl,
                    p.ppo.stats.clip_fraction,
                    p.ppo.stats.explained_variance,
                    lstats.stale_dropped.load(Ordering::Relaxed)
                ),
                None => format!("alpha {:.3}", st.alpha),
            },
            guided as f64 / steps.max(1) as f64,
            // The share of the time the replay's rate limiter held an insert back (the
            // actors wait for the learner: learner-bound when near 100%), and held the
            // learner's sample back (it waits for the actors: actor-bound).
            100.0 * info.insert_blocked_seconds / e,
            100.0 * info.sample_blocked_seconds / e,
        );
        let row = Row {
            seconds: trained_s,
            env_steps: steps,
            updates,
            episodes,
            success_recent: success,
            entropy: st.entropy,
            alpha: ppo.is_none().then_some(st.alpha),
            critic_loss: ppo.is_none().then_some(st.critic_loss),
            policy_loss: ppo.map(|p| p.ppo.stats.policy_loss),
            value_loss: ppo.map(|p| p.ppo.stats.value_loss),
            approx_kl: ppo.map(|p| p.ppo.stats.approx_kl),
            clip_fraction: ppo.map(|p| p.ppo.stats.clip_fraction),
            explained_variance: ppo.map(|p| p.ppo.stats.explained_variance),
            guided_fraction: Some(guided as f64 / steps.max(1) as f64),
            staleness: Some(staleness),
            replay_size: Some(info.size),
            episode_return: {
                let r: Vec<f64> = astats.iter().filter_map(|s| s.mean_return()).collect();
                (!r.is_empty()).then(|| r.iter().sum::<f64>() / r.len() as f64)
            },
        };
        (line, row)
    }

    /// The learner's published weights, as its actors get them: at most
    /// `learner.publish_every` updates behind the counters the row is stamped with.
    fn live_weights(&self) -> Result<Option<Vec<u8>>> {
        Ok(self.live.borrow().as_ref().map(|w| w.data.to_vec()))
    }

    fn trains_while_evaluated(&self) -> bool {
        true
    }
}
