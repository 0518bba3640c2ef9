//! The distributed actor (`escape actor`): several environments on the training set, stepped together with one
//! batched inference of the newest weights, with hybrid A* guidance on a schedule; the
//! transitions stream to the replay, each tagged with the weights version that chose it.
//! The actor follows new weights as the learner publishes them, and when the replay or
//! the learner is away it retries with backoff and carries on: unacknowledged batches are
//! sent again after a reconnect.

use crate::{Actor, Adder, EnvPool, Outcomes, Stepped, TaskPool, WeightsSource, training_tasks_cached};
use anyhow::{Context, Result, bail};
use escape_config::{Config, Plan};
use escape_policy::inference::Policy;
use escape_proto::service::{Backoff, FollowEvent, MAX_MESSAGE_BYTES, Shutdown, endpoint_url};
use escape_proto::v1::replay_client::ReplayClient;
use escape_proto::v1::{InsertRequest, Transition, Weights};
use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, watch};
use tokio_stream::StreamExt;

#[derive(Debug, Clone)]
#[cfg_attr(feature = "cli", derive(clap::Args))]
pub struct ActorArgs {
    /// Address of the replay server.
    #[cfg_attr(feature = "cli", arg(long, default_value = "127.0.0.1:50051"))]
    pub replay: String,
    /// Address of the learner (weights).
    #[cfg_attr(feature = "cli", arg(long, default_value = "127.0.0.1:50052"))]
    pub learner: String,
    /// This actor's id: its seeds derive from --seed and the id, and it tags its transitions.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 0))]
    pub id: u32,
    /// Method: ours, sac-am, sac-hy, sac (must match the learner's).
    #[cfg_attr(feature = "cli", arg(long, default_value = "ours"))]
    pub method: escape_policy::Method,
    /// Train on these categories of the training set (comma-separated).
    #[cfg_attr(
        feature = "cli",
        arg(long, value_delimiter = ',', default_value = "simple,N,N+C,N+C+S,N+C+S+L")
    )]
    pub categories: Vec<String>,
    /// Environments (overrides actor.envs).
    #[cfg_attr(feature = "cli", arg(long))]
    pub envs: Option<usize>,
    /// Serve Prometheus metrics on this address (GET /metrics).
    #[cfg_attr(feature = "cli", arg(long))]
    pub metrics: Option<String>,
    /// Stop after this many environment steps (0 = run until SIGINT/SIGTERM).
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 0))]
    pub max_steps: u64,
    /// Seed of the run.
    #[cfg_attr(feature = "cli", arg(long, default_value_t = 1))]
    pub seed: u64,
    /// Keep the training scenes in this folder (`scenes-<key>.json`, the key a hash of what
    /// they depend on) and read them back on the next start instead of making them again
    /// (about a minute for the default set). Replicas may share it.
    #[cfg_attr(feature = "cli", arg(long, value_name = "DIR"))]
    pub scene_cache: Option<std::path::PathBuf>,
}

/// The actor's live counters.
#[derive(Default)]
pub struct ActorStats {
    pub env_steps: AtomicU64,
    pub episodes: AtomicU64,
    pub guided_steps: AtomicU64,
    pub weights_version: AtomicU64,
    pub weights_updates: AtomicU64,
    pub sent: AtomicU64,
    pub acked: AtomicU64,
    pub rejected: AtomicU64,
    pub reconnects: AtomicU64,
    /// Weights versions refused (another network config): the actor then stops.
    pub weights_refused: AtomicU64,
    /// Weights versions not taken (older than those held, or not loadable: corrupt, or
    /// not finite): the actor goes on with those it holds.
    pub weights_rejected: AtomicU64,
    /// Why this actor refuses the learner's weights, once it does (it then stops).
    pub refusal: Mutex<Option<String>>,
    pub recent: Mutex<Outcomes>,
}

