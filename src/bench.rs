//! `escape bench ...`: benchmarks that print their figures, each the part's own (in its
//! crate). Record them in BENCHMARKS.md with the machine and the command.

use crate::config::Config;
use anyhow::Result;
use std::process::ExitCode;

#[derive(clap::Subcommand, Debug)]
pub enum Bench {
    /// Environment steps per second on one thread (lidar, mask, collision, reward) in a
    /// cluttered 6 m x 6 m room, with a masked random agent, plus the time of each part.
    Sim {
        /// Environment steps to time.
        #[arg(long, default_value_t = 300_000)]
        steps: u64,
        /// Boxes scattered in the room (plus 4 walls).
        #[arg(long, default_value_t = 40)]
        boxes: usize,
        /// Chair-leg discs scattered in the room.
        #[arg(long, default_value_t = 10)]
        discs: usize,
        /// Seed of the worlds, poses and agent.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// A* planning time on the test-set scenarios (0.02 m cells by default), as the guide
    /// and the ros-nav baselines run it, and the evaluator's episodes per second.
    Astar {
        /// Inflation radii to time, metres.
        #[arg(long, value_delimiter = ',', default_value = "0.18,0.2475")]
        inflation: Vec<f32>,
        /// Grid cell, metres.
        #[arg(long, default_value_t = 0.02)]
        cell: f32,
    },
    /// SAC updates per second at the configured batch (default network and the paper-sized
    /// one), and actor inference latency at batch 1 and 64.
    Learner {
        /// Seconds to time each measurement.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Where the update runs: cpu, or cuda / wgpu / vulkan in a binary built with that
        /// cargo feature (default: the config's learner.device).
        #[arg(long)]
        device: Option<String>,
        /// Also time the same update in PyTorch (the reference script, PyTorch from PyPI:
        /// `pip install torch`) after each of escape's measurements, and print the ratio.
        #[arg(long)]
        pytorch: bool,
        /// The Python interpreter that has torch (for --pytorch).
        #[arg(long, default_value = "python3", requires = "pytorch")]
        python: String,
        /// The reference script (for --pytorch): the same network and SAC update in PyTorch.
        #[arg(long, default_value = "scripts/sac_update_pytorch.py", requires = "pytorch")]
        pytorch_script: std::path::PathBuf,
        /// Alternate escape's and PyTorch's measurements this many times per network and
        /// report the medians (this machine's figures vary by 10-20% from run to run).
        #[arg(long, default_value_t = 1)]
        rounds: usize,
        /// Time the update through burn's autodiff instead of the fused CPU passes
        /// (escape_policy::fused, the CPU's default for ReLU networks without dropout): the
        /// reference the fused update is tested against, for an A/B.
        #[arg(long)]
        autodiff: bool,
    },
    /// PPO (the shipped method): one update of a rollout the size an actor sends
    /// (`ppo.rollout` x `actor.envs` rows, `ppo.epochs` passes of minibatches), its rows
    /// learned per second — the most environment steps/s on-policy training can use — and
    /// the acting step's inference at `actor.envs`.
    Ppo {
        /// Seconds to time the updates.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
    },
    /// `escape serve`'s Act latency over loopback gRPC (p50/p99) at 1 and 16 concurrent
    /// clients, and requests/s, with a 500-beam scan.
    Serve {
        /// Weights to serve.
        #[arg(long, default_value = "checkpoints/ppo-swa/actor.weights")]
        checkpoint: std::path::PathBuf,
        /// Seconds per measurement.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
    },
    /// Replay server over loopback gRPC: transitions/s inserted from 1 and 4 clients, and
    /// batches/s sampled, with transitions of the configured size (500 beams, 42 actions);
    /// with --fill N, the memory of a table of N transitions instead.
    Replay {
        /// Seconds per measurement.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        /// Transitions per insert request.
        #[arg(long, default_value_t = 64)]
        insert_batch: usize,
        /// Transitions per sampled batch.
        #[arg(long, default_value_t = 256)]
        sample_batch: u32,
        /// Run the replay with its write-ahead log in this folder (inserts acknowledged once
        /// synced to disk, as `escape replay --checkpoint` does by default); default: no log.
        #[arg(long, value_name = "DIR")]
        wal: Option<std::path::PathBuf>,
        /// Measure the resident memory of a table filled with this many transitions (e.g.
        /// SPEC's 500000) instead of the gRPC throughput.
        #[arg(long, value_name = "N")]
        fill: Option<usize>,
    },
}

pub fn run(bench: &Bench, config: &Config) -> Result<ExitCode> {
    match bench {
        Bench::Sim { steps, boxes, discs, seed } => {
            escape_eval::bench::sim(config, *steps, *boxes, *discs, *seed)?
        }
        Bench::Astar { inflation, cell } => escape_eval::bench::astar(config, inflation, *cell)?,
        Bench::Learner { seconds, device, pytorch, python, pytorch_script, rounds, autodiff } => {
            let reference = pytorch.then(|| escape_learner::bench::PyTorchReference {
                python: python.clone(),
                script: pytorch_script.clone(),
            });
            let device = device.as_deref().unwrap_or(&config.learner.device);
            escape_learner::bench::run(config, *seconds, device, reference.as_ref(), *rounds, *autodiff)?;
        }
        Bench::Ppo { seconds } => {
            escape_learner::bench::ppo(config, *seconds)?;
        }
        Bench::Serve { checkpoint, seconds } => return escape_serve::bench(config, checkpoint, *seconds),
        Bench::Replay { fill: Some(n), .. } => {
            escape_replay::bench::memory(escape_config::replay_options(config, None, 1)?.layout, *n)?
        }
        Bench::Replay { seconds, insert_batch, sample_batch, wal, fill: None } => escape_replay::bench::run(
            escape_config::replay_options(config, None, 1)?,
            *seconds,
            *insert_batch,
            *sample_batch,
            wal.as_deref(),
        )?,
    }
    Ok(ExitCode::SUCCESS)
}
