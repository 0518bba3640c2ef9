//! The service subcommands (`escape replay | learner | actor | status`) and the one-machine
//! cluster that `escape train` starts: a replay, a learner and N actors over loopback gRPC
//! in one process, with a progress line and periodic evaluation.

use crate::actor::{ActorArgs, ActorStats};
use crate::config::Config;
use crate::learner::{LearnerArgs, LearnerStats};
use anyhow::{Context, Result, bail};
use escape_proto::service::{CounterFn, Shutdown, StatusSvc, endpoint_url, parse_listen};
use escape_replay::table::Layout;
use escape_replay::{ReplayCore, ReplayOptions};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};
use tokio::net::TcpListener;

#[derive(clap::Args, Debug, Clone)]
pub struct ReplayArgs {
    /// Where to serve (host:port, or a port on 127.0.0.1).
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub listen: String,
    /// Serve Prometheus metrics on this address (GET /metrics).
    #[arg(long)]
    pub metrics: Option<String>,
    /// Checkpoint file: restored on start if it exists, written every
    /// replay.checkpoint_every_s and on shutdown. "none" for no checkpoints.
    #[arg(long, default_value = "runs/default/replay.ckpt")]
    pub checkpoint: String,
    /// Seed of the sampling.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

#[derive(clap::Args, Debug, Clone)]
pub struct StatusArgs {
    /// Address of any escape service (replay, learner, actor with --listen, serve).
    #[arg(default_value = "127.0.0.1:50051")]
    pub addr: String,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args, Debug)]
pub struct HealthArgs {
    /// Address of the service (host:port).
    #[arg(default_value = "127.0.0.1:50051")]
    pub addr: String,
    /// The service name to ask about ("" = the server as a whole).
    #[arg(long, default_value = "")]
    pub service: String,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 3.0)]
    pub timeout: f64,
}

/// `escape health ADDR`: the grpc.health.v1 Check of one service.
pub fn health(args: &HealthArgs) -> Result<ExitCode> {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};
    let timeout = Duration::from_secs_f64(args.timeout.clamp(0.1, 600.0));
    let url = escape_proto::service::endpoint_url(&args.addr);
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let answer = rt.block_on(async {
        let ch = escape_proto::service::endpoint(&url)
            .map_err(|e| anyhow::anyhow!("{}: {e}", args.addr))?
            .connect_timeout(timeout)
            .timeout(timeout)
            .connect()
            .await
            .with_context(|| format!("{}: not reachable", args.addr))?;
        let r = HealthClient::new(ch)
            .check(HealthCheckRequest { service: args.service.clone() })
            .await
            .with_context(|| format!("{}: health check", args.addr))?;
        Ok::<_, anyhow::Error>(r.into_inner().status)
    });
    match answer {
        Ok(s) if s == ServingStatus::Serving as i32 => {
            println!("{}: SERVING", args.addr);
            Ok(ExitCode::SUCCESS)
        }
        Ok(s) => {
            let name =
                ServingStatus::try_from(s).map_or_else(|_| format!("status {s}"), |x| x.as_str_name().into());
            println!("{}: {name}", args.addr);
            Ok(ExitCode::FAILURE)
        }
        Err(e) => {
            println!("{e:#}");
            Ok(ExitCode::FAILURE)
        }
    }
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(escape_proto::service::runtime()?)
}

async fn bind(addr: &str, what: &str) -> Result<TcpListener> {
    let a = parse_listen(addr).map_err(|e| anyhow::anyhow!("--listen: {e}"))?;
    TcpListener::bind(a).await.with_context(|| format!("{what}: binding {a}"))
}

pub fn replay_options(config: &Config, checkpoint: Option<PathBuf>, seed: u64) -> Result<ReplayOptions> {
    let shape = crate::learner::shape_of(config);
    let r = &config.replay;
    Ok(ReplayOptions {
        layout: Layout { beams: shape.beams, actions: shape.actions },
        capacity: r.capacity,
        min_size: r.min_size,
        samples_per_insert: r.samples_per_insert,
        error_buffer: r.error_buffer,
        batch: config.policy.batch as u64,
        prioritized: r.prioritized,
        priority_exponent: r.priority_exponent,
        checkpoint,
        checkpoint_every: Duration::from_secs(r.checkpoint_every_s.max(1)),
        seed,
        max_insert_batch: r.max_insert_batch,
        wal: r.wal,
    })
}