impl ActorStats {
    /// Records that this actor cannot use the learner's weights (logged, counted).
    fn refuse(&self, why: String) {
        tracing::error!("{why}");
        self.weights_refused.fetch_add(1, Ordering::Relaxed);
        *self.refusal.lock().unwrap_or_else(|p| p.into_inner()) = Some(why);
    }
    pub fn refusal(&self) -> Option<String> {
        self.refusal.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }
    pub fn success_rate(&self) -> (usize, f64) {
        let r = self.recent.lock().unwrap_or_else(|p| p.into_inner());
        (r.len(), r.success_rate())
    }
    /// The mean return of the last episodes (None: none yet).
    pub fn mean_return(&self) -> Option<f64> {
        self.recent.lock().unwrap_or_else(|p| p.into_inner()).mean_return()
    }
    pub fn counters(&self) -> Vec<(String, f64)> {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed) as f64;
        let (n, rate) = self.success_rate();
        vec![
            ("env_steps".into(), g(&self.env_steps)),
            ("episodes".into(), g(&self.episodes)),
            ("guided_steps".into(), g(&self.guided_steps)),
            ("weights_version".into(), g(&self.weights_version)),
            ("weights_updates".into(), g(&self.weights_updates)),
            ("transitions_sent".into(), g(&self.sent)),
            ("transitions_acked".into(), g(&self.acked)),
            ("transitions_rejected".into(), g(&self.rejected)),
            ("reconnects".into(), g(&self.reconnects)),
            ("weights_refused".into(), g(&self.weights_refused)),
            ("weights_rejected".into(), g(&self.weights_rejected)),
            ("recent_episodes".into(), n as f64),
            ("recent_success_rate".into(), rate),
        ]
    }
}

/// A stable id in 0..2^31 from the host name (FNV-1a), for `escape actor --id-from-host`:
/// replicas of one container spec draw different seeds.
pub fn host_id() -> Result<u32> {
    let name = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| std::env::var("HOSTNAME"))
        .context("--id-from-host: the host name is unknown (no /proc/sys/kernel/hostname or $HOSTNAME)")?;
    let h = name.trim().bytes().fold(0x811c_9dc5u32, |h, b| (h ^ b as u32).wrapping_mul(0x0100_0193));
    Ok(h & 0x7fff_ffff)
}

/// Follows the learner's weights into `tx` (escape_proto's follower, counting updates and
/// reconnects). Asks for the network of config hash `hash`; a learner that trains another
/// one says so (FAILED_PRECONDITION), and the follower records the refusal and ends
/// (dropping `tx`).
async fn follow_weights(
    url: String,
    tx: watch::Sender<Option<Arc<Weights>>>,
    (hash, id): (u64, u32),
    stats: Arc<ActorStats>,
    shutdown: Shutdown,
) {
    let count = |e: FollowEvent| {
        let c = if e == FollowEvent::Weights { &stats.weights_updates } else { &stats.reconnects };
        c.fetch_add(1, Ordering::Relaxed);
    };
    if let Some(why) = escape_proto::service::follow_weights(&url, (hash, id), &tx, &shutdown, count).await {
        stats.refuse(format!("actor {id}: {why}"));
    }
}

