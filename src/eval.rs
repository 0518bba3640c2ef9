//! `escape eval`: run methods on the fixed test set, print Tables I and II as Markdown,
//! write them as JSON, and log episodes to MCAP.

use crate::config::Config;
use anyhow::{Context, Result, bail};
use escape_eval::episodes::episodes;
use escape_eval::method::{Baseline, GuideMethod, Method};
use escape_eval::report::{MethodReport, summarize, table_i, table_ii};
use escape_eval::run::{EpisodeTrace, Specs, Workload, evaluate};
use escape_sim::scenario::sets::{self, SetName};
use escape_sim::{ActionSet, Footprint, World};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::{Arc, Mutex};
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
    /// Evaluate the scenario files in this folder (and its sub-folders) instead of the
    /// generated test set: a row per family — a file's `family` field, else its category,
    /// else its sub-folder (hand-made and imported scenes need neither). A folder written by
    /// `escape scenarios generate` reads as its test set; `escape scenarios suite` writes the
    /// out-of-distribution suite.
    #[arg(long, value_name = "DIR")]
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
    /// With --follow: the method the learner trains (ours, sac-am, sac-hy, sac).
    #[arg(long, default_value = "ours")]
    pub method: escape_policy::Method,
}

/// How `escape eval` runs trained policies.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum PolicyMode {
    Greedy,
    Sample,
    Both,
}

/// A trained actor as an evaluation method, on the observation alone: greedy, or (with
/// `sample`) drawing from its distribution with an RNG seeded by the episode.
struct PolicyMethod {
    name: String,
    policy: Arc<escape_policy::inference::Policy>,
    /// Sampling temperature; None: greedy.
    sample: Option<f32>,
    rng: rand_chacha::ChaCha8Rng,
}

impl PolicyMethod {
    fn new(name: String, policy: Arc<escape_policy::inference::Policy>, sample: Option<f32>) -> Self {
        Self { name, policy, sample, rng: rand::SeedableRng::seed_from_u64(0) }
    }
}

impl Method for PolicyMethod {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn begin(&mut self, ctx: &escape_eval::method::EpisodeContext<'_>) -> Option<bool> {
        use rand::SeedableRng;
        self.rng = rand_chacha::ChaCha8Rng::seed_from_u64(ctx.seed ^ 0x5a3d_1e2f);
        None
    }

    fn act(&mut self, _env: &escape_sim::Env, o: &escape_sim::Observation) -> usize {
        let t = self.sample.unwrap_or(1.0);
        let rng = self.sample.is_some().then_some(&mut self.rng);
        self.policy
            .act_batch_tempered(&o.lidar, &o.target, &o.mask, 1, rng, t)
            .map(|d| d[0].action)
            .unwrap_or(0)
    }

    fn enforce_mask(&self) -> bool {
        self.policy.config.masking
    }
}

/// The actor weights at `path` as a policy, its network config from the run's `config.toml`
/// beside the weights when there is one (see [`crate::learner::policy_beside`]), so that runs
/// of different methods are evaluated in one table; otherwise from the config in effect.
fn load_policy(path: &std::path::Path, config: &Config) -> Result<escape_policy::inference::Policy> {
    let sidecar = crate::learner::policy_beside(path, config)?;
    let shape = crate::learner::shape_of(config);
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let policy_config = sidecar.as_ref().map_or_else(|| config.policy.clone(), |(p, _)| p.clone());
    let (policy, _version) = escape_policy::inference::Policy::from_weights(&bytes, policy_config, shape)
        .with_context(|| match &sidecar {
            Some((_, file)) => format!("{} (network config from {})", path.display(), file.display()),
            None => format!(
                "{} (network config from the config in effect; no config.toml beside it)",
                path.display()
            ),
        })?;
    Ok(policy)
}

/// A quick greedy evaluation of the weights at `path` (`policy` is the network's config) on
/// `per_category` episodes per category of the test set, on one thread: (weights version,
/// success rate per category in Table I's order).
pub fn quick_eval(
    config: &Config,
    policy: &escape_policy::PolicyConfig,
    path: &std::path::Path,
    per_category: usize,
) -> Result<(u64, Vec<f64>)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    eval_weights(config, policy, &bytes, per_category, 1, None)
}