fn counter_fn<T: Send + Sync + 'static>(x: &Arc<T>, f: fn(&T) -> Vec<(String, f64)>) -> CounterFn {
    let x = Arc::clone(x);
    Arc::new(move || f(&x))
}

pub fn replay(args: &ReplayArgs, config: &Config) -> Result<ExitCode> {
    escape_proto::service::init_logs();
    let checkpoint = (args.checkpoint != "none").then(|| PathBuf::from(&args.checkpoint));
    let options = replay_options(config, checkpoint, args.seed)?;
    runtime()?.block_on(async {
        let core = ReplayCore::start(options)?;
        let listener = bind(&args.listen, "escape replay").await?;
        let shutdown = Shutdown::new();
        shutdown.on_signals();
        if let Some(m) = &args.metrics {
            let a = parse_listen(m).map_err(anyhow::Error::msg)?;
            escape_proto::service::spawn_metrics(
                Some(a),
                "replay",
                counter_fn(&core, ReplayCore::counters),
                shutdown.clone(),
            )
            .await?;
        }
        tracing::info!(
            "replay on {} (capacity {}, min_size {}, samples_per_insert {})",
            listener.local_addr()?,
            config.replay.capacity,
            config.replay.min_size,
            config.replay.samples_per_insert
        );
        escape_replay::serve(core, listener, shutdown).await?;
        Ok(ExitCode::SUCCESS)
    })
}

pub fn learner(args: &LearnerArgs, config: &Config) -> Result<ExitCode> {
    escape_proto::service::init_logs();
    runtime()?.block_on(async {
        let listener = bind(&args.listen, "escape learner").await?;
        let shutdown = Shutdown::new();
        shutdown.on_signals();
        crate::learner::run(
            args.clone(),
            config.clone(),
            listener,
            shutdown,
            Arc::new(LearnerStats::default()),
        )
        .await?;
        Ok(ExitCode::SUCCESS)
    })
}

#[derive(clap::Args, Debug, Clone)]
pub struct ActorCmd {
    #[command(flatten)]
    pub actor: ActorArgs,
    /// Serve gRPC health and status on this address (none by default).
    #[arg(long)]
    pub listen: Option<String>,
    /// Take the actor id from a hash of the host name instead of --id: replicas of one
    /// container spec (`docker compose up --scale actor=N`, a Deployment) then draw different
    /// seeds without being told apart by hand. The id is logged.
    #[arg(long, conflicts_with = "id")]
    pub id_from_host: bool,
}

/// A stable id in 0..2^31 from the host name (FNV-1a).
fn host_id() -> Result<u32> {
    let name = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| std::env::var("HOSTNAME"))
        .context("--id-from-host: the host name is unknown (no /proc/sys/kernel/hostname or $HOSTNAME)")?;
    let h = name.trim().bytes().fold(0x811c_9dc5u32, |h, b| (h ^ b as u32).wrapping_mul(0x0100_0193));
    Ok(h & 0x7fff_ffff)
}

pub fn actor(args: &ActorCmd, config: &Config) -> Result<ExitCode> {
    escape_proto::service::init_logs();
    let mut actor_args = args.actor.clone();
    if args.id_from_host {
        actor_args.id = host_id()?;
        tracing::info!("actor id {} from the host name", actor_args.id);
    }
    let rt = runtime()?;
    let r = rt.block_on(async {
        let shutdown = Shutdown::new();
        shutdown.on_signals();
        let stats = Arc::new(ActorStats::default());
        let counters = counter_fn(&stats, ActorStats::counters);
        if let Some(m) = &args.actor.metrics {
            let a = parse_listen(m).map_err(anyhow::Error::msg)?;
            escape_proto::service::spawn_metrics(Some(a), "actor", counters.clone(), shutdown.clone())
                .await?;
        }
        if let Some(l) = &args.listen {
            let listener = bind(l, "escape actor").await?;
            let (health, health_svc) = tonic_health::server::health_reporter();
            health.set_service_status("", tonic_health::ServingStatus::Serving).await;
            let s = shutdown.clone();
            tokio::spawn(
                escape_proto::service::server()
                    .add_service(health_svc)
                    .add_service(StatusSvc::server("actor", counters.clone()))
                    .serve_with_incoming_shutdown(escape_proto::service::incoming(listener), async move {
                        s.wait().await
                    }),
            );
        }
        crate::actor::run(actor_args, config.clone(), None, shutdown, stats).await?;
        Ok(ExitCode::SUCCESS)
    });
    // An actor that stops early (refused weights) does not wait for its scenes to be made.
    rt.shutdown_timeout(Duration::from_secs(1));
    r
}

