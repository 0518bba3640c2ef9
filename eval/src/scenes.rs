//! Scene sets written to folders: the fixed training and test sets of `escape scenarios
//! generate` ([`generate_sets`]) and the scenes of the procedural families
//! ([`write_families`]: the training families, the suite, the narrow passages, the
//! validation family, the promotion gate's set), each from seeds of its own.

use anyhow::{Context, Result, bail};
use escape_config::Config;
use escape_sim::scenario::families::Family;
use escape_sim::scenario::sets::{self, SetName};
use escape_sim::scenario::{Category, Scenario};
use escape_sim::{Footprint, Pose};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Which seeds a set of family scenes is drawn from: no two share one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Set {
    Training,
    Suite,
    Validation,
    Gate,
}

/// Writes `count` scenes of each family under `out/<family>/`, drawn from `set`'s seeds,
/// on `threads` threads (0: every core), a line per family.
pub fn write_families(
    config: &Config,
    families: &[escape_sim::scenario::families::Family],
    count: usize,
    set: Set,
    out: &Path,
    threads: usize,
) -> Result<()> {
    use escape_sim::scenario::families::{
        Configs, GATE_SALT, SUITE_SALT, TRAIN_SALT, VALIDATION_SALT, family_set,
    };
    if count == 0 {
        bail!("--count must be at least 1");
    }
    let threads = crate::run::threads_or_all(threads);
    let salt = match set {
        Set::Training => TRAIN_SALT,
        Set::Suite => SUITE_SALT,
        Set::Validation => VALIDATION_SALT,
        Set::Gate => GATE_SALT,
    };
    let t = Instant::now();
    for f in families {
        let dir = out.join(f.as_str());
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let configs =
            Configs { robot: &config.robot, actions: &config.actions, scenarios: &config.scenarios };
        let scenes = family_set(*f, config.families.seed, salt, count, configs, threads)?;
        for s in &scenes {
            s.save(&dir.join(format!("{}.json", s.name)))?;
        }
        let held = if Family::VALIDATION.contains(f) {
            " (validation: never trained on, never chosen by)"
        } else if f.held_out() {
            " (held out: never trained on)"
        } else {
            ""
        };
        eprintln!("{:>8}: {} scenes in {}{held}", f.as_str(), scenes.len(), dir.display());
        if scenes.len() < count {
            eprintln!(
                "warning: {}: {} of {count} scenes could not be generated",
                f.as_str(),
                count - scenes.len()
            );
        }
    }
    eprintln!("done in {:.1} s (families seed {})", t.elapsed().as_secs_f64(), config.families.seed);
    Ok(())
}