/// Greedy success per category (Table I's order) of actor weights `bytes`, and their version.
/// With `mcap`, the first episode of each category is logged to `<mcap>/v<version>.mcap`
/// (Foxglove), so that a follower leaves a log per evaluated version.
pub fn eval_weights(
    config: &Config,
    policy: &escape_policy::PolicyConfig,
    bytes: &[u8],
    per_category: usize,
    threads: usize,
    mcap: Option<&std::path::Path>,
) -> Result<(u64, Vec<f64>)> {
    let actions = ActionSet::new(&config.robot, &config.actions);
    let footprint = Footprint::from_config(&config.robot);
    let shape = crate::learner::shape_of(config);
    let (p, version) = escape_policy::inference::Policy::from_weights(bytes, policy.clone(), shape)?;
    let p = Arc::new(p);
    let test: Vec<_> =
        sets::generate_set(SetName::Test, &config.robot, &config.actions, &config.scenarios, 1, &|_| {})
            .into_iter()
            .map(|g| g.scenario)
            .collect();
    let worlds: Vec<Arc<World>> = test.iter().map(|s| s.world().map(Arc::new)).collect::<Result<_, _>>()?;
    let eps = episodes(&test, per_category, config.eval.seed, &actions, &footprint);
    let specs = Specs::new(&config.sim())?;
    let make = || -> Box<dyn Method> { Box::new(PolicyMethod::new("policy".into(), Arc::clone(&p), None)) };
    let work = Workload { specs: &specs, test: &test, worlds: &worlds, episodes: &eps };
    let traces: Mutex<Vec<EpisodeTrace>> = Mutex::new(Vec::new());
    let traced = |i: usize| mcap.is_some() && i.is_multiple_of(per_category.max(1));
    let keep = |_: &escape_eval::run::EpisodeResult, t: Option<EpisodeTrace>| {
        if let Some(t) = t {
            traces.lock().unwrap_or_else(|p| p.into_inner()).push(t);
        }
    };
    let results = evaluate(&make, &work, threads, &traced, &keep);
    if let Some(dir) = mcap {
        let mut traces = traces.into_inner().unwrap_or_else(|p| p.into_inner());
        traces.sort_by_key(|t| t.result.episode);
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join(format!("v{version}.mcap"));
        escape_eval::mcap_log::write_episodes(&path, &test, &traces, &footprint, &config.sim())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let rates = escape_sim::scenario::Category::ALL
        .iter()
        .map(|c| {
            let of: Vec<_> = results.iter().filter(|r| test[r.scenario].category == Some(*c)).collect();
            of.iter().filter(|r| r.success()).count() as f64 / of.len().max(1) as f64
        })
        .collect();
    Ok((version, rates))
}

fn method_names(args: &EvalArgs) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for m in &args.methods {
        let m = m.trim();
        if m == "baselines" {
            out.extend(Baseline::paper_set());
        } else if m == "guide" || Baseline::parse(m).is_some() {
            out.push(m.to_string());
        } else {
            bail!(
                "unknown method {m:?}: use ros-nav@R, rrt@R (R in metres, e.g. ros-nav@0.20), baselines or guide"
            );
        }
    }
    Ok(out)
}