/// `escape status ADDR`: the counters of any escape service.
pub fn status(args: &StatusArgs) -> Result<ExitCode> {
    runtime()?.block_on(async {
        let url = endpoint_url(&args.addr);
        let ch = escape_proto::service::endpoint(&url)?
            .connect_timeout(Duration::from_secs(3))
            .timeout(Duration::from_secs(5))
            .connect()
            .await
            .with_context(|| format!("connecting to {url}"))?;
        let s = escape_proto::v1::status_service_client::StatusServiceClient::new(ch)
            .get_status(escape_proto::v1::StatusRequest {})
            .await
            .map_err(|e| anyhow::anyhow!("{url}: {}", e.message()))?
            .into_inner();
        let mut counters: Vec<_> = s.counters.into_iter().collect();
        counters.sort_by(|a, b| a.0.cmp(&b.0));
        if args.json {
            let map: serde_json::Map<String, serde_json::Value> =
                counters.iter().map(|(k, v)| (k.clone(), serde_json::json!(v))).collect();
            println!(
                "{}",
                serde_json::json!({"role": s.role, "uptime_seconds": s.uptime_seconds, "version": s.version, "counters": map})
            );
        } else {
            println!("{} at {} (escape {}, up {:.0} s)", s.role, args.addr, s.version, s.uptime_seconds);
            for (k, v) in counters {
                println!("  {k:<28} {v}");
            }
        }
        Ok(ExitCode::SUCCESS)
    })
}

/// What `escape train` needs of its arguments for the cluster.
pub struct ClusterPlan {
    pub method: escape_policy::Method,
    pub actors: usize,
    pub envs: usize,
    pub categories: Vec<String>,
    pub out: PathBuf,
    pub minutes: f64,
    pub env_steps: u64,
    pub max_updates: u64,
    pub seed: u64,
    pub eval_every_minutes: f64,
    pub eval_per_category: usize,
}

