//! `escape eval`: run methods on the fixed test set, print Tables I and II as Markdown,
//! write them as JSON, and log episodes to MCAP.

use crate::config::Config;
use anyhow::{Context, Result, bail};
use escape_eval::episodes::episodes;
use escape_eval::files::EpisodeFiles;
use escape_eval::method::{Baseline, GuideMethod, Method};
use escape_eval::policy::{PolicyMethod, eval_weights};
use escape_eval::report::{MethodReport, summarize, table_i, table_ii, table_reverse, table_spl};
use escape_eval::run::{EpisodeTrace, Specs, Workload, evaluate};
use escape_sim::{ActionSet, Footprint};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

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
    /// --per-category sets the size (default here 20).
    #[arg(long, value_name = "ADDR")]
    pub follow: Option<String>,
    #[arg(long, default_value = "follow.csv")]
    pub follow_csv: PathBuf,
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
    /// With --follow: the method the learner trains (ours, sac-am, sac-hy, sac).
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

/// `escape eval --bag`: the shadow evaluation of one policy on a recorded bag, with the
/// node's defaults (`--latency` sets the hold latency when given).
fn bag(args: &EvalArgs, config: &Config) -> Result<ExitCode> {
    if args.checkpoint.len() > 1 {
        bail!("--bag shadows one policy: give at most one --checkpoint (default: the embedded one)");
    }
    if args.follow.is_some() || args.scenarios.is_some() || !args.methods.is_empty() {
        bail!("--bag runs on the bag alone: drop --follow, --scenarios and --methods");
    }
    let mut safety = escape_serve::SafetyArgs::default();
    if args.latency > 0.0 {
        safety.hold_latency = args.latency;
    }
    escape_ros2::bag::run(
        &args.bag,
        config,
        args.checkpoint.first().map(|p| p.as_path()),
        args.method,
        safety,
        &args.json,
    )
}

/// How `escape eval` runs trained policies.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum PolicyMode {
    Greedy,
    Sample,
    Both,
}

