//! `escape eval`'s tables: methods (baselines, the A* guide, trained policies) on the
//! fixed test set or a folder of scenario files, in parallel, with a progress bar per
//! method; Tables I and II, SPL and the reverse share printed as Markdown; the whole
//! report written as JSON; episodes logged to MCAP and drawn as pictures on request.

use crate::episodes::episodes;
use crate::files::EpisodeFiles;
use crate::method::{Baseline, GuideMethod, Method};
use crate::policy::{Column, PolicyMethod};
use crate::report::{MethodReport, summarize, table_i, table_ii, table_reverse, table_spl};
use crate::run::{EpisodeTrace, Specs, Workload, evaluate};
use anyhow::{Context, Result, bail};
use escape_config::Config;
use escape_sim::{ActionSet, Footprint};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

/// What to evaluate, on what, and where the results go (`escape eval`'s flags, as values).
pub struct Tables {
    /// Baselines by name (and `guide`), in column order; the policies follow.
    pub names: Vec<String>,
    /// Trained policies as columns ([`crate::policy::columns`]).
    pub policies: Vec<Column>,
    /// Threads (0: every core).
    pub threads: usize,
    pub per_category: usize,
    /// Scenario files to run on instead of the test set.
    pub scenarios: Option<PathBuf>,
    /// The base, its hold latency (s) and its acceleration limits (`--base-accel`).
    pub base: (crate::run::BaseArg, f32, Option<String>),
    pub mcap: Option<PathBuf>,
    pub render: Option<PathBuf>,
    /// Every this many episodes is logged.
    pub mcap_every: usize,
    /// One MCAP file for all the episodes of a method.
    pub mcap_single: bool,
    pub json: PathBuf,
}

/// Runs `args`, prints the tables and writes the JSON report.
pub fn run(args: &Tables, config: &Config) -> Result<()> {
    let mut names = args.names.clone();
    // Column name -> (policy, sampled).
    let mut policies = std::collections::BTreeMap::new();
    for (name, policy, t) in args.policies.iter().cloned() {
        names.push(name.clone());
        policies.insert(name, (policy, t));
    }
    let threads = crate::run::threads_or_all(args.threads);
    let per_category = args.per_category;
    let (base_arg, latency, base_accel) = (&args.base.0, args.base.1, args.base.2.as_deref());
    if per_category == 0 {
        bail!("--per-category must be at least 1");
    }
    let footprint = Footprint::from_config(&config.robot);
    let actions = ActionSet::new(&config.robot, &config.actions);
    let t = Instant::now();
    let (test, worlds) = crate::episodes::test_set(config, args.scenarios.as_deref(), threads)?;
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
    let refs = crate::efficiency::references(&test, &worlds, &eps, &footprint, step_length, threads);
    eprintln!(
        "reference paths for SPL: {} of {} episodes have one ({} with no collision-free path, left out of SPL) in {:.1} s",
        refs.iter().filter(|r| r.is_some()).count(),
        eps.len(),
        refs.iter().filter(|r| r.is_none()).count(),
        t.elapsed().as_secs_f64()
    );
    let sim_config = config.sim();
    if !(latency.is_finite() && (0.0..=config.actions.dt).contains(&latency)) {
        bail!(
            "--latency {}: must be within [0, {}] seconds (one control interval)",
            latency,
            config.actions.dt
        );
    }
    let limits = crate::run::accel_limits(base_accel, &config.robot)?;
    if base_accel.is_some() && *base_arg != crate::run::BaseArg::Accel {
        bail!("--base-accel is the accel base's: add --base accel");
    }
    let base = base_arg.base(latency, limits);
    let specs = Specs::new(&sim_config)?.with_base(base);
    if base != crate::run::Base::Masked {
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
        let on_done = |r: &crate::run::EpisodeResult, trace: Option<EpisodeTrace>| {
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
        crate::efficiency::attach(&mut results, &refs);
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
    let json = crate::report::to_json(
        &reports,
        all_results,
        config.eval.seed,
        config.scenarios.seed,
        (per_category, eps.len()),
    );
    escape_sim::files::write_atomic(&args.json, (serde_json::to_string_pretty(&json)? + "\n").as_bytes())
        .with_context(|| format!("writing {}", args.json.display()))?;
    eprintln!("wrote {}", args.json.display());
    Ok(())
}
