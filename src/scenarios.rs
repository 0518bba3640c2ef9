//! `escape scenarios ...`: generate the fixed sets, inspect, render and import scenarios.

use crate::config::Config;
use anyhow::{Context, Result};
use escape_eval::scenes::{Set, generate_sets, write_families};
use escape_sim::scenario::families::Family;
use escape_sim::scenario::sets::SetName;
use escape_sim::scenario::{Category, Scenario, rosmap};
use escape_sim::{Footprint, Pose};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(clap::Subcommand, Debug)]
pub enum Scenarios {
    /// Generate the fixed train and test sets into a folder (one JSON file per scenario and a
    /// manifest), with progress; prints the time taken and how often the generator's first
    /// attempt already had its category's labels.
    Generate {
        /// Output folder; `<out>/train/`, `<out>/test/` and `<out>/manifest.json` are written.
        #[arg(long, default_value = "scenarios")]
        out: PathBuf,
        /// Which set(s) to generate.
        #[arg(long, value_enum, default_value_t = Which::Both)]
        only: Which,
        /// Worker threads (0 = one per core).
        #[arg(long, default_value_t = 0)]
        threads: usize,
    },
    /// Generate scenes of the walk-first families (room, clutter, pocket, deadend, ring,
    /// mix; the held-out doorway, bed, dense) into `<out>/<family>/`, one JSON file each,
    /// from `[families] seed` (the training pool's salt unless --suite).
    Families {
        /// Comma-separated families (default: every walk-first family).
        #[arg(long, value_delimiter = ',')]
        family: Vec<String>,
        /// Scenes per family.
        #[arg(long, default_value_t = 20)]
        count: usize,
        /// Draw from the suite's seeds (what `scenarios suite` writes) instead of the
        /// training pool's.
        #[arg(long)]
        suite: bool,
        #[arg(long, default_value = "families")]
        out: PathBuf,
    },
    /// Write the out-of-distribution suite: `[families] suite_per_family` scenes of each of
    /// its twelve families (fixed: the walk-first families of before issue #42's `slot`)
    /// from seeds the training pool never uses, the held-out families (doorway, bed,
    /// dense) among them, into `<out>/<family>/`. `escape eval --scenarios <out>` reports a
    /// row per family. The hand-drawn rooms shipped in `scenarios/rooms/` are a separate
    /// folder of the same kind.
    Suite {
        #[arg(long, default_value = "suite")]
        out: PathBuf,
        /// Worker threads (0 = one per core).
        #[arg(long, default_value_t = 0)]
        threads: usize,
    },
    /// Write the narrow-passage set: `[families] suite_per_family` scenes of each narrow
    /// family (`slot`: dead-end slots to reverse or turn out of), from the suite's seeds
    /// (never a training scene), one folder per family. Reported beside the suite.
    Narrow {
        #[arg(long, default_value = "narrow")]
        out: PathBuf,
        /// Worker threads (0 = one per core).
        #[arg(long, default_value_t = 0)]
        threads: usize,
    },
    /// Write the promotion gate's set (`escape eval --follow --promote`): COUNT scenes of
    /// each suite and narrow family from seeds of their own, that no recipe was tuned on,
    /// one folder per family (docs/DISTRIBUTED.md, "The promotion gate").
    Gate {
        #[arg(long, default_value = "gate")]
        out: PathBuf,
        /// Scenes per family.
        #[arg(long, default_value_t = 5)]
        count: usize,
        /// Worker threads (0 = one per core).
        #[arg(long, default_value_t = 0)]
        threads: usize,
    },
    /// Write the validation set: `[families] suite_per_family` mazes (a procedure no
    /// training family uses), from seeds of their own. Fixed, never trained on, and used
    /// only to report: never to choose a checkpoint or a recipe (docs/TRAINING.md).
    Validation {
        #[arg(long, default_value = "validation")]
        out: PathBuf,
        /// Worker threads (0 = one per core).
        #[arg(long, default_value_t = 0)]
        threads: usize,
    },
    /// Generate one scenario of a category from a seed.
    Sample {
        /// simple, N, N+C, N+C+S or N+C+S+L.
        #[arg(long)]
        category: String,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Output JSON file.
        #[arg(long)]
        out: PathBuf,
    },
    /// Print each scenario's labels and measures (exit width, start clearance, route
    /// length, false gaps), re-measured by the classifier and compared with the file.
    Show {
        #[arg(required = true)]
        files: Vec<PathBuf>,
    },
    /// Draw a scenario to PNG: obstacles, the start (red) and target (blue) footprints, and
    /// the generator's walk (grey); with --mcap, an episode's trajectory over it, footprints
    /// graded from red (start) to blue (end) as in the paper's figures.
    Render {
        file: PathBuf,
        /// Output PNG (default: the scenario's path with .png).
        #[arg(long)]
        out: Option<PathBuf>,
        /// An MCAP log of `escape eval --mcap` whose episode ran in this scenario.
        #[arg(long, value_name = "LOG")]
        mcap: Option<PathBuf>,
        /// Which episode of the log (0 = the first).
        #[arg(long, default_value_t = 0)]
        episode: usize,
    },
    /// Import a ROS map_server / Nav2 map (YAML + PGM) with a start and a target as a
    /// scenario.
    ImportMap {
        /// The map's YAML file.
        map: PathBuf,
        /// Start pose in the map frame: x,y,theta (metres, radians).
        #[arg(long, value_parser = parse_pose, allow_hyphen_values = true)]
        start: Pose,
        /// Target pose in the map frame: x,y,theta.
        #[arg(long, value_parser = parse_pose, allow_hyphen_values = true)]
        target: Pose,
        /// The scene's family: its row in `escape eval --scenarios` (default: none, so the
        /// row is its folder's name).
        #[arg(long)]
        family: Option<String>,
        /// Output JSON file.
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq)]
pub enum Which {
    Train,
    Test,
    Both,
}