pub fn run(args: &EvalArgs, config: &Config) -> Result<ExitCode> {
    if args.bag.bag.is_some() {
        return bag(args, config);
    }
    if let Some(addr) = &args.follow {
        return follow(args, addr, config);
    }
    if let Some(dir) = &args.promote {
        return promote(args, dir, config);
    }
    // No --methods: the baselines, or with --checkpoint just the policies.
    let mut names = if args.methods.is_empty() {
        if args.checkpoint.is_empty() { Baseline::paper_set() } else { Vec::new() }
    } else {
        escape_eval::method::expand_names(&args.methods).map_err(anyhow::Error::msg)?
    };
    // Column name -> (policy, sampled).
    let mut policies = std::collections::BTreeMap::new();
    let greedy = matches!(args.policy_mode, PolicyMode::Greedy | PolicyMode::Both);
    let sampled =
        matches!(args.policy_mode, PolicyMode::Sample | PolicyMode::Both).then_some(&args.temperature[..]);
    for (name, policy, t) in escape_eval::policy::columns(config, &args.checkpoint, greedy, sampled)? {
        names.push(name.clone());
        policies.insert(name, (policy, t));
    }
    let threads = if args.threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        args.threads
    };
    let per_category = args.per_category.unwrap_or(config.eval.per_category);
    if per_category == 0 {
        bail!("--per-category must be at least 1");
    }
    let footprint = Footprint::from_config(&config.robot);
    let actions = ActionSet::new(&config.robot, &config.actions);
    let t = Instant::now();
    let (test, worlds) = escape_eval::episodes::test_set(config, args.scenarios.as_deref(), threads)?;
    if args.scenarios.is_none() {
        eprintln!(
            "generated the test set ({} scenarios, seed {}) in {:.1} s",
            test.len(),
            config.scenarios.seed,
            t.elapsed().as_secs_f64()
        );
    }
    let eps = episodes(&test, per_category, config.eval.seed, &actions, &footprint);
    let t = Instant::now();
    let step_length = config.robot.v_max * config.actions.dt;
    let refs = escape_eval::efficiency::references(&test, &worlds, &eps, &footprint, step_length, threads);
    eprintln!(
        "reference paths for SPL: {} of {} episodes have one ({} with no collision-free path, left out of SPL) in {:.1} s",
        refs.iter().filter(|r| r.is_some()).count(),
        eps.len(),
        refs.iter().filter(|r| r.is_none()).count(),
        t.elapsed().as_secs_f64()
    );
    let sim_config = config.sim();
    if !(args.latency.is_finite() && (0.0..=config.actions.dt).contains(&args.latency)) {
        bail!(
            "--latency {}: must be within [0, {}] seconds (one control interval)",
            args.latency,
            config.actions.dt
        );
    }
    let limits = escape_eval::run::accel_limits(args.base_accel.as_deref(), &config.robot)
        .map_err(anyhow::Error::msg)?;
    if args.base_accel.is_some() && args.base != escape_eval::run::BaseArg::Accel {
        bail!("--base-accel is the accel base's: add --base accel");
    }
    let base = args.base.base(args.latency, limits);
    let specs = Specs::new(&sim_config)?.with_base(base);
    if base != escape_eval::run::Base::Masked {
        eprintln!("base: {base} (commands held for the interval, nothing enforcing the mask)");
    }
    for dir in [&args.mcap, &args.render].into_iter().flatten() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }

    let mut reports: Vec<MethodReport> = Vec::new();
    let mut all_results = serde_json::Map::new();
    for name in &names {
        let bar = ProgressBar::new(eps.len() as u64).with_style(
            ProgressStyle::with_template(
                "{prefix:>14} [{bar:30}] {pos}/{len} episodes {per_sec} eta {eta}  {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        bar.set_prefix(name.clone());
        let t = Instant::now();
        #[expect(clippy::expect_used, reason = "every name was parsed once above")]
        let make = || -> Box<dyn Method> {
            match policies.get(name) {
                Some((p, sampled)) => Box::new(PolicyMethod::new(name.clone(), Arc::clone(p), *sampled)),
                None if name == "guide" => Box::new(GuideMethod::new(config.guide.clone())),
                None => Box::new(Baseline::parse(name).expect("checked above")),
            }
        };
        let every = args.mcap_every.max(1);
        let outputs = (args.mcap.as_deref(), args.render.as_deref(), args.mcap_single);
        let files = EpisodeFiles::new(name, outputs, &test, &footprint, &sim_config);
        let traced = |i: usize| files.wanted() && i.is_multiple_of(every);
        let successes = std::sync::atomic::AtomicUsize::new(0);
        let on_done = |r: &escape_eval::run::EpisodeResult, trace: Option<EpisodeTrace>| {
            if r.success() {
                successes.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
            bar.inc(1);
            bar.set_message(format!("success {}", successes.load(std::sync::atomic::Ordering::Relaxed)));
            if let Some(trace) = trace {
                files.episode(r, trace);
            }
        };
        let work = Workload { specs: &specs, test: &test, worlds: &worlds, episodes: &eps };
        let mut results = evaluate(&make, &work, threads, &traced, &on_done);
        escape_eval::efficiency::attach(&mut results, &refs);
        bar.finish_and_clear();
        for e in files.finish()? {
            eprintln!("warning: not written: {e}");
        }
        let report = summarize(name, &results);
        eprintln!(
            "{name}: {} episodes in {:.1} s on {threads} thread(s), total success {:.3}, SPL {}",
            results.len(),
            t.elapsed().as_secs_f64(),
            report.total,
            report.spl.map_or("–".into(), |v| format!("{v:.3}"))
        );
        all_results.insert(name.clone(), serde_json::to_value(&results)?);
        reports.push(report);
    }

    let lidar = &config.lidar;
    let conditions = format!(
        "base {base}, lidar profile {}, noise {} m, dropout {}",
        lidar.profile.as_str(),
        lidar.noise_sigma,
        lidar.dropout
    );
    println!(
        "## Table I — success rate per category ({per_category} episodes each, eval seed {}; {conditions})\n",
        config.eval.seed
    );
    println!("{}", table_i(&reports));
    println!(
        "## SPL per category (success weighted by path length against the reference path; docs/EVALUATION.md)\n"
    );
    println!("{}", table_spl(&reports));
    println!("## Reverse share per category (of the distance driven, the part driven backwards)\n");
    println!("{}", table_reverse(&reports));
    println!("## Table II — planning, control and total success ({} episodes)\n", eps.len());
    println!("{}", table_ii(&reports));
    let json = escape_eval::report::to_json(
        &reports,
        all_results,
        config.eval.seed,
        config.scenarios.seed,
        (per_category, eps.len()),
    );
    escape_sim::files::write_atomic(&args.json, (serde_json::to_string_pretty(&json)? + "\n").as_bytes())
        .with_context(|| format!("writing {}", args.json.display()))?;
    eprintln!("wrote {}", args.json.display());
    Ok(ExitCode::SUCCESS)
}

/// Deletes the oldest `v<VERSION>.mcap` files in `dir` beyond the newest `keep` (by version).
fn prune_mcap(dir: &std::path::Path, keep: usize) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    let mut logs: Vec<(u64, PathBuf)> = entries
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let v = name.strip_prefix('v')?.strip_suffix(".mcap")?.parse().ok()?;
            Some((v, e.path()))
        })
        .collect();
    logs.sort();
    let extra = logs.len().saturating_sub(keep);
    for (_, path) in logs.into_iter().take(extra) {
        match std::fs::remove_file(&path) {
            Ok(()) => tracing::info!("deleted {} (--keep-mcap {keep})", path.display()),
            Err(e) => tracing::warn!("deleting {}: {e}", path.display()),
        }
    }
}