/// `escape train`: replay, learner and actors on loopback in this process, until the time
/// or step budget is spent or Ctrl-C; each part checkpoints as it stops.
pub fn train_cluster(plan: &ClusterPlan, config: &Config) -> Result<ExitCode> {
    escape_proto::service::init_logs();
    if plan.actors == 0 {
        bail!("--actors must be at least 1");
    }
    std::fs::create_dir_all(&plan.out).with_context(|| format!("creating {}", plan.out.display()))?;
    let policy = crate::learner::policy_for(config, plan.method)?;
    std::fs::write(plan.out.join("config.toml"), config.run_toml(plan.method.name(), policy))?;
    let t0 = Instant::now();
    let tasks = Arc::new(escape_actor::training_tasks(config, &plan.categories, 2)?);
    eprintln!(
        "escape train: method {}, {} training scenarios ({}) in {:.1} s; 1 replay, 1 learner, {} actor(s) x {} envs on loopback; writing to {}",
        plan.method,
        tasks.len(),
        tasks.describe(),
        t0.elapsed().as_secs_f64(),
        plan.actors,
        plan.envs,
        plan.out.display()
    );
    let rt = runtime()?;
    rt.block_on(async {
        let shutdown = Shutdown::new();
        shutdown.on_signals();
        // The parts stop in order, each on its own signal: the actors first (their held
        // batches are acknowledged by the still-running replay), then the learner (its final
        // checkpoint), then the replay (its final checkpoint holds everything acknowledged).
        let (actors_sd, learner_sd, replay_sd) = (Shutdown::new(), Shutdown::new(), Shutdown::new());
        let core = ReplayCore::start(replay_options(config, Some(plan.out.join("replay.ckpt")), plan.seed)?)?;
        let replay_listener = TcpListener::bind("127.0.0.1:0").await?;
        let replay_addr = replay_listener.local_addr()?.to_string();
        let learner_listener = TcpListener::bind("127.0.0.1:0").await?;
        let learner_addr = learner_listener.local_addr()?.to_string();
        let replay_task = tokio::spawn(escape_replay::serve(Arc::clone(&core), replay_listener, replay_sd.clone()));
        let lstats = Arc::new(LearnerStats::default());
        let learner_task = tokio::spawn(crate::learner::run(
            LearnerArgs {
                replay: replay_addr.clone(),
                listen: learner_addr.clone(),
                metrics: None,
                out: plan.out.clone(),
                method: plan.method,
                max_updates: plan.max_updates,
                seed: plan.seed,
            },
            config.clone(),
            learner_listener,
            learner_sd.clone(),
            Arc::clone(&lstats),
        ));
        let mut actor_tasks = Vec::new();
        let mut astats = Vec::new();
        for id in 0..plan.actors {
            let stats = Arc::new(ActorStats::default());
            astats.push(Arc::clone(&stats));
            actor_tasks.push(tokio::spawn(crate::actor::run(
                ActorArgs {
                    replay: replay_addr.clone(),
                    learner: learner_addr.clone(),
                    id: id as u32,
                    method: plan.method,
                    categories: plan.categories.clone(),
                    envs: Some(plan.envs),
                    metrics: None,
                    max_steps: 0,
                    seed: plan.seed,
                },
                config.clone(),
                Some(Arc::clone(&tasks)),
                actors_sd.clone(),
                stats,
            )));
        }
        let curve_path = plan.out.join("curve.csv");
        let resumed = curve_path.exists();
        let mut curve = std::fs::OpenOptions::new().create(true).append(true).open(&curve_path)?;
        use std::io::Write;
        if !resumed {
            writeln!(
                curve,
                "seconds,env_steps,updates,episodes,success_recent,alpha,entropy,critic_loss,guided_fraction,staleness,replay_size"
            )?;
        }
        let start = Instant::now();
        let limit = plan.minutes * 60.0;
        let mut last_eval = Instant::now();
        let mut eval_file = None;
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
                "[{elapsed:>6.0} s] env steps {steps:>8} ({:.0}/s)  updates {updates:>6} ({:.1}/s)  weights v{version} (actors v{actor_version}, staleness {staleness:.0})  replay {}  episodes {episodes}  success(last {n}) {success:.2}  alpha {:.3}  guided {:.2}",
                steps as f64 / elapsed.max(1e-9),
                (updates - resumed_from) as f64 / elapsed.max(1e-9),
                info.size,
                st.alpha,
                guided as f64 / steps.max(1) as f64,
            );
            writeln!(
                curve,
                "{elapsed:.1},{steps},{updates},{episodes},{success:.4},{:.4},{:.4},{:.5},{:.4},{staleness:.1},{}",
                st.alpha,
                st.entropy,
                st.critic_loss,
                guided as f64 / steps.max(1) as f64,
                info.size
            )?;
            curve.flush()?;
            if plan.eval_every_minutes > 0.0 && last_eval.elapsed().as_secs_f64() >= plan.eval_every_minutes * 60.0 {
                last_eval = Instant::now();
                let weights = plan.out.join("actor.weights");
                if weights.exists() {
                    let (config, per) = (config.clone(), plan.eval_per_category);
                    let policy = crate::learner::policy_for(&config, plan.method)?;
                    let r = tokio::task::spawn_blocking(move || crate::eval::quick_eval(&config, &policy, &weights, per))
                        .await?;
                    match r {
                        Ok((version, rates)) => {
                            let f = eval_file.get_or_insert_with(|| {
                                let p = plan.out.join("eval.csv");
                                let new = !p.exists();
                                let mut f = std::fs::OpenOptions::new().create(true).append(true).open(p).expect("eval.csv");
                                if new {
                                    let _ = writeln!(f, "seconds,weights_version,simple,N,N+C,N+C+S,N+C+S+L,total");
                                }
                                f
                            });
                            let total = rates.iter().sum::<f64>() / rates.len().max(1) as f64;
                            eprintln!(
                                "[{elapsed:>6.0} s] eval of weights v{version} ({per}/category, greedy): {} total {total:.3}",
                                rates.iter().map(|r| format!("{r:.2}")).collect::<Vec<_>>().join(" / ")
                            );
                            let _ = writeln!(
                                f,
                                "{elapsed:.1},{version},{},{total:.4}",
                                rates.iter().map(|r| format!("{r:.4}")).collect::<Vec<_>>().join(",")
                            );
                        }
                        Err(e) => tracing::warn!("periodic evaluation failed: {e:#}"),
                    }
                }
            }
            if elapsed >= limit || (plan.env_steps > 0 && steps >= plan.env_steps) {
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
            plan.out.join("learner.ckpt").display()
        );
        Ok(ExitCode::SUCCESS)
    })
}