pub fn run(args: &EvalArgs, config: &Config) -> Result<ExitCode> {
    if let Some(addr) = &args.follow {
        return follow(args, addr, config);
    }
    // No --methods: the baselines, or with --checkpoint just the policies.
    let mut names = if args.methods.is_empty() {
        if args.checkpoint.is_empty() { Baseline::paper_set() } else { Vec::new() }
    } else {
        method_names(args)?
    };
    // Column name -> (policy, sampled).
    let mut policies = std::collections::BTreeMap::new();
    for p in &args.checkpoint {
        let run = p
            .parent()
            .and_then(|d| d.file_name())
            .map_or_else(|| p.display().to_string(), |d| d.to_string_lossy().into_owned());
        let policy = Arc::new(load_policy(p, config)?);
        let mut modes: Vec<Option<f32>> = Vec::new();
        if matches!(args.policy_mode, PolicyMode::Greedy | PolicyMode::Both) {
            modes.push(None);
        }
        if matches!(args.policy_mode, PolicyMode::Sample | PolicyMode::Both) {
            for &t in &args.temperature {
                if !(t.is_finite() && t > 0.0) {
                    bail!("--temperature {t}: each temperature must be finite and above 0");
                }
                modes.push(Some(t));
            }
        }
        for sampled in modes {
            let name = match sampled {
                None => format!("policy:{run}"),
                Some(1.0) => format!("sampled:{run}"),
                Some(t) => format!("sampled@{t}:{run}"),
            };
            policies.insert(name.clone(), (Arc::clone(&policy), sampled));
            names.push(name);
        }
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
    let test = match &args.scenarios {
        Some(dir) => {
            let s = sets::load_dir(dir, &footprint)?;
            if s.is_empty() {
                bail!("{}: no scenario files (*.json) in this folder or its sub-folders", dir.display());
            }
            s
        }
        None => {
            let t = Instant::now();
            let g = sets::generate_set(
                SetName::Test,
                &config.robot,
                &config.actions,
                &config.scenarios,
                threads,
                &|_| {},
            );
            eprintln!(
                "generated the test set ({} scenarios, seed {}) in {:.1} s",
                g.len(),
                config.scenarios.seed,
                t.elapsed().as_secs_f64()
            );
            g.into_iter().map(|g| g.scenario).collect()
        }
    };
    let worlds: Vec<Arc<World>> = test
        .iter()
        .map(|s| s.world().map(Arc::new))
        .collect::<Result<_, _>>()
        .context("a test scenario's obstacles")?;
    let eps = episodes(&test, per_category, config.eval.seed, &actions, &footprint);
    let sim_config = config.sim();
    let specs = Specs::new(&sim_config)?;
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
            .expect("valid template")
            .progress_chars("=> "),
        );
        bar.set_prefix(name.clone());
        let t = Instant::now();
        let make = || -> Box<dyn Method> {
            match policies.get(name) {
                Some((p, sampled)) => Box::new(PolicyMethod::new(name.clone(), Arc::clone(p), *sampled)),
                None if name == "guide" => Box::new(GuideMethod::new(config.guide.clone())),
                None => Box::new(Baseline::parse(name).expect("checked above")),
            }
        };
        let every = args.mcap_every.max(1);
        let traced = |i: usize| (args.mcap.is_some() || args.render.is_some()) && i.is_multiple_of(every);
        let kept: Mutex<Vec<EpisodeTrace>> = Mutex::new(Vec::new());
        let errors: Mutex<Vec<String>> = Mutex::new(Vec::new());
        let successes = std::sync::atomic::AtomicUsize::new(0);
        let on_done = |r: &escape_eval::run::EpisodeResult, trace: Option<EpisodeTrace>| {
            if r.success() {
                successes.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
            bar.inc(1);
            bar.set_message(format!("success {}", successes.load(std::sync::atomic::Ordering::Relaxed)));
            if let (Some(trace), Some(dir)) = (&trace, &args.render) {
                let path = dir.join(format!("{}-episode-{:04}.png", name.replace('@', "-"), r.episode));
                let mut s = test[r.scenario].clone();
                s.start = trace.start;
                s.target = trace.target;
                let poses: Vec<_> =
                    std::iter::once(trace.start).chain(trace.steps.iter().map(|st| st.pose)).collect();
                if let Err(e) = crate::render::render_episode(
                    &s,
                    &footprint,
                    &poses,
                    trace.planned_path.as_deref(),
                    &path,
                ) {
                    errors
                        .lock()
                        .expect("no panics under the lock")
                        .push(format!("{}: {e:#}", path.display()));
                }
            }
            if let (Some(trace), Some(dir)) = (trace, &args.mcap) {
                if args.mcap_single {
                    kept.lock().expect("no panics under the lock").push(trace);
                } else {
                    let path = dir.join(format!("{}-episode-{:04}.mcap", name.replace('@', "-"), r.episode));
                    if let Err(e) =
                        escape_eval::mcap_log::write_episodes(&path, &test, &[trace], &footprint, &sim_config)
                    {
                        errors
                            .lock()
                            .expect("no panics under the lock")
                            .push(format!("{}: {e}", path.display()));
                    }
                }
            }
        };
        let work = Workload { specs: &specs, test: &test, worlds: &worlds, episodes: &eps };
        let results = evaluate(&make, &work, threads, &traced, &on_done);
        bar.finish_and_clear();
        if let Some(dir) = &args.mcap
            && args.mcap_single
        {
            let mut traces = kept.into_inner().expect("threads joined");
            traces.sort_by_key(|t| t.result.episode);
            let path = dir.join(format!("{}.mcap", name.replace('@', "-")));
            escape_eval::mcap_log::write_episodes(&path, &test, &traces, &footprint, &sim_config)
                .with_context(|| format!("writing {}", path.display()))?;
        }
        for e in errors.into_inner().expect("threads joined") {
            eprintln!("warning: not written: {e}");
        }
        let report = summarize(name, &results);
        eprintln!(
            "{name}: {} episodes in {:.1} s on {threads} thread(s), total success {:.3}",
            results.len(),
            t.elapsed().as_secs_f64(),
            report.total
        );
        all_results.insert(name.clone(), serde_json::to_value(&results)?);
        reports.push(report);
    }

    println!(
        "## Table I — success rate per category ({per_category} episodes each, eval seed {})\n",
        config.eval.seed
    );
    println!("{}", table_i(&reports));
    println!("## Table II — planning, control and total success ({} episodes)\n", eps.len());
    println!("{}", table_ii(&reports));
    let json = serde_json::json!({
        "format": "escape-eval",
        "version": 1,
        "eval_seed": config.eval.seed,
        "scenario_seed": config.scenarios.seed,
        "per_category": per_category,
        "episodes": eps.len(),
        "methods": reports,
        "results": all_results,
    });
    escape_sim::scenario::write_atomic(&args.json, (serde_json::to_string_pretty(&json)? + "\n").as_bytes())
        .with_context(|| format!("writing {}", args.json.display()))?;
    eprintln!("wrote {}", args.json.display());
    Ok(ExitCode::SUCCESS)
}

