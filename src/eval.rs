//! `escape eval`: run methods on the fixed test set, print Tables I and II as Markdown,
//! write them as JSON, and log episodes to MCAP.

use crate::config::Config;
use anyhow::{Result, bail};
use escape_eval::method::Baseline;
use escape_eval::policy::PolicyMode;
use escape_eval::run::BaseArg;
use escape_eval::tables::Tables;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// Methods, comma-separated: `ros-nav@R` (A* inflated by R m + the tracker), `rrt@R`
    /// (bidirectional RRT + the tracker), or `baselines` for the paper's eight (both at
    /// 0.18, 0.20, 0.23, 0.25 m), or `guide` for the hybrid training guide alone (`[guide]`;
    /// it knows the map: the teacher, measured). Trained policies are added with `--checkpoint`. Default:
    /// `baselines`, or none when `--checkpoint` is given (then name them to have both, e.g.
    /// `--methods baselines --checkpoint runs/a/actor.weights`: Table I with every method).
    #[arg(long, value_delimiter = ',')]
    pub methods: Vec<String>,
    /// Episodes per category, or per family with --scenarios (default: eval.per_category, 200).
    #[arg(long)]
    pub per_category: Option<usize>,
    /// Evaluate this scenario file, or the scenario files in this folder (and its
    /// sub-folders), instead of the generated test set: a row per family — a file's `family` field, else its category,
    /// else its sub-folder (hand-made and imported scenes need neither). A folder written by
    /// `escape scenarios generate` reads as its test set; `escape scenarios suite` writes the
    /// out-of-distribution suite.
    #[arg(long, value_name = "PATH")]
    pub scenarios: Option<PathBuf>,
    /// Write the tables and every episode's result as JSON here.
    #[arg(long, default_value = "eval.json")]
    pub json: PathBuf,
    /// Write MCAP episode logs (Foxglove) into this folder (with --follow: `v<VERSION>.mcap`,
    /// the first episode of each category, per evaluated version).
    #[arg(long, value_name = "DIR")]
    pub mcap: Option<PathBuf>,
    /// Log every K-th episode to MCAP (1 = all; each is ~0.5-2 MB).
    #[arg(long, default_value_t = 50)]
    pub mcap_every: usize,
    /// One MCAP file per method run (episodes one after another in time) instead of one
    /// per episode.
    #[arg(long)]
    pub mcap_single: bool,
    /// Draw the logged episodes (every `--mcap-every`-th) as PNG into this folder: the
    /// scenario, the planned path and the robot's footprints from red (start) to blue (end).
    #[arg(long, value_name = "DIR")]
    pub render: Option<PathBuf>,
    /// Worker threads (0 = one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Also evaluate trained actor weights (`actor.weights` of an `escape train` run). The
    /// network config is read from the `config.toml` beside the weights (the run's), else it
    /// is the config in effect. Evaluated without the map or the A* guide, as
    /// `--policy-mode` says. Repeatable: one column per run (two with `both`).
    #[arg(long, value_name = "WEIGHTS")]
    pub checkpoint: Vec<PathBuf>,
    /// Follow a running learner (its address, e.g. 127.0.0.1:50052): evaluate each newest
    /// weights version as it arrives (skipping versions published while an evaluation ran),
    /// print one Table I row per version and append it to `--follow-csv`, until Ctrl-C.
    /// --per-category sets the size (default here 20); --scenarios and --policy-mode sample
    /// score that set in that mode instead.
    #[arg(long, value_name = "ADDR", conflicts_with_all = ["checkpoint", "methods", "render", "mcap_single"])]
    pub follow: Option<String>,
    #[arg(long, default_value = "follow.csv")]
    pub follow_csv: PathBuf,
    /// With --follow: an evaluation at most every SECS seconds (0: back to back).
    #[arg(long, default_value_t = 0.0, value_name = "SECS", requires = "follow")]
    pub every: f64,
    /// With --follow: the first version this good is recorded in `target/` beside
    /// --follow-csv, a log line and the status (docs/EVALUATION.md, "The follower as a clock").
    #[arg(long, value_delimiter = ',', value_name = "SUCCESS[,SPL]", requires = "follow")]
    pub target: Vec<f64>,
    /// With --follow: serve gRPC health and the status RPC here (host:port, or a port on
    /// 127.0.0.1), for probes and `escape status`: versions evaluated, refused and skipped,
    /// the last version's success and SPL.
    #[arg(long, value_name = "ADDR")]
    pub listen: Option<String>,
    /// With --follow and --mcap: keep the newest N `v<VERSION>.mcap` files in the folder and
    /// delete older ones as new ones are written (0 = keep every one). Each is a few MB.
    #[arg(long, default_value_t = 50, value_name = "N")]
    pub keep_mcap: usize,
    /// How trained policies act: `greedy` (the most likely action; column `policy:RUN`),
    /// `sample` (drawn from the policy's distribution, as SAC trains it, with an RNG seeded
    /// per episode so the numbers repeat; column `sampled:RUN`), or `both` (two columns).
    #[arg(long, value_enum, default_value_t = PolicyMode::Greedy)]
    pub policy_mode: PolicyMode,
    /// Sampling temperatures (comma-separated) for `sample` / `both`: each samples from
    /// p^(1/T) renormalised, one column `sampled@T:RUN` each (T = 1, the default, is the
    /// policy itself, column `sampled:RUN`). `escape serve` samples at `--temperature`.
    #[arg(long, value_delimiter = ',', default_value = "1")]
    pub temperature: Vec<f32>,
    /// With --follow: the promotion gate in front of the robots. Each evaluated version is
    /// also scored on the gate set (--gate-scenarios) as `escape serve` answers — sampled at
    /// its temperature, on a base that ramps at `[robot] max_accel` with its hold latency —
    /// and promoted into DIR (its weights `v<VERSION>.weights`, a line in
    /// `promotions.jsonl`) only when at least as good as the shipped checkpoint and every
    /// version promoted before, within --gate-margin. `escape serve --promoted DIR` serves
    /// only promoted versions (docs/DISTRIBUTED.md, "The promotion gate"). Without
    /// --follow: judges each --checkpoint file in order (exit status 3 when one is refused).
    #[arg(long, value_name = "DIR")]
    pub promote: Option<PathBuf>,
    /// With --promote: the gate's scene set. Default: `DIR/scenes`, written on the first
    /// start as `escape scenarios gate --count <--gate-per-group>` writes it (the suite's
    /// and the narrow families from seeds of their own: no recipe was tuned on them).
    #[arg(long, value_name = "DIR")]
    pub gate_scenarios: Option<PathBuf>,
    /// With --promote: episodes per family of the gate set (13 families: 5 gives 65).
    #[arg(long, default_value_t = 5)]
    pub gate_per_group: usize,
    /// With --promote: how far below the reference's success and SPL a version may score
    /// and still be promoted; it may never collide more often.
    #[arg(long, default_value_t = escape_eval::gate::Rule::default().margin)]
    pub gate_margin: f64,
    /// With --promote: the fewest gate episodes a promotion may rest on.
    #[arg(long, default_value_t = escape_eval::gate::Rule::default().min_episodes)]
    pub gate_min_episodes: usize,
    /// With --follow: the method the learner trains (ppo, as the cluster does; ours, sac-am,
    /// sac-hy, sac).
    #[arg(long, default_value = "ours")]
    pub method: escape_policy::Method,
    /// How the simulated robot executes commands: `masked` stops each action at its last
    /// safe sub-step (the simulator's robot, what training sees); `hold` is a real base —
    /// each command held for the whole interval, nothing enforcing the mask, a collision
    /// ends the episode — with the masked methods' commands as `escape serve` answers them
    /// (safe to hold: docs/SERVING.md); `accel` is such a base that also ramps to each
    /// command at its acceleration limits (--base-accel) from the velocity it has, as a real
    /// one does; `hold-raw` holds full-speed commands (what serve answered before).
    #[arg(long, value_enum, default_value_t = escape_eval::run::BaseArg::Masked)]
    pub base: escape_eval::run::BaseArg,
    /// With --base hold / accel: seconds into each interval at which its command takes
    /// effect (the previous command runs until then), and the latency the commands are made
    /// safe for (`escape serve --hold-latency`).
    #[arg(long, default_value_t = 0.0)]
    pub latency: f32,
    /// With --base accel: the base's limits as `LINEAR,ANGULAR` (m/s², rad/s², the same
    /// speeding up and slowing down), e.g. TurtleBot3's `2.5,3.2`. Default: `[robot]
    /// max_accel` / `max_decel`, the limits the mask assumes.
    #[arg(long)]
    pub base_accel: Option<String>,
    #[command(flatten)]
    pub bag: escape_ros2::bag::BagArgs,
}

