//! `escape`: train robot vacuum cleaners to escape dead zones. One binary, one subcommand per
//! role; see `escape --help` and the README.

mod bench;
mod config;
mod eval;
mod render;
mod scenarios;
mod train;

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
    #[arg(long, short, global = true, value_name = "PATH", env = "ESCAPE_CONFIG")]
    config: Option<PathBuf>,

    /// Override one config value, e.g. `--set robot.v_max=0.25` (TOML syntax; repeatable;
    /// applied after the file).
    #[arg(long = "set", global = true, value_name = "SECTION.KEY=VALUE")]
    overrides: Vec<String>,

    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Train the policy on this machine, in one process: environments of the training set with
    /// the A* guide, an in-memory replay and the SAC learner; progress, a learning-curve CSV
    /// and checkpoints in --out. (The distributed service over gRPC is issue #6.)
    Train(train::TrainArgs),
    /// Run the replay server (gRPC). [not implemented yet: issue #6]
    Replay(Pending),
    /// Run the learner (gRPC client of replay, server of weights). [not implemented yet: issue #6]
    Learner(Pending),
    /// Run an actor (simulated episodes streamed to replay). [not implemented yet: issue #6]
    Actor(Pending),
    /// Evaluate methods on the fixed test set: Tables I and II (Markdown and JSON), MCAP logs.
    Eval(eval::EvalArgs),
    /// Serve a trained policy to robots over gRPC. [not implemented yet: issue #7]
    Serve(Pending),
    /// Generate the fixed scenario sets; show, render and import scenarios.
    #[command(subcommand)]
    Scenarios(scenarios::Scenarios),
    /// Benchmarks that print their figures (see BENCHMARKS.md).
    #[command(subcommand)]
    Bench(bench::Bench),
    /// Show the configuration in effect, or check a file.
    #[command(subcommand)]
    Config(ConfigCommand),
}

/// Arguments of a subcommand that a later issue fills in.
#[derive(clap::Args, Debug)]
struct Pending {
    #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
    _args: Vec<String>,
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

fn pending(name: &str, issue: u32, what: &str) -> Result<ExitCode> {
    eprintln!(
        "escape {name}: not implemented yet — {what} lands with issue #{issue}. \
         What works today: `escape train`, `escape eval`, `escape scenarios`, `escape bench`, `escape config`; see the README's Status section."
    );
    Ok(ExitCode::from(2))
}

fn run(cli: Cli) -> Result<ExitCode> {
    let load = || config::Config::load(cli.config.as_deref(), &cli.overrides);
    match &cli.command {
        Command::Train(a) => train::run(a, &load()?),
        Command::Replay(_) => pending("replay", 6, "the replay server"),
        Command::Learner(_) => pending("learner", 6, "the learner service"),
        Command::Actor(_) => pending("actor", 6, "the actor service"),
        Command::Eval(a) => eval::run(a, &load()?),
        Command::Serve(_) => pending("serve", 7, "policy serving"),
        Command::Scenarios(s) => scenarios::run(s, &load()?),
        Command::Bench(b) => bench::run(b, &load()?),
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

fn main() -> ExitCode {
    // `escape ... | head` should end quietly, as other command-line tools do, rather than
    // panic on a closed pipe.
    #[cfg(unix)]
    // SAFETY: restoring the default disposition of SIGPIPE before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let cli = Cli::parse();
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
