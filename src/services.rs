//! The service subcommands: `escape replay | learner | actor` (each role crate's service
//! with its flags, logs, signals, metrics and health) and the clients `status` and `health`.

use crate::config::Config;
use anyhow::Result;
use escape_actor::remote::ActorArgs;
use escape_learner::service::LearnerArgs;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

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
    let (line, serving) = escape_proto::service::health_line(&args.addr, &args.service, timeout);
    println!("{line}");
    Ok(if serving { ExitCode::SUCCESS } else { ExitCode::FAILURE })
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

pub use escape_config::replay_options;

pub fn replay(args: &ReplayArgs, config: &Config) -> Result<ExitCode> {
    let checkpoint = (args.checkpoint != "none").then(|| PathBuf::from(&args.checkpoint));
    let mut options = replay_options(config, checkpoint, args.seed)?;
    options.config.salvage |= args.salvage;
    escape_replay::run_service(&args.listen, args.metrics.as_deref(), options)?;
    Ok(ExitCode::SUCCESS)
}

pub fn learner(args: &LearnerArgs, config: &Config) -> Result<ExitCode> {
    escape_learner::service::run_service(args, config)?;
    Ok(ExitCode::SUCCESS)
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
    escape_actor::remote::run_service(&args.actor, args.listen.as_deref(), args.id_from_host, config)?;
    Ok(ExitCode::SUCCESS)
}

/// `escape status ADDR`: the counters of any escape service.
pub fn status(args: &StatusArgs) -> Result<ExitCode> {
    let rt = escape_proto::service::runtime()?;
    println!(
        "{}",
        rt.block_on(escape_proto::service::status_text(&args.addr, args.json, Duration::from_secs(5)))?
    );
    Ok(ExitCode::SUCCESS)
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
