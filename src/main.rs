//! `escape`: train robot vacuum cleaners to escape dead zones. One binary, one subcommand per
//! role; see `escape --help` and the README.

use escape::{bench, certs, config, eval, scenarios, services, train};
use escape_learner::service as learner;
use escape_serve as serve;

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

/// Train and serve a map-free escape policy for robot vacuum cleaners (lidar + target +
/// action mask -> velocity command), after "Embodied Escaping" (discrete SAC, transformer
/// encoder, A* guidance during training).
#[derive(Parser, Debug)]
#[command(name = "escape", version, propagate_version = true, max_term_width = 100)]
struct Cli {
    /// Configuration file (TOML) laid over the embedded default (`escape config default` prints it).
    #[arg(
        long,
        short,
        global = true,
        value_name = "PATH",
        env = "ESCAPE_CONFIG",
        help_heading = "Configuration (every command)"
    )]
    config: Option<PathBuf>,

    /// Override one config value, e.g. `--set robot.v_max=0.25` (TOML syntax; repeatable;
    /// applied after the file).
    #[arg(
        long = "set",
        global = true,
        value_name = "SECTION.KEY=VALUE",
        help_heading = "Configuration (every command)"
    )]
    overrides: Vec<String>,

    #[command(flatten)]
    security: SecurityArgs,

    #[command(subcommand)]
    command: Command,
}

/// The global TLS and token flags (with their variables), under a heading of their own.
#[derive(clap::Args, Debug)]
#[command(next_help_heading = "Security (every command)")]
struct SecurityArgs {
    /// Bearer tokens, one a line (`TOKEN`, or `TOKEN actor` for a token that may insert and
    /// read weights but not sample or checkpoint): every server of this process then refuses
    /// requests without one of them (UNAUTHENTICATED, counted; gRPC health and reflection
    /// stay open for probes), and every client sends the first. Without it nothing is
    /// checked (the loopback default). [security] token_file; docs/DISTRIBUTED.md, "Security".
    #[arg(long, global = true, value_name = "FILE", env = "ESCAPE_TOKEN_FILE")]
    token_file: Option<PathBuf>,

    /// This process's certificate (PEM): its servers then serve only TLS, and its clients
    /// show it to servers that ask for one (mutual TLS). With --tls-key. `escape certs`
    /// writes one. [security] tls_cert.
    #[arg(long, global = true, value_name = "FILE", env = "ESCAPE_TLS_CERT")]
    tls_cert: Option<PathBuf>,

    /// The private key of --tls-cert (PEM). [security] tls_key.
    #[arg(long, global = true, value_name = "FILE", env = "ESCAPE_TLS_KEY")]
    tls_key: Option<PathBuf>,

    /// The CA (PEM) of the servers this process connects to: its clients then speak only
    /// TLS (https) and check each server's name against its certificate. [security] tls_ca.
    #[arg(long, global = true, value_name = "FILE", env = "ESCAPE_TLS_CA")]
    tls_ca: Option<PathBuf>,

    /// Mutual TLS: this process's servers accept only clients whose certificate this CA
    /// (PEM) signed. Needs --tls-cert. [security] tls_client_ca.
    #[arg(long, global = true, value_name = "FILE", env = "ESCAPE_TLS_CLIENT_CA")]
    tls_client_ca: Option<PathBuf>,
}

#[derive(clap::Args, Debug)]
struct AverageArgs {
    /// The actor weights files (`actor.weights` or copies of it), of the network of the
    /// config in effect (pass the run's `--config`).
    #[arg(required = true, num_args = 1..)]
    weights: Vec<std::path::PathBuf>,
    /// Where to write the mean.
    #[arg(long)]
    out: std::path::PathBuf,
}