/// Generates the fixed training and test sets (`sets`, from `scenarios.seed`) into `out`,
/// with a progress bar, per-category statistics and `manifest.json`; an error when a
/// scenario did not reach its category's labels.
pub fn generate_sets(config: &Config, out: &Path, sets: &[SetName], threads: usize) -> Result<()> {
    let threads = crate::run::threads_or_all(threads);
    let cfg = &config.scenarios;
    let mut manifest = serde_json::Map::new();
    manifest.insert("format".into(), "escape-scenario-sets".into());
    manifest.insert("version".into(), 1.into());
    manifest.insert("seed".into(), cfg.seed.into());
    let mut failures = 0;
    for &set in sets {
        let count = set.count(cfg);
        if count == 0 {
            continue;
        }
        let bar = ProgressBar::new(count as u64).with_style(
            ProgressStyle::with_template("{prefix:>6} [{bar:40}] {pos}/{len} scenarios {per_sec} eta {eta}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        bar.set_prefix(set.as_str());
        let t = Instant::now();
        let members = sets::generate_set(set, &config.robot, &config.actions, cfg, threads, &|_| bar.inc(1));
        bar.finish_and_clear();
        let secs = t.elapsed().as_secs_f64();
        sets::write_set(out, set, &members)?;

        let st = sets::SetStats::of(&members);
        for (name, labels, attempts) in &st.mismatched {
            eprintln!("warning: {name} still has labels {labels} after {attempts} attempts");
        }
        failures += st.mismatched.len();
        let (first, attempts) = st.totals();
        println!(
            "{}: {count} scenarios in {secs:.1} s on {threads} thread(s) ({:.1} ms each, {attempts} generated), \
             written to {}",
            set.as_str(),
            1e3 * secs * threads as f64 / attempts as f64,
            out.join(set.as_str()).display()
        );
        println!(
            "  first-attempt agreement of requested category and classifier labels: {first}/{count} ({:.1}%)",
            100.0 * first as f64 / count as f64
        );
        for (c, ok, n, a) in &st.per {
            println!(
                "    {:8} {ok:4}/{n:<4} first try, {:.2} attempts on average",
                c.as_str(),
                *a as f64 / *n as f64
            );
        }
        manifest.insert(set.as_str().into(), st.manifest(count));
    }
    let text = serde_json::to_string_pretty(&serde_json::Value::Object(manifest))? + "\n";
    escape_sim::files::write_atomic(&out.join("manifest.json"), text.as_bytes())?;
    if failures > 0 {
        bail!("{failures} scenario(s) did not reach their category's labels within scenarios.max_attempts");
    }
    Ok(())
}

/// The walk-first families `escape scenarios families` writes by default (every one but the
/// corridors, which are `scenarios generate`'s), or those named in `names`.
pub fn named_families(names: &[String]) -> Result<Vec<Family>> {
    if names.is_empty() {
        return Ok(Family::TRAINING
            .into_iter()
            .chain(Family::HELD_OUT)
            .chain(Family::VALIDATION)
            .filter(|f| *f != Family::Corridor)
            .collect());
    }
    names
        .iter()
        .map(|f| {
            Family::parse(f).filter(|f| *f != Family::Corridor).with_context(|| {
                format!(
                    "unknown family {f:?}: one of room, clutter, pocket, deadend, ring, mix, partition, dining, chairs, slot, doorway, bed, dense, maze (the corridors are `scenarios generate`)"
                )
            })
        })
        .collect()
}

/// `escape scenarios sample`: one scene of `category` from `seed`, written to `out`.
pub fn sample(config: &Config, category: &str, seed: u64, out: &Path) -> Result<()> {
    let c = Category::parse(category)
        .with_context(|| format!("unknown category {category:?}: one of simple, N, N+C, N+C+S, N+C+S+L"))?;
    let s =
        escape_sim::scenario::generate::generate(c, seed, &config.robot, &config.actions, &config.scenarios);
    s.save(out)?;
    println!("{}: {}", out.display(), s.summary());
    Ok(())
}

/// `escape scenarios show`: each file's summary, and its labels measured again where they
/// differ from those it carries; false where a file could not be read (said on stderr).
pub fn show(files: &[PathBuf], config: &Config) -> Result<bool> {
    let footprint = Footprint::from_config(&config.robot);
    let mut all = true;
    for f in files {
        let s = match Scenario::load(f, &footprint) {
            Ok(s) => s,
            Err(e) => {
                eprintln!("error: {e}");
                all = false;
                continue;
            }
        };
        println!("{}: {}", f.display(), s.summary());
        let world = s.world()?;
        let (labels, measures) = escape_sim::scenario::classify::classify(
            &world,
            (s.bounds.min.into(), s.bounds.max.into()),
            &s.start,
            &s.target,
            &config.robot,
            &config.scenarios,
        );
        if labels != s.labels || measures != s.measures {
            println!(
                "  re-measured now: labels {} {}",
                escape_sim::scenario::labels_string(&labels),
                measures
            );
        }
    }
    Ok(all)
}

/// `escape scenarios render`: a picture of `file` (default: beside it, `.png`), or of
/// episode `episode` of the MCAP log `mcap` driven in it; returns where it went.
pub fn render(
    config: &Config,
    file: &Path,
    out: Option<&Path>,
    mcap: Option<&Path>,
    episode: usize,
) -> Result<PathBuf> {
    let footprint = Footprint::from_config(&config.robot);
    let mut s = Scenario::load(file, &footprint)?;
    let out = out.map_or_else(|| file.with_extension("png"), Path::to_path_buf);
    match mcap {
        None => crate::render::render(&s, &footprint, &out)?,
        Some(log) => {
            let episodes = crate::mcap_log::read_episodes(log)?;
            let e = episodes.get(episode).with_context(|| {
                format!("{} has {} episode(s), not {}", log.display(), episodes.len(), episode + 1)
            })?;
            if let Some(first) = e.poses.first() {
                s.start = *first;
            }
            if let Some(t) = e.target {
                s.target = t;
            }
            crate::render::render_episode(&s, &footprint, &e.poses, None, &out)?;
        }
    }
    Ok(out)
}

/// `escape scenarios import-map`: a ROS map (YAML + image) as a scene, written to `out`.
pub fn import_map(
    config: &Config,
    map: &Path,
    start: Pose,
    target: Pose,
    family: Option<String>,
    out: &Path,
) -> Result<()> {
    let mut s = escape_sim::scenario::rosmap::import(map, start, target, &config.robot, &config.scenarios)?;
    s.family = family;
    s.save(out)?;
    println!("{}: {}", out.display(), s.summary());
    Ok(())
}