/// `escape eval --follow ADDR`: evaluates each newest version the learner publishes.
fn follow(args: &EvalArgs, addr: &str, config: &Config) -> Result<ExitCode> {
    use std::io::Write;
    use tokio_stream::StreamExt;
    escape_proto::service::init_logs();
    let policy = crate::learner::policy_for(config, args.method)?;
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
        writeln!(csv, "unix_seconds,weights_version,simple,N,N+C,N+C+S,N+C+S+L,total")?;
    }
    println!(
        "| weights version | simple | N | N+C | N+C+S | N+C+S+L | total |\n|---|---|---|---|---|---|---|"
    );
    escape_proto::service::runtime()?.block_on(async move {
        let shutdown = escape_proto::service::Shutdown::new();
        shutdown.on_signals();
        let (tx, mut rx) = tokio::sync::watch::channel::<Option<escape_proto::v1::Weights>>(None);
        let (url, stop) = (addr.to_string(), shutdown.clone());
        tokio::spawn(async move {
            let mut backoff = escape_proto::service::Backoff::default();
            while !stop.is_triggered() {
                let attempt = async {
                    let ch = escape_proto::service::endpoint(&url)?.connect().await?;
                    let mut c = escape_proto::v1::learner_client::LearnerClient::new(ch)
                        .max_decoding_message_size(escape_proto::service::MAX_MESSAGE_BYTES);
                    Ok::<_, anyhow::Error>(
                        c.watch_weights(escape_proto::v1::WatchRequest {
                            after_version: 0,
                            ..Default::default()
                        })
                        .await?
                        .into_inner(),
                    )
                };
                match attempt.await {
                    Ok(mut s) => {
                        backoff.reset();
                        while let Some(Ok(w)) = s.next().await {
                            let _ = tx.send(Some(w));
                        }
                    }
                    Err(e) => tracing::warn!("learner {url}: {e:#}; retrying"),
                }
                tokio::time::sleep(backoff.next_delay()).await;
            }
        });
        let mut last = None;
        loop {
            tokio::select! {
                r = rx.changed() => if r.is_err() { break },
                _ = shutdown.wait() => break,
            }
            let Some(w) = rx.borrow_and_update().clone() else { continue };
            if last == Some(w.version) {
                continue;
            }
            last = Some(w.version);
            let (config, policy, mcap) = (config.clone(), policy.clone(), args.mcap.clone());
            let (version, rates) = tokio::task::spawn_blocking(move || {
                eval_weights(&config, &policy, &w.data, per, threads, mcap.as_deref())
            })
            .await??;
            let total = rates.iter().sum::<f64>() / rates.len().max(1) as f64;
            let cells: Vec<String> = rates.iter().map(|r| format!("{r:.3}")).collect();
            println!("| {version} | {} | **{total:.3}** |", cells.join(" | "));
            let now =
                std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
            writeln!(csv, "{now},{version},{},{total:.4}", cells.join(","))?;
            csv.flush()?;
        }
        Ok(ExitCode::SUCCESS)
    })
}