pub fn run(args: &EvalArgs, config: &Config) -> Result<ExitCode> {
    if args.bag.bag.is_some() {
        if args.follow.is_some() || args.scenarios.is_some() || !args.methods.is_empty() {
            bail!("--bag runs on the bag alone: drop --follow, --scenarios and --methods");
        }
        let (c, m) = (&args.checkpoint, args.method);
        return escape_ros2::bag::run(&args.bag, config, c, m, args.latency, &args.json);
    }
    let gate = args.promote.as_ref().map(|dir| escape_evaluator::GateArgs {
        dir: dir.clone(),
        rule: escape_eval::gate::Rule { margin: args.gate_margin, min_episodes: args.gate_min_episodes },
        per_group: args.gate_per_group,
        scenarios: args.gate_scenarios.clone(),
    });
    if gate.is_none() && args.gate_scenarios.is_some() {
        bail!("--gate-scenarios is the gate's: add --promote DIR");
    }
    if let Some(addr) = &args.follow {
        let masked = matches!(args.base, BaseArg::Masked) && args.latency == 0.0 && args.base_accel.is_none();
        let mut scoring = escape_evaluator::Scoring::from_flags(args.policy_mode, &args.temperature, masked)?;
        (scoring.scenarios, scoring.every_s, scoring.target) =
            (args.scenarios.clone(), args.every, args.target.clone());
        let follow = escape_evaluator::Follow {
            learner: addr.clone(),
            listen: args.listen.clone(),
            method: args.method,
            per_category: args.per_category.unwrap_or(20),
            threads: args.threads,
            mcap: args.mcap.clone(),
            keep_mcap: args.keep_mcap,
            csv: args.follow_csv.clone(),
            gate,
            scoring,
        };
        return escape_evaluator::run(&follow, config).map(|()| ExitCode::SUCCESS);
    }
    if let Some(gate) = &gate {
        let all = escape_evaluator::promote(gate, &args.checkpoint, args.method, config, args.threads)?;
        // 3: one was refused (a script's `if`).
        return Ok(if all { ExitCode::SUCCESS } else { ExitCode::from(3) });
    }
    // No --methods: the baselines, or with --checkpoint just the policies.
    let names = if args.methods.is_empty() {
        if args.checkpoint.is_empty() { Baseline::paper_set() } else { Vec::new() }
    } else {
        escape_eval::method::expand_names(&args.methods).map_err(anyhow::Error::msg)?
    };
    let policies = args.policy_mode.columns(config, &args.checkpoint, &args.temperature)?;
    let tables = Tables {
        names,
        policies,
        threads: args.threads,
        per_category: args.per_category.unwrap_or(config.eval.per_category),
        scenarios: args.scenarios.clone(),
        base: (args.base, args.latency, args.base_accel.clone()),
        mcap: args.mcap.clone(),
        render: args.render.clone(),
        mcap_every: args.mcap_every,
        mcap_single: args.mcap_single,
        json: args.json.clone(),
    };
    escape_eval::tables::run(&tables, config)?;
    Ok(ExitCode::SUCCESS)
}