/// What `escape eval --follow` shows on its status port.
#[derive(Default)]
struct FollowStats {
    evaluated: AtomicU64,
    weights_rejected: AtomicU64,
    version: AtomicU64,
    /// f64 bits.
    success: AtomicU64,
    spl: AtomicU64,
    /// With --promote: versions promoted and refused, the last promoted (0: none yet), and
    /// the reference (f64 bits) a version is held to.
    promoted: AtomicU64,
    refused: AtomicU64,
    promoted_version: AtomicU64,
    reference_success: AtomicU64,
    reference_spl: AtomicU64,
}

impl FollowStats {
    fn record(&self, version: u64, success: f64, spl: f64) {
        self.evaluated.fetch_add(1, Ordering::Relaxed);
        self.version.store(version, Ordering::Relaxed);
        self.success.store(success.to_bits(), Ordering::Relaxed);
        self.spl.store(spl.to_bits(), Ordering::Relaxed);
    }
    fn counters(&self) -> Vec<(String, f64)> {
        let f = |a: &AtomicU64| f64::from_bits(a.load(Ordering::Relaxed));
        vec![
            ("versions_evaluated".into(), self.evaluated.load(Ordering::Relaxed) as f64),
            ("weights_rejected".into(), self.weights_rejected.load(Ordering::Relaxed) as f64),
            ("weights_version".into(), self.version.load(Ordering::Relaxed) as f64),
            ("success".into(), f(&self.success)),
            ("spl".into(), f(&self.spl)),
            ("gate_promoted".into(), self.promoted.load(Ordering::Relaxed) as f64),
            ("gate_refused".into(), self.refused.load(Ordering::Relaxed) as f64),
            ("gate_promoted_version".into(), self.promoted_version.load(Ordering::Relaxed) as f64),
            ("gate_reference_success".into(), f(&self.reference_success)),
            ("gate_reference_spl".into(), f(&self.reference_spl)),
        ]
    }

    fn reference(&self, r: &escape_eval::gate::Score) {
        self.reference_success.store(r.success.to_bits(), Ordering::Relaxed);
        self.reference_spl.store(r.spl.unwrap_or(f64::NAN).to_bits(), Ordering::Relaxed);
    }
}

/// The promotion gate of `escape eval --follow --promote`.
struct Promoter {
    gate: escape_eval::gate::Gate,
    rule: escape_eval::gate::Rule,
    episodes: escape_eval::gate::Episodes,
    /// The config the gate's episodes run in ([`gate_config`]).
    config: Config,
}