/// Streams batches from `rx` to the replay, keeping each until it is acknowledged and
/// sending the unacknowledged ones again after a reconnect. Returns when `rx` closes and
/// everything is acknowledged, or on shutdown (after a short flush).
async fn send_transitions(
    url: String,
    mut rx: mpsc::Receiver<InsertRequest>,
    max_unacked: usize,
    stats: Arc<ActorStats>,
    shutdown: Shutdown,
) {
    let mut unacked: VecDeque<InsertRequest> = VecDeque::new();
    let mut backoff = Backoff::default();
    let mut warned = Instant::now() - Duration::from_secs(60);
    let mut input_open = true;
    let mut flush_deadline: Option<tokio::time::Instant> = None;
    loop {
        if !input_open && unacked.is_empty() {
            return;
        }
        if shutdown.is_triggered() && flush_deadline.is_none() {
            flush_deadline = Some(tokio::time::Instant::now() + Duration::from_secs(5));
        }
        if flush_deadline.is_some_and(|d| tokio::time::Instant::now() >= d) {
            if !unacked.is_empty() {
                tracing::warn!("shutting down with {} unacknowledged insert batches", unacked.len());
            }
            return;
        }
        let connect = async {
            let ch = escape_proto::service::endpoint(&url)?
                .connect_timeout(Duration::from_secs(2))
                .connect()
                .await?;
            Ok::<_, tonic::transport::Error>(
                ReplayClient::new(escape_proto::service::authed(ch))
                    .max_encoding_message_size(MAX_MESSAGE_BYTES),
            )
        };
        let mut client = match connect.await {
            Ok(c) => c,
            Err(e) => {
                if warned.elapsed() > Duration::from_secs(10) {
                    tracing::warn!(
                        "replay {url} unreachable ({e}); retrying, {} batches held",
                        unacked.len()
                    );
                    warned = Instant::now();
                }
                // Keep taking batches while away, up to the limit (then the environments wait).
                let delay = tokio::time::sleep(backoff.next_delay());
                tokio::pin!(delay);
                loop {
                    tokio::select! {
                        _ = &mut delay => break,
                        m = rx.recv(), if input_open && unacked.len() < max_unacked => match m {
                            Some(b) => unacked.push_back(b),
                            None => input_open = false,
                        },
                    }
                }
                continue;
            }
        };
        let (out_tx, out_rx) = mpsc::channel::<InsertRequest>(max_unacked + 1);
        for b in &unacked {
            let _ = out_tx.try_send(b.clone());
        }
        let mut acks = match client.insert(tokio_stream::wrappers::ReceiverStream::new(out_rx)).await {
            Ok(r) => r.into_inner(),
            Err(e) if e.code() == tonic::Code::Unauthenticated => {
                stats.refuse(format!("the replay {url} refuses this actor: {}", e.message()));
                return;
            }
            Err(e) => {
                tracing::warn!("replay {url} refused the insert stream: {}", e.message());
                tokio::time::sleep(backoff.next_delay()).await;
                continue;
            }
        };
        backoff.reset();
        // After a lost connection, the first acknowledgement on the new one is logged: how
        // long a replay restart held this actor up.
        let mut reconnected = (stats.reconnects.load(Ordering::Relaxed) > 0).then(Instant::now);
        if !unacked.is_empty() {
            tracing::info!("connected to replay {url}; sending {} held batches again", unacked.len());
        }
        loop {
            if !input_open && unacked.is_empty() {
                return;
            }
            if flush_deadline.is_some_and(|d| tokio::time::Instant::now() >= d) {
                break;
            }
            tokio::select! {
                m = rx.recv(), if input_open && unacked.len() < max_unacked && flush_deadline.is_none() => match m {
                    Some(b) => {
                        stats.sent.fetch_add(b.transitions.len() as u64, Ordering::Relaxed);
                        unacked.push_back(b.clone());
                        if out_tx.send(b).await.is_err() {
                            break;
                        }
                    }
                    None => input_open = false,
                },
                a = acks.next() => match a {
                    Some(Ok(ack)) => {
                        if let Some(t) = reconnected.take() {
                            tracing::info!(
                                "replay {url} acknowledged again, {:.2} s after reconnecting",
                                t.elapsed().as_secs_f64()
                            );
                        }
                        while unacked.front().is_some_and(|b| b.seq <= ack.seq) {
                            unacked.pop_front();
                        }
                        stats.acked.fetch_add(ack.accepted as u64, Ordering::Relaxed);
                        if !ack.rejected.is_empty() {
                            stats.rejected.fetch_add(ack.rejected.len() as u64, Ordering::Relaxed);
                            tracing::error!(
                                "replay rejected {} transitions of batch {}: {}: {}",
                                ack.rejected.len(), ack.seq, ack.rejected[0].field, ack.rejected[0].reason
                            );
                        }
                    }
                    Some(Err(e)) if matches!(
                        e.code(),
                        tonic::Code::FailedPrecondition | tonic::Code::InvalidArgument | tonic::Code::Unauthenticated
                    ) => {
                        // Sending the same again cannot help (another observation layout, a
                        // request the replay cannot take): this actor stops, saying why.
                        stats.refuse(format!("the replay {url} refuses this actor's transitions: {}", e.message()));
                        return;
                    }
                    Some(Err(e)) => {
                        tracing::warn!("insert stream to {url}: {}; reconnecting", e.message());
                        break;
                    }
                    None => {
                        tracing::warn!("insert stream to {url} ended; reconnecting");
                        break;
                    }
                },
                _ = tokio::time::sleep(Duration::from_millis(200)), if flush_deadline.is_some() => {}
                _ = shutdown.wait(), if flush_deadline.is_none() => {
                    flush_deadline = Some(tokio::time::Instant::now() + Duration::from_secs(5));
                    input_open = false;
                }
            }
        }
        stats.reconnects.fetch_add(1, Ordering::Relaxed);
        tokio::time::sleep(backoff.next_delay()).await;
    }
}