/// `escape average`: the parameter-by-parameter mean of weights files.
fn average(a: &AverageArgs, config: &escape::config::Config) -> Result<ExitCode> {
    let shape = escape_config::shape_of(config);
    let mean = escape_policy::weights::average_files(&a.weights, &config.policy, &shape)?;
    escape_sim::files::write_atomic(&a.out, &mean)?;
    println!("wrote the mean of {} weights files to {}", a.weights.len(), a.out.display());
    Ok(ExitCode::SUCCESS)
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Train the policy on this machine: PPO (the shipped method) in one process, or with a
    /// SAC --method a replay, a learner and --actors actors over loopback gRPC (the same parts
    /// as `escape replay | learner | actor`); a progress line, periodic evaluation, a
    /// learning-curve CSV and checkpoints in --out; Ctrl-C stops it cleanly and running it
    /// again resumes.
    Train(train::TrainArgs),
    /// Run the replay server (gRPC): a table with FIFO eviction, uniform or prioritised
    /// sampling, a samples-per-insert rate limiter and checkpoints ([replay] in the config).
    Replay(services::ReplayArgs),
    /// Run the learner: samples from the replay, updates SAC, broadcasts versioned weights,
    /// checkpoints and resumes ([learner] in the config).
    Learner(learner::LearnerArgs),
    /// Run an actor: environments with batched inference and A* guidance, streaming
    /// transitions to the replay and following the learner's weights ([actor] in the config).
    Actor(services::ActorCmd),
    /// Print the counters of a running service (replay, learner, actor, serve).
    Status(services::StatusArgs),
    /// Ask a service's gRPC health service (grpc.health.v1) whether it is serving: exit 0
    /// if SERVING, 1 otherwise, with the answer on stdout (container health checks, probes).
    Health(services::HealthArgs),
    /// Evaluate methods on the fixed test set: Tables I and II (Markdown and JSON), MCAP logs.
    Eval(Box<eval::EvalArgs>),
    /// Serve a trained policy to robots over gRPC (escape.v1.Policy: Act and ActStream take a
    /// LaserScan-like scan and the target in the robot frame); health, reflection, hot reload.
    Serve(serve::ServeArgs),
    /// Run the policy as a ROS 2 node (no ROS install needed): sensor_msgs/LaserScan on /scan,
    /// nav_msgs/Odometry on /odom and the target as geometry_msgs/PoseStamped on /goal_pose
    /// in; geometry_msgs/Twist on /cmd_vel (one per control interval) and a JSON status on
    /// /escape/status out. `escape ros2 sim` is a simulated robot on the same bus (docs/ROS2.md).
    Ros2(Box<escape_ros2::Ros2Args>),
    /// Generate the fixed scenario sets; show, render and import scenarios.
    #[command(subcommand)]
    Scenarios(scenarios::Scenarios),
    /// Write a CA, a certificate for the services and one for clients (and bearer tokens
    /// with --token), for a cluster with TLS and tokens without openssl (docs/DISTRIBUTED.md,
    /// "Security").
    Certs(certs::CertsArgs),
    /// Average actor weights files of one network parameter by parameter (stochastic weight
    /// averaging over copies of one run; docs/TRAINING.md) into one weights file.
    Average(AverageArgs),
    /// Export the policy for other runtimes: `escape export onnx` writes the served policy
    /// and its action mask as ONNX models, for a robot that runs them itself
    /// (docs/ONROBOT.md).
    #[command(subcommand)]
    Export(Export),
    /// Benchmarks that print their figures (see BENCHMARKS.md).
    #[command(subcommand)]
    Bench(bench::Bench),
    /// Show the configuration in effect, or check a file.
    #[command(subcommand)]
    Config(ConfigCommand),
}

#[derive(Subcommand, Debug)]
enum Export {
    /// The policy (lidar, target, mask -> logits, probabilities) and the mask (ranges in
    /// metres -> each action's safe fraction) as two ONNX models (opset 17), with the
    /// config hash, robot, lidar, action table and weights version in their metadata.
    Onnx(serve::export::ExportArgs),
}

#[derive(Subcommand, Debug)]
enum ConfigCommand {
    /// Print the embedded default configuration file, with its comments.
    Default,
    /// Print the configuration in effect (default + --config file + --set overrides).
    Show,
    /// Check the configuration (default + --config + --set) and exit non-zero if it is invalid.
    Check,
}