/// The gate judges on a noisy lidar, as safety is judged: the config's own sensor when it
/// names one (`[lidar] profile`, or noise fields of its own), else LDS-02's (1-3 cm of
/// range noise, dropouts, a rolling scan, mixed pixels).
fn gate_config(config: &Config) -> Config {
    let mut c = config.clone();
    if !c.lidar.names_a_sensor() {
        c.lidar = c.lidar.with_profile(escape_sim::config::LidarProfile::Lds02);
    }
    c
}

impl Promoter {
    /// The gate folder, its scene set (written when missing) and its baseline (the shipped
    /// checkpoint, scored when the record has none).
    fn start(
        args: &EvalArgs,
        dir: &std::path::Path,
        config: &Config,
        threads: usize,
        stats: &FollowStats,
    ) -> Result<Self> {
        let rule = escape_eval::gate::Rule { margin: args.gate_margin, min_episodes: args.gate_min_episodes };
        rule.validate()?;
        if args.gate_per_group == 0 {
            bail!("--gate-per-group must be at least 1");
        }
        let gate = escape_eval::gate::Gate::create(dir)?;
        let scenes = match &args.gate_scenarios {
            Some(s) => s.clone(),
            None => {
                let s = dir.join("scenes");
                if !s.exists() {
                    tracing::info!("gate: writing the gate set into {}", s.display());
                    let tmp = dir.join("scenes.partial");
                    let _ = std::fs::remove_dir_all(&tmp);
                    crate::scenarios::write_families(
                        config,
                        &escape_sim::scenario::families::Family::GATE,
                        args.gate_per_group,
                        crate::scenarios::Set::Gate,
                        &tmp,
                        threads,
                    )?;
                    std::fs::rename(&tmp, &s)
                        .with_context(|| format!("moving the gate set to {}", s.display()))?;
                }
                s
            }
        };
        let limits = escape_sim::base::Limits::from_config(&config.robot);
        let base = escape_eval::run::Base::Accel { latency: escape_serve::DEFAULT_HOLD_LATENCY, limits };
        let episodes = escape_eval::gate::Episodes {
            scenes,
            per_group: args.gate_per_group,
            temperature: escape_serve::DEFAULT_TEMPERATURE,
            base,
        };
        let p = Self { gate, rule, episodes, config: gate_config(config) };
        let (records, unreadable) = p.gate.read()?;
        if unreadable > 0 {
            tracing::warn!(
                "gate: {unreadable} line(s) of {} do not read (cut short by a crash): left out",
                escape_eval::gate::RECORD
            );
        }
        if !records.iter().any(|r| r.kind == escape_eval::gate::Kind::Baseline) {
            let policy = escape_serve::embedded_policy(config)?;
            let (score, set) = p.score(&policy, escape_serve::EMBEDDED_WEIGHTS, threads)?;
            tracing::info!(
                "gate: the shipped checkpoint ({}, version {}) on {set}: success {:.3}, SPL {}, {} collision(s) in {} episodes",
                escape_serve::EMBEDDED_NAME,
                score.version,
                score.success,
                score.spl.map_or("–".into(), |v| format!("{v:.3}")),
                score.collisions,
                score.episodes
            );
            p.gate.baseline(score, &set)?;
        }
        let records = p.gate.records()?;
        if let Some(r) = escape_eval::gate::reference(&records) {
            stats.reference(&r);
        }
        let promoted: Vec<_> =
            records.iter().filter(|r| r.kind == escape_eval::gate::Kind::Promoted).collect();
        stats.promoted.store(promoted.len() as u64, Ordering::Relaxed);
        stats.refused.store(
            records.iter().filter(|r| r.kind == escape_eval::gate::Kind::Refused).count() as u64,
            Ordering::Relaxed,
        );
        if let Some(last) = promoted.last() {
            stats.promoted_version.store(last.score.version, Ordering::Relaxed);
        }
        Ok(p)
    }

    fn score(
        &self,
        policy: &escape_policy::PolicyConfig,
        bytes: &[u8],
        threads: usize,
    ) -> Result<(escape_eval::gate::Score, String)> {
        escape_eval::policy::gate_score(&self.config, policy, bytes, &self.episodes, threads)
    }