/// `escape bench replay`: a replay server and its clients in this process, over loopback
/// gRPC, with transitions of the configured size and the rate limiter off (the figure is
/// the server's, not the limiter's).
pub fn bench_replay(
    config: &Config,
    seconds: f64,
    insert_batch: usize,
    sample_batch: u32,
    wal: Option<&std::path::Path>,
) -> Result<ExitCode> {
    use escape_proto::service::MAX_MESSAGE_BYTES;
    use escape_proto::v1::replay_client::ReplayClient;
    use escape_proto::v1::{InsertRequest, SampleRequest, Transition};
    use rand::{Rng, SeedableRng};
    use tokio_stream::StreamExt;
    let mut options = replay_options(config, None, 1)?;
    if let Some(dir) = wal {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let ckpt = dir.join("bench-replay.ckpt");
        for f in [ckpt.clone(), escape_replay::server::wal_path(&ckpt)] {
            let _ = std::fs::remove_file(f);
        }
        options.checkpoint = Some(ckpt);
        options.checkpoint_every = Duration::from_secs(24 * 3600);
        options.wal = true;
    } else {
        options.wal = false;
    }
    options.samples_per_insert = 0.0;
    options.min_size = 1;
    options.max_insert_batch = options.max_insert_batch.max(insert_batch);
    let shape = crate::learner::shape_of(config);
    // Realistic transitions: a scan of random ranges, the real target and mask lengths.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut obs = || escape_sim::Observation {
        lidar: (0..shape.beams).map(|_| rng.random::<f32>()).collect(),
        target: [0.3, 1.0, 0.0, 1.0, 0.0],
        mask: (0..shape.actions).map(|_| rng.random::<f32>()).collect(),
    };
    let batch: Vec<Transition> = (0..insert_batch)
        .map(|i| Transition {
            observation: Some(crate::wire::observation(&obs())),
            action: (i % shape.actions) as u32,
            reward: -0.01,
            terminated: false,
            truncated: false,
            next_observation: Some(crate::wire::observation(&obs())),
            weights_version: 1,
            actor_id: 0,
            guided: false,
            priority: 0.0,
        })
        .collect();
    let bytes = prost::Message::encoded_len(&InsertRequest {
        seq: 0,
        transitions: batch.clone(),
        ..Default::default()
    });
    println!(
        "escape bench replay: {} beams, {} actions: {} bytes per transition on the wire, {} in the table; insert requests of {insert_batch}, samples of {sample_batch}; write-ahead log {}",
        shape.beams,
        shape.actions,
        bytes / insert_batch.max(1),
        escape_replay::table::Table::new(options.layout, 1, escape_replay::table::Sampler::Uniform)
            .record_bytes(),
        wal.map_or_else(
            || "off".to_string(),
            |d| format!("on, in {} (acknowledged once synced)", d.display())
        )
    );
    runtime()?.block_on(async move {
        let core = ReplayCore::start(options)?;
        let listener = TcpListener::bind("127.0.0.1:0").await?;
        let url = format!("http://{}", listener.local_addr()?);
        let shutdown = Shutdown::new();
        let server = tokio::spawn(escape_replay::serve(Arc::clone(&core), listener, shutdown.clone()));
        let connect = || async {
            let ch = escape_proto::service::endpoint(&url)?.connect().await?;
            Ok::<_, anyhow::Error>(
                ReplayClient::new(ch)
                    .max_decoding_message_size(MAX_MESSAGE_BYTES)
                    .max_encoding_message_size(MAX_MESSAGE_BYTES),
            )
        };
        let syncs =
            |core: &ReplayCore| core.counters().iter().find(|c| c.0 == "wal_syncs").map_or(0.0, |c| c.1);
        for clients in [1usize, 4] {
            let start_inserted = core.info().inserted;
            let start_syncs = syncs(&core);
            let t = Instant::now();
            let mut tasks = Vec::new();
            for _ in 0..clients {
                let mut c = connect().await?;
                let batch = batch.clone();
                tasks.push(tokio::spawn(async move {
                    let (tx, rx) = tokio::sync::mpsc::channel(8);
                    let mut acks =
                        c.insert(tokio_stream::wrappers::ReceiverStream::new(rx)).await?.into_inner();
                    let feeder = tokio::spawn(async move {
                        let mut seq = 0;
                        while t.elapsed().as_secs_f64() < seconds {
                            seq += 1;
                            if tx
                                .send(InsertRequest { seq, transitions: batch.clone(), ..Default::default() })
                                .await
                                .is_err()
                            {
                                break;
                            }
                        }
                    });
                    while let Some(a) = acks.next().await {
                        a?;
                    }
                    feeder.await?;
                    Ok::<_, anyhow::Error>(())
                }));
            }
            for task in tasks {
                task.await??;
            }
            let n = core.info().inserted - start_inserted;
            let dt = t.elapsed().as_secs_f64();
            let synced = syncs(&core) - start_syncs;
            println!(
                "insert, {clients} client(s): {:>9.0} transitions/s ({:.0} MB/s on the wire){}",
                n as f64 / dt,
                n as f64 * (bytes / insert_batch.max(1)) as f64 / dt / 1e6,
                if wal.is_some() {
                    format!(
                        ", {synced:.0} log syncs ({:.1} requests per sync)",
                        n as f64 / insert_batch.max(1) as f64 / synced.max(1.0)
                    )
                } else {
                    String::new()
                }
            );
        }
        for clients in [1usize, 2] {
            let t = Instant::now();
            let mut tasks = Vec::new();
            for _ in 0..clients {
                let mut c = connect().await?;
                tasks.push(tokio::spawn(async move {
                    let mut n = 0u64;
                    while t.elapsed().as_secs_f64() < seconds {
                        let b =
                            c.sample(SampleRequest { batch_size: sample_batch, timeout_ms: 1000 }).await?;
                        n += (b.into_inner().size == sample_batch) as u64;
                    }
                    Ok::<_, anyhow::Error>(n)
                }));
            }
            let mut n = 0;
            for task in tasks {
                n += task.await??;
            }
            println!(
                "sample, {clients} client(s): {:>9.0} batches of {sample_batch}/s",
                n as f64 / t.elapsed().as_secs_f64()
            );
        }
        // A learner also decodes each batch into floats: that cost, on one core.
        let mut c = connect().await?;
        let b = c.sample(SampleRequest { batch_size: sample_batch, timeout_ms: 1000 }).await?.into_inner();
        let t = Instant::now();
        let mut k = 0;
        while t.elapsed().as_secs_f64() < 1.0 {
            std::hint::black_box(
                crate::wire::batch(&b, shape.beams, shape.actions).map_err(anyhow::Error::msg)?,
            );
            k += 1;
        }
        println!("decode a sampled batch to floats: {:.3} ms", 1000.0 * t.elapsed().as_secs_f64() / k as f64);
        shutdown.trigger();
        server.await??;
        Ok(ExitCode::SUCCESS)
    })
}