/// The token and TLS files in effect: a flag (or its variable) wins over [security].
fn security(flags: &SecurityArgs, config: Option<&config::Config>) -> Result<()> {
    let pick = |flag: &Option<PathBuf>, key: Option<&String>| {
        flag.clone().or_else(|| key.filter(|k| !k.is_empty()).map(PathBuf::from))
    };
    let sec = config.map(|c| &c.security);
    if let Some(path) = pick(&flags.token_file, sec.map(|s| &s.token_file)) {
        escape_proto::service::set_token(escape_proto::service::read_token_file(&path)?);
    }
    let files = escape_proto::security::TlsFiles {
        cert: pick(&flags.tls_cert, sec.map(|s| &s.tls_cert)),
        key: pick(&flags.tls_key, sec.map(|s| &s.tls_key)),
        ca: pick(&flags.tls_ca, sec.map(|s| &s.tls_ca)),
        client_ca: pick(&flags.tls_client_ca, sec.map(|s| &s.tls_client_ca)),
    };
    Ok(escape_proto::security::set_tls(&files)?)
}

fn run(cli: Cli) -> Result<ExitCode> {
    // The configuration, read once: by the security setup and then by the command.
    let loaded = std::cell::OnceCell::new();
    let load = || -> Result<&config::Config> {
        if let Some(c) = loaded.get() {
            return Ok(c);
        }
        let c = config::Config::load(cli.config.as_deref(), &cli.overrides)?;
        Ok(loaded.get_or_init(|| c))
    };
    // The clients `status` and `health` and the offline commands read no config file
    // unless one is named; the rest read theirs anyway.
    match &cli.command {
        Command::Config(_) | Command::Scenarios(_) | Command::Certs(_) => {}
        Command::Status(_) | Command::Health(_) if cli.config.is_none() && cli.overrides.is_empty() => {
            security(&cli.security, None)?
        }
        _ => {
            let c = load()?;
            security(&cli.security, Some(c))?;
            escape_proto::limits::set_limits(services::server_limits(&c.server));
        }
    }
    match &cli.command {
        Command::Train(a) => train::run(a, load()?),
        Command::Replay(a) => services::replay(a, load()?),
        Command::Learner(a) => services::learner(a, load()?),
        Command::Actor(a) => services::actor(a, load()?),
        Command::Status(a) => services::status(a),
        Command::Health(a) => services::health(a),
        Command::Eval(a) => eval::run(a, load()?),
        Command::Serve(a) => serve::run(a, load()?),
        Command::Ros2(a) => escape_ros2::run(a, load()?),
        Command::Scenarios(s) => scenarios::run(s, load()?),
        Command::Certs(a) => certs::run(a),
        Command::Average(a) => average(a, load()?),
        Command::Export(Export::Onnx(a)) => {
            println!("{}", serve::export::export_onnx(a, load()?)?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench(b) => bench::run(b, load()?),
        Command::Config(c) => {
            match c {
                ConfigCommand::Default => print!("{}", config::DEFAULT_TOML),
                ConfigCommand::Show => print!("{}", load()?.to_toml()),
                ConfigCommand::Check => {
                    load()?;
                    match &cli.config {
                        Some(p) => println!("{}: ok", p.display()),
                        None => println!("default config: ok"),
                    }
                }
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// The default disposition of SIGPIPE (the process ends quietly on a closed pipe).
#[cfg(unix)]
#[expect(unsafe_code, reason = "libc's signal(); called before any thread starts")]
fn default_sigpipe() {
    // SAFETY: restoring the default disposition of SIGPIPE before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

#[cfg(not(unix))]
fn default_sigpipe() {}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // `escape config show | head` should end quietly, as other command-line tools do, rather
    // than panic on a closed pipe. Only for the commands that just print: with the default
    // SIGPIPE disposition, a write to a TCP peer that went away kills the whole process
    // silently (a learner died that way when a watcher was killed mid-stream), so every
    // command that serves or talks gRPC keeps Rust's default (SIGPIPE ignored, EPIPE errors).
    if matches!(cli.command, Command::Config(_) | Command::Scenarios(_)) {
        default_sigpipe();
    }
    escape_proto::service::stop_on_panic(escape_policy::device::probing);
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