    /// Scores and judges one version; the record's line.
    fn judge(
        &self,
        policy: &escape_policy::PolicyConfig,
        bytes: &[u8],
        threads: usize,
        stats: &FollowStats,
    ) -> Result<escape_eval::gate::Record> {
        let (score, set) = self.score(policy, bytes, threads)?;
        let escape_eval::gate::Judged { record: r, reference } =
            self.gate.judge(&self.rule, bytes, score, &set)?;
        let s = &r.score;
        let figures = format!(
            "success {:.3}, SPL {}, {} collision(s) in {} episodes",
            s.success,
            s.spl.map_or("–".into(), |v| format!("{v:.3}")),
            s.collisions,
            s.episodes
        );
        match &r.reason {
            None => {
                stats.promoted.fetch_add(1, Ordering::Relaxed);
                stats.promoted_version.store(s.version, Ordering::Relaxed);
                tracing::info!(
                    "gate: version {} promoted ({figures}): {}",
                    s.version,
                    self.gate.weights(s.version).display()
                );
            }
            Some(why) => {
                stats.refused.fetch_add(1, Ordering::Relaxed);
                tracing::info!("gate: version {} refused ({figures}): {why}", s.version);
            }
        }
        stats.reference(&reference);
        Ok(r)
    }
}

/// `escape eval --promote DIR --checkpoint W...`: the gate's verdict on each weights file,
/// in order (a model trained elsewhere, before robots get it). Exit status 0 when every
/// one was promoted, 3 when one was refused.
fn promote(args: &EvalArgs, dir: &std::path::Path, config: &Config) -> Result<ExitCode> {
    escape_proto::service::init_logs();
    if args.checkpoint.is_empty() {
        bail!("--promote without --follow judges weights files: give them with --checkpoint");
    }
    let threads = if args.threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        args.threads
    };
    let stats = FollowStats::default();
    let gate = Promoter::start(args, dir, config, threads, &stats)?;
    let mut refused = false;
    for path in &args.checkpoint {
        let path = if path.is_dir() { path.join("actor.weights") } else { path.clone() };
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let policy = match escape_config::policy_beside(&path, config)? {
            Some((policy, _)) => policy,
            None => escape_config::policy_for(config, args.method)?,
        };
        let r = gate.judge(&policy, &bytes, threads, &stats).with_context(|| path.display().to_string())?;
        let verdict = r.reason.as_deref().map_or("promoted".to_string(), |why| format!("refused: {why}"));
        println!("{}: version {} {verdict}", path.display(), r.score.version);
        refused |= r.reason.is_some();
    }
    Ok(if refused { ExitCode::from(3) } else { ExitCode::SUCCESS })
}

