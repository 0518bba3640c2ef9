//! The service subcommands: `escape replay | learner | actor` (each role crate's service
//! with its flags, logs, signals, metrics and health) and the clients `status` and `health`.

use crate::config::Config;
use anyhow::{Context, Result};
use escape_actor::remote::{ActorArgs, ActorStats};
use escape_learner::service::{LearnerArgs, LearnerStats};
use escape_proto::service::{CounterFn, Shutdown, parse_listen};
use escape_replay::ReplayCore;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;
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
    /// Start even if the write-ahead log is damaged before its last entry: keep a copy of
    /// the file (`<checkpoint>.wal.corrupt-<time>`), skip the damaged bytes and restore the
    /// intact entries (replay.salvage). Without it such a log stops the replay with the
    /// file, the offset and what is at stake.
    #[arg(long)]
    pub salvage: bool,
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

/// `escape health ADDR`: the grpc.health.v1 Check of one service; exit 0 if SERVING.
pub fn health(args: &HealthArgs) -> Result<ExitCode> {
    let timeout = Duration::from_secs_f64(args.timeout.clamp(0.1, 600.0));
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    match rt.block_on(escape_proto::service::check_health(&args.addr, &args.service, timeout)) {
        Ok(s) => {
            println!("{}: {s}", args.addr);
            Ok(if s == "SERVING" { ExitCode::SUCCESS } else { ExitCode::FAILURE })
        }
        Err(e) => {
            println!("{e}");
            Ok(ExitCode::FAILURE)
        }
    }
}

/// `[server]` as the servers read it (`escape_proto::limits`): set once at start by every
/// command that reads a config.
pub fn server_limits(c: &escape_config::ServerConfig) -> escape_proto::limits::ServerLimits {
    let secs = |s: u64| (s > 0).then(|| Duration::from_secs(s));
    escape_proto::limits::ServerLimits {
        max_connections: c.max_connections,
        max_streams_per_connection: c.max_streams_per_connection,
        max_watchers: c.max_watchers,
        idle_timeout: secs(c.idle_timeout_s),
        keepalive: secs(c.keepalive_s),
    }
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(escape_proto::service::runtime()?)
}

async fn bind(addr: &str, what: &str) -> Result<TcpListener> {
    let a = parse_listen(addr).map_err(|e| anyhow::anyhow!("--listen: {e}"))?;
    TcpListener::bind(a).await.with_context(|| format!("{what}: binding {a}"))
}

pub use escape_config::replay_options;

fn counter_fn<T: Send + Sync + 'static>(x: &Arc<T>, f: fn(&T) -> Vec<(String, f64)>) -> CounterFn {
    let x = Arc::clone(x);
    Arc::new(move || f(&x))
}

pub fn replay(args: &ReplayArgs, config: &Config) -> Result<ExitCode> {
    escape_proto::service::init_logs();
    let checkpoint = (args.checkpoint != "none").then(|| PathBuf::from(&args.checkpoint));
    let mut options = replay_options(config, checkpoint, args.seed)?;
    options.config.salvage |= args.salvage;
    runtime()?.block_on(async {
        let core = ReplayCore::start(options)?;
        let listener = bind(&args.listen, "escape replay").await?;
        let shutdown = Shutdown::new();
        shutdown.on_signals();
        let counters = counter_fn(&core, ReplayCore::counters);
        escape_proto::service::metrics_flag(args.metrics.as_deref(), "replay", counters, shutdown.clone())
            .await
            .map_err(anyhow::Error::msg)?;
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
        escape_learner::service::run(
            args.clone(),
            config.clone(),
            escape_config::Plan::of(config, args.method)?,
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

pub fn actor(args: &ActorCmd, config: &Config) -> Result<ExitCode> {
    escape_proto::service::init_logs();
    let mut actor_args = args.actor.clone();
    if args.id_from_host {
        actor_args.id = escape_actor::remote::host_id()?;
        tracing::info!("actor id {} from the host name", actor_args.id);
    }
    let rt = runtime()?;
    let r = rt.block_on(async {
        let shutdown = Shutdown::new();
        shutdown.on_signals();
        let stats = Arc::new(ActorStats::default());
        let counters = counter_fn(&stats, ActorStats::counters);
        let metrics = args.actor.metrics.as_deref();
        escape_proto::service::metrics_flag(metrics, "actor", counters.clone(), shutdown.clone())
            .await
            .map_err(anyhow::Error::msg)?;
        if let Some(l) = &args.listen {
            let listener = bind(l, "escape actor").await?;
            escape_proto::service::spawn_health_status(listener, "actor", counters, shutdown.clone()).await;
        }
        let plan = escape_config::Plan::of(config, actor_args.method)?;
        escape_actor::remote::run(actor_args, config.clone(), plan, None, shutdown, stats).await?;
        Ok(ExitCode::SUCCESS)
    });
    // An actor that stops early (refused weights) does not wait for its scenes to be made.
    rt.shutdown_timeout(Duration::from_secs(1));
    r
}

/// `escape status ADDR`: the counters of any escape service.
pub fn status(args: &StatusArgs) -> Result<ExitCode> {
    runtime()?.block_on(async {
        let s = escape_proto::service::fetch_status(&args.addr, Duration::from_secs(5)).await?;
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

#[cfg(test)]
mod tests {
    /// escape-proto cannot read the config crate (it links no config) and keeps defaults of
    /// its own for processes that set none: they must be `[server]`'s.
    #[test]
    fn the_servers_default_limits_are_the_configs() {
        assert_eq!(
            super::server_limits(&escape_config::ServerConfig::default()),
            escape_proto::limits::ServerLimits::default()
        );
    }
}