/// The remote weights source: the newest weights the follower task received from the
/// learner (`WatchWeights`), loaded once per version. Never back to older weights, never to
/// weights that do not load (a checksum, or a NaN from a diverged learner): the ones held
/// stay, and the refusal is logged and counted.
struct Follower {
    wrx: watch::Receiver<Option<Arc<Weights>>>,
    policy: escape_policy::PolicyConfig,
    shape: escape_policy::ObservationShape,
    id: u32,
    stats: Arc<ActorStats>,
    net: Option<Policy>,
    version: u64,
    refused: u64,
}

impl Follower {
    /// Refuses (in the stats) weights of another network, from a learner that does not
    /// check the hash itself (an older one).
    fn check_hash(&mut self, hash: u64) {
        if let Some(w) = self.wrx.borrow_and_update().clone()
            && w.version != self.version
            && w.config_hash != hash
        {
            self.stats.refuse(format!(
                "actor {}: the learner's weights have config hash {:016x}, this actor's config gives {hash:016x}: \
                 start both with the same config and --method",
                self.id, w.config_hash
            ));
        }
    }

    /// Loads the newest weights received, if they are new and usable.
    fn take_newest(&mut self) {
        let Some(w) = self.wrx.borrow_and_update().clone() else { return };
        if w.version == self.version || w.version == self.refused {
            return;
        }
        let loaded = if self.version != u64::MAX && w.version < self.version {
            Err(format!("it is older than version {}, held", self.version))
        } else {
            Policy::from_weights(&w.data, self.policy.clone(), self.shape).map_err(|e| format!("{e:#}"))
        };
        match loaded {
            Ok((p, v)) => {
                self.net = Some(p);
                self.version = v;
                self.stats.weights_version.store(v, Ordering::Relaxed);
            }
            Err(e) => {
                self.refused = w.version;
                self.stats.weights_rejected.fetch_add(1, Ordering::Relaxed);
                tracing::error!(
                    "actor {}: refusing the learner's weights version {}: {e}; {}",
                    self.id,
                    w.version,
                    if self.net.is_some() {
                        format!("still stepping with version {}", self.version)
                    } else {
                        "waiting for usable weights".into()
                    }
                );
            }
        }
    }
}

impl WeightsSource for Follower {
    fn with_policy(&mut self, act: &mut dyn FnMut(&Policy, u64) -> Result<()>) -> Result<bool> {
        self.take_newest();
        match &self.net {
            Some(p) => act(p, self.version).map(|()| true),
            None => Ok(false),
        }
    }
}

/// The gRPC adder: transitions gathered into insert requests of `send_batch` and handed to
/// the insert stream ([`send_transitions`]: held until acknowledged, resent after a
/// reconnect). `add` waits while the stream holds `max_unacked` requests (the replay's rate
/// limiter, or the replay away): that is the actor's backpressure.
pub struct GrpcAdder {
    tx: mpsc::Sender<InsertRequest>,
    pending: Vec<Transition>,
    send_batch: usize,
    seq: u64,
    actor_id: u32,
}

impl GrpcAdder {
    fn new(tx: mpsc::Sender<InsertRequest>, send_batch: usize, actor_id: u32) -> Self {
        Self { tx, pending: Vec::with_capacity(send_batch), send_batch, seq: 0, actor_id }
    }

    fn send(&mut self, transitions: Vec<Transition>, refusing: String) -> Result<()> {
        self.seq += 1;
        let b = InsertRequest { seq: self.seq, transitions, actor_id: self.actor_id, refusing };
        self.tx.blocking_send(b).map_err(|_| anyhow::anyhow!("the insert stream has ended"))
    }