/// `escape eval --follow ADDR`: evaluates each newest version the learner publishes.
fn follow(args: &EvalArgs, addr: &str, config: &Config) -> Result<ExitCode> {
    use std::io::Write;
    escape_proto::service::init_logs();
    let policy = escape_config::policy_for(config, args.method)?;
    let per = args.per_category.unwrap_or(20);
    let threads = if args.threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        args.threads
    };
    let new = !args.follow_csv.exists();
    let mut csv = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&args.follow_csv)
        .with_context(|| format!("opening {}", args.follow_csv.display()))?;
    if new {
        writeln!(csv, "unix_seconds,weights_version,simple,N,N+C,N+C+S,N+C+S+L,total,spl")?;
    }
    println!(
        "| weights version | simple | N | N+C | N+C+S | N+C+S+L | total | SPL |\n|---|---|---|---|---|---|---|---|"
    );
    let stats = std::sync::Arc::new(FollowStats::default());
    if args.promote.is_none() && args.gate_scenarios.is_some() {
        bail!("--gate-scenarios is the gate's: add --promote DIR");
    }
    escape_proto::service::runtime()?.block_on(async move {
        let shutdown = escape_proto::service::Shutdown::new();
        shutdown.on_signals();
        if let Some(l) = &args.listen {
            let a = escape_proto::service::parse_listen(l).map_err(|e| anyhow::anyhow!("--listen: {e}"))?;
            let listener =
                tokio::net::TcpListener::bind(a).await.with_context(|| format!("--listen: binding {a}"))?;
            let s = std::sync::Arc::clone(&stats);
            escape_proto::service::spawn_health_status(
                listener,
                "evaluator",
                std::sync::Arc::new(move || s.counters()),
                shutdown.clone(),
            )
            .await;
            tracing::info!("evaluator: health and status on {a}");
        }
        // The gate starts once health answers (its set and the shipped checkpoint's baseline
        // take a minute or so the first time).
        let promoter = match &args.promote {
            Some(dir) => Some(std::sync::Arc::new(tokio::task::block_in_place(|| {
                Promoter::start(args, dir, config, threads, &stats)
            })?)),
            None => None,
        };
        let (tx, mut rx) = tokio::sync::watch::channel(None);
        let (url, stop) = (escape_proto::service::endpoint_url(addr), shutdown.clone());
        tokio::spawn(async move {
            if let Some(why) = escape_proto::service::follow_weights(&url, (0, 0), &tx, &stop, |_| {}).await {
                tracing::error!("{why}");
                stop.trigger();
            }
        });
        let mut last = None;
        loop {
            tokio::select! {
                r = rx.changed() => if r.is_err() { break },
                _ = shutdown.wait() => break,
            }
            let Some(w) = rx.borrow_and_update().clone() else { continue };
            if last.is_some_and(|v| w.version <= v) {
                if last != Some(w.version) {
                    stats.weights_rejected.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(
                        "weights version {} is older than version {} evaluated already: skipped",
                        w.version,
                        last.unwrap_or(0)
                    );
                }
                continue;
            }
            let (config, policy, mcap) = (config.clone(), policy.clone(), args.mcap.clone());
            let (keep, version) = (args.keep_mcap, w.version);
            let (gate, s) = (promoter.clone(), std::sync::Arc::clone(&stats));
            let (q, judged) = tokio::task::spawn_blocking(move || {
                let q = eval_weights(&config, &policy, &w.data, per, threads, mcap.as_deref());
                if let (Some(dir), true) = (mcap.as_deref(), keep > 0) {
                    prune_mcap(dir, keep);
                }
                // Weights that load are judged by the gate too.
                let judged = match (&gate, &q) {
                    (Some(g), Ok(_)) => Some(g.judge(&policy, &w.data, threads, &s)),
                    _ => None,
                };
                (q, judged)
            })
            .await?;
            if let Some(Err(e)) = judged {
                // The gate folder cannot be written or was scored on another set: nothing
                // can be promoted, so the evaluator stops and says why.
                return Err(e.context(format!("gate: version {version}")));
            }
            let q = match q {
                Ok(q) => q,
                Err(e) => {
                    // Weights that do not load (corrupt, not finite): said, not evaluated, and
                    // the follower goes on with the next version.
                    tracing::error!("weights version {version} not evaluated: {e:#}");
                    stats.weights_rejected.fetch_add(1, Ordering::Relaxed);
                    continue;
                }
            };
            last = Some(version);
            let (version, total, spl) = (q.version, q.total(), q.spl.unwrap_or(f64::NAN));
            stats.record(version, total, spl);
            let cells: Vec<String> = q.rates.iter().map(|r| format!("{r:.3}")).collect();
            println!("| {version} | {} | **{total:.3}** | {spl:.3} |", cells.join(" | "));
            let now =
                std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
            writeln!(csv, "{now},{version},{},{total:.4},{spl:.4}", cells.join(","))?;
            csv.flush()?;
        }
        Ok(ExitCode::SUCCESS)
    })
}

#[cfg(test)]
mod tests {
    /// The follower's MCAP folder keeps the newest N logs by version (not by name: v10 is
    /// newer than v9), and leaves other files alone.
    #[test]
    fn prune_mcap_keeps_the_newest_versions() {
        let dir = tempfile::tempdir().unwrap();
        for v in [3, 9, 10, 120, 7] {
            std::fs::write(dir.path().join(format!("v{v}.mcap")), b"x").unwrap();
        }
        std::fs::write(dir.path().join("follow.csv"), b"x").unwrap();
        super::prune_mcap(dir.path(), 3);
        let mut left: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        left.sort();
        assert_eq!(left, ["follow.csv", "v10.mcap", "v120.mcap", "v9.mcap"]);
    }
}