fn parse_pose(s: &str) -> Result<Pose, String> {
    let v: Vec<f32> = s
        .split(',')
        .map(|p| p.trim().parse::<f32>().map_err(|e| format!("{p:?}: {e}")))
        .collect::<Result<_, _>>()?;
    match v[..] {
        [x, y, theta] if v.iter().all(|x| x.is_finite()) => Ok(Pose::new(x, y, theta)),
        _ => Err(format!("expected x,y,theta (three finite numbers), got {s:?}")),
    }
}

pub fn run(cmd: &Scenarios, config: &Config) -> Result<ExitCode> {
    let footprint = Footprint::from_config(&config.robot);
    let write = |families: &[Family], count: usize, set: Set, out: &Path, threads: usize| {
        write_families(config, families, count, set, out, threads).map(|()| ExitCode::SUCCESS)
    };
    let per_family = config.families.suite_per_family;
    match cmd {
        Scenarios::Generate { out, only, threads } => {
            let sets = match only {
                Which::Train => &[SetName::Train][..],
                Which::Test => &[SetName::Test],
                Which::Both => &[SetName::Train, SetName::Test],
            };
            generate_sets(config, out, sets, *threads).map(|()| ExitCode::SUCCESS)
        }
        Scenarios::Families { family, count, suite, out } => {
            let families: Vec<Family> = if family.is_empty() {
                Family::TRAINING
                    .into_iter()
                    .chain(Family::HELD_OUT)
                    .chain(Family::VALIDATION)
                    .filter(|f| *f != Family::Corridor)
                    .collect()
            } else {
                family
                    .iter()
                    .map(|f| {
                        Family::parse(f).filter(|f| *f != Family::Corridor).with_context(|| {
                            format!(
                                "unknown family {f:?}: one of room, clutter, pocket, deadend, ring, mix, partition, dining, chairs, slot, doorway, bed, dense, maze (the corridors are `scenarios generate`)"
                            )
                        })
                    })
                    .collect::<Result<_>>()?
            };
            write(&families, *count, if *suite { Set::Suite } else { Set::Training }, out, 0)
        }
        Scenarios::Suite { out, threads } => write(&Family::SUITE, per_family, Set::Suite, out, *threads),
        Scenarios::Narrow { out, threads } => write(&Family::NARROW, per_family, Set::Suite, out, *threads),
        Scenarios::Gate { out, count, threads } => write(&Family::GATE, *count, Set::Gate, out, *threads),
        Scenarios::Validation { out, threads } => {
            write(&Family::VALIDATION, per_family, Set::Validation, out, *threads)
        }
        Scenarios::Sample { category, seed, out } => {
            let c = Category::parse(category).with_context(|| {
                format!("unknown category {category:?}: one of simple, N, N+C, N+C+S, N+C+S+L")
            })?;
            let s = escape_sim::scenario::generate::generate(
                c,
                *seed,
                &config.robot,
                &config.actions,
                &config.scenarios,
            );
            s.save(out)?;
            print_scenario(&s, out);
            Ok(ExitCode::SUCCESS)
        }
        Scenarios::Show { files } => {
            let mut failed = false;
            for f in files {
                match Scenario::load(f, &footprint) {
                    Ok(s) => {
                        print_scenario(&s, f);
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
                    Err(e) => {
                        eprintln!("error: {e}");
                        failed = true;
                    }
                }
            }
            Ok(if failed { ExitCode::FAILURE } else { ExitCode::SUCCESS })
        }
        Scenarios::Render { file, out, mcap, episode } => {
            let mut s = Scenario::load(file, &footprint)?;
            let out = out.clone().unwrap_or_else(|| file.with_extension("png"));
            match mcap {
                None => escape_eval::render::render(&s, &footprint, &out)?,
                Some(log) => {
                    let episodes = escape_eval::mcap_log::read_episodes(log)?;
                    let e = episodes.get(*episode).with_context(|| {
                        format!("{} has {} episode(s), not {}", log.display(), episodes.len(), episode + 1)
                    })?;
                    if let Some(first) = e.poses.first() {
                        s.start = *first;
                    }
                    if let Some(t) = e.target {
                        s.target = t;
                    }
                    escape_eval::render::render_episode(&s, &footprint, &e.poses, None, &out)?;
                }
            }
            println!("{}", out.display());
            Ok(ExitCode::SUCCESS)
        }
        Scenarios::ImportMap { map, start, target, family, out } => {
            let mut s = rosmap::import(map, *start, *target, &config.robot, &config.scenarios)?;
            s.family = family.clone();
            s.save(out)?;
            print_scenario(&s, out);
            Ok(ExitCode::SUCCESS)
        }
    }
}

fn print_scenario(s: &Scenario, path: &Path) {
    println!("{}: {}", path.display(), s.summary());
}