    /// Hands over what is held, then tells the replay why this actor stops (its status
    /// shows the actor as refusing).
    fn refuse(&mut self, why: &str) {
        let _ = self.flush();
        let _ = self.send(Vec::new(), why.to_string());
    }
}

impl Adder for GrpcAdder {
    fn add(&mut self, s: &Stepped, version: u64) -> Result<()> {
        self.pending.push(crate::transition(s, version));
        if self.pending.len() >= self.send_batch {
            let t = std::mem::replace(&mut self.pending, Vec::with_capacity(self.send_batch));
            self.send(t, String::new())?;
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<()> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let t = std::mem::take(&mut self.pending);
        self.send(t, String::new())
    }
}

/// `escape actor`: one actor until SIGINT, SIGTERM or `--max-steps` ([`run`] on a runtime
/// of its own), with gRPC health and status on `listen` when given and metrics on
/// `args.metrics`; logs to stderr. `id_from_host` takes the id from the host name.
pub fn run_service(
    args: &ActorArgs,
    listen: Option<&str>,
    id_from_host: bool,
    config: &Config,
) -> Result<()> {
    use escape_proto::service;
    service::init_logs();
    let mut args = args.clone();
    if id_from_host {
        args.id = host_id()?;
        tracing::info!("actor id {} from the host name", args.id);
    }
    let rt = service::runtime()?;
    let r = rt.block_on(async {
        let shutdown = Shutdown::new();
        shutdown.on_signals();
        let stats = Arc::new(ActorStats::default());
        let counters = service::counter_fn(&stats, ActorStats::counters);
        service::metrics_flag(args.metrics.as_deref(), "actor", counters.clone(), shutdown.clone()).await?;
        if let Some(l) = listen {
            let listener = service::bind(l, "escape actor").await?;
            service::spawn_health_status(listener, "actor", counters, shutdown.clone()).await;
        }
        let plan = Plan::of(config, args.method)?;
        run(args, config.clone(), plan, None, shutdown, stats).await
    });
    // An actor that stops early (refused weights) does not wait for its scenes to be made.
    rt.shutdown_timeout(std::time::Duration::from_secs(1));
    r
}

/// Runs one actor of `plan` (derived from `config` and `args.method` by the caller, once)
/// until `shutdown` or `--max-steps`.
pub async fn run(
    args: ActorArgs,
    config: Config,
    plan: Plan,
    tasks: Option<Arc<TaskPool>>,
    shutdown: Shutdown,
    stats: Arc<ActorStats>,
) -> Result<()> {
    if plan.method != args.method {
        bail!("the actor's plan is for method {}, its --method is {}", plan.method, args.method);
    }
    let Plan { policy, shape, hash, .. } = plan;
    let guide_on = args.method.guided();
    let (wtx, mut wrx) = watch::channel::<Option<Arc<Weights>>>(None);
    let (btx, brx) = mpsc::channel::<InsertRequest>(4);
    let follower = tokio::spawn(follow_weights(
        endpoint_url(&args.learner),
        wtx,
        (hash, args.id),
        Arc::clone(&stats),
        shutdown.clone(),
    ));
    let sender = tokio::spawn(send_transitions(
        endpoint_url(&args.replay),
        brx,
        config.actor.max_unacked,
        Arc::clone(&stats),
        shutdown.clone(),
    ));
    // The training scenes are made while the first weights come (a learner that trains
    // another network is heard of at once, not after the scenes).
    let tasks = match tasks {
        Some(t) => tokio::task::spawn_blocking(move || Ok(t)),
        None => {
            let (config, args) = (config.clone(), args.clone());
            tokio::task::spawn_blocking(move || {
                let t = Instant::now();
                let (tasks, cached) =
                    training_tasks_cached(&config, &args.categories, 1, args.scene_cache.as_deref())?;
                let tasks = Arc::new(tasks);
                tracing::info!(
                    "actor {}: {} training scenarios ({}) {} in {:.1} s",
                    args.id,
                    tasks.len(),
                    tasks.describe(),
                    if cached { "read from the scene cache" } else { "made" },
                    t.elapsed().as_secs_f64()
                );
                Ok::<_, anyhow::Error>(tasks)
            })
        }
    };
    // Wait for the first weights.
    let first = async { wrx.wait_for(|w| w.is_some()).await.is_ok() };
    tokio::select! {
        ok = first => if !ok {
            let why = stats.refusal().unwrap_or_else(|| "the weights follower ended".into());
            // Tell the replay too (its status shows the actor as refusing), then stop.
            let refusal = InsertRequest { seq: 1, actor_id: args.id, refusing: why.clone(), ..Default::default() };
            let _ = btx.send(refusal).await;
            drop(btx);
            let _ = tokio::time::timeout(Duration::from_secs(5), sender).await;
            bail!("{why}");
        },
        _ = shutdown.wait() => {
            let _ = follower.await;
            drop(btx);
            let _ = sender.await;
            return Ok(());
        }
    }
    let tasks = tasks.await??;
    let envs = args.envs.unwrap_or(config.actor.envs).max(1);
    let seed = args.seed.wrapping_mul(1_000_003).wrapping_add(args.id as u64 * 7919);
    let thread = {
        let (stats, shutdown, config, args) =
            (Arc::clone(&stats), shutdown.clone(), config.clone(), args.clone());
        std::thread::Builder::new().name(format!("actor-{}", args.id)).spawn(move || -> Result<()> {
            let pool = EnvPool::new(&config, &policy, envs, seed)?;
            let mut actor = Actor::new(pool, seed, guide_on, config.actor.clone());
            let mut follower = Follower {
                wrx,
                policy: policy.clone(),
                shape,
                id: args.id,
                stats: Arc::clone(&stats),
                net: None,
                version: u64::MAX,
                refused: u64::MAX,
            };
            let mut adder = GrpcAdder::new(btx, config.actor.send_batch, args.id);
            let mut steps = 0u64;
            while !shutdown.is_triggered() {
                follower.check_hash(hash);
                if let Some(why) = stats.refusal() {
                    // What was stepped with the old weights goes in, then the replay hears why.
                    adder.refuse(&why);
                    bail!("{why}");
                }
                let stepped = match actor.step(&mut follower, &mut |rng| tasks.pick(rng).clone(), &mut adder)
                {
                    Ok(Some(s)) => s,
                    Ok(None) => {
                        std::thread::sleep(Duration::from_millis(100));
                        continue;
                    }
                    // The insert stream has ended (shutdown): what is held is flushed below.
                    Err(_) if adder.tx.is_closed() => break,
                    Err(e) => return Err(e),
                };
                for st in &stepped {
                    steps += 1;
                    stats.env_steps.fetch_add(1, Ordering::Relaxed);
                    stats.guided_steps.fetch_add(st.guided as u64, Ordering::Relaxed);
                    if let Some(o) = st.outcome {
                        stats.episodes.fetch_add(1, Ordering::Relaxed);
                        stats.recent.lock().unwrap_or_else(|p| p.into_inner()).record(
                            st.category,
                            o,
                            st.episode_return,
                        );
                    }
                }
                if args.max_steps > 0 && steps >= args.max_steps {
                    tracing::info!("actor {}: reached --max-steps {}", args.id, args.max_steps);
                    break;
                }
            }
            // Waits while the replay holds the actor back (rate limiter, or away).
            let _ = adder.flush();
            if let Some(why) = stats.refusal() {
                bail!("{why}");
            }
            Ok(())
        })?
    };
    let r = tokio::task::spawn_blocking(move || thread.join()).await?;
    if let Ok(Err(e)) = &r {
        // Say so at once and stop (the sender flushes, the follower ends), rather than
        // keep answering health checks with nothing stepping.
        tracing::error!("actor {}: {e:#}; stopping", args.id);
        shutdown.trigger();
    }
    // The environment thread is done: the sender flushes what is left.
    let _ = sender.await;
    if args.max_steps > 0 {
        // --max-steps ends this actor alone.
        shutdown.trigger();
    }
    let _ = follower.await;
    match r {
        Ok(r) => r,
        Err(_) => bail!("actor thread panicked"),
    }
}
