//! `escape scenarios ...`: generate the fixed sets, inspect, render and import scenarios.

use crate::config::Config;
use anyhow::Result;
use escape_eval::scenes::{self, Set, generate_sets, write_families};
use escape_sim::Pose;
use escape_sim::scenario::families::Family;
use escape_sim::scenario::sets::SetName;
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
        #[arg(long, allow_hyphen_values = true)]
        start: Pose,
        /// Target pose in the map frame: x,y,theta.
        #[arg(long, allow_hyphen_values = true)]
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

pub fn run(cmd: &Scenarios, config: &Config) -> Result<ExitCode> {
    let write = |families: &[Family], count: usize, set: Set, out: &Path, threads: usize| {
        write_families(config, families, count, set, out, threads).map(|()| ExitCode::SUCCESS)
    };
    let per_family = config.families.suite_per_family;
    let done = |r: Result<()>| r.map(|()| ExitCode::SUCCESS);
    match cmd {
        Scenarios::Generate { out, only, threads } => {
            let sets = match only {
                Which::Train => &[SetName::Train][..],
                Which::Test => &[SetName::Test],
                Which::Both => &[SetName::Train, SetName::Test],
            };
            done(generate_sets(config, out, sets, *threads))
        }
        Scenarios::Families { family, count, suite, out } => {
            let set = if *suite { Set::Suite } else { Set::Training };
            write(&scenes::named_families(family)?, *count, set, out, 0)
        }
        Scenarios::Suite { out, threads } => write(&Family::SUITE, per_family, Set::Suite, out, *threads),
        Scenarios::Narrow { out, threads } => write(&Family::NARROW, per_family, Set::Suite, out, *threads),
        Scenarios::Gate { out, count, threads } => write(&Family::GATE, *count, Set::Gate, out, *threads),
        Scenarios::Validation { out, threads } => {
            write(&Family::VALIDATION, per_family, Set::Validation, out, *threads)
        }
        Scenarios::Sample { category, seed, out } => done(scenes::sample(config, category, *seed, out)),
        Scenarios::Show { files } => {
            Ok(if scenes::show(files, config)? { ExitCode::SUCCESS } else { ExitCode::FAILURE })
        }
        Scenarios::Render { file, out, mcap, episode } => {
            let out = scenes::render(config, file, out.as_deref(), mcap.as_deref(), *episode)?;
            println!("{}", out.display());
            Ok(ExitCode::SUCCESS)
        }
        Scenarios::ImportMap { map, start, target, family, out } => {
            done(scenes::import_map(config, map, *start, *target, family.clone(), out))
        }
    }
}
