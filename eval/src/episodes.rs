//! Evaluation episodes: a test scenario plus a seeded perturbation of its start and target,
//! both kept on the generator's free walk (so they are collision-free and an escape still
//! exists), as the paper draws "feasible start and goal positions" per episode. The
//! episodes of a category come round-robin from its scenarios.

use escape_sim::scenario::{Category, Scenario, sets::mix};
use escape_sim::{ActionSet, Footprint, Pose, World};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// One evaluation episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalEpisode {
    /// Index in the evaluation (0..episodes).
    pub index: usize,
    /// Index of its scenario in the test set.
    pub scenario: usize,
    /// The row it counts in: the scenario's family, else its category, else
    /// "uncategorised" (see [`group_of`]).
    pub category: String,
    pub start: Pose,
    pub target: Pose,
    /// Seed of everything random in the episode (sensor noise, a planner's sampling).
    pub seed: u64,
}

/// The row of Table I a scenario counts in: its `family` (a generated family, a hand-made
/// set's sub-folder), else its category, else "uncategorised".
pub fn group_of(s: &Scenario) -> String {
    s.family
        .clone()
        .or_else(|| s.category.map(|c| c.as_str().to_string()))
        .unwrap_or_else(|| "uncategorised".into())
}

/// The groups of `test` in report order: Table I's categories first (in the paper's
/// order), then the other groups in order of first appearance.
pub fn groups(test: &[Scenario]) -> Vec<String> {
    let mut out: Vec<String> = Category::ALL
        .iter()
        .map(|c| c.as_str().to_string())
        .filter(|c| test.iter().any(|s| group_of(s) == *c))
        .collect();
    for s in test {
        let g = group_of(s);
        if !out.contains(&g) {
            out.push(g);
        }
    }
    out
}

/// The salt of a group's episode seeds: a category's index (as before families existed,
/// so Table I's numbers stay), or a hash of the group's name.
fn group_salt(group: &str) -> u64 {
    match Category::parse(group) {
        Some(c) if Category::ALL.iter().any(|x| x.as_str() == group) => c as u64,
        _ => {
            group.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
        }
    }
}

/// `per_category` episodes for each group of `test` ([`groups`]), the episodes of a group
/// round-robin over its scenarios.
pub fn episodes(
    test: &[Scenario],
    per_category: usize,
    seed: u64,
    actions: &ActionSet,
    footprint: &Footprint,
) -> Vec<EvalEpisode> {
    let mut out = Vec::new();
    for g in groups(test) {
        let members: Vec<usize> = (0..test.len()).filter(|&i| group_of(&test[i]) == g).collect();
        let salt = group_salt(&g);
        for j in 0..per_category {
            let si = members[j % members.len()];
            let s = &test[si];
            let ep_seed = mix(mix(seed ^ salt << 32) ^ j as u64);
            let mut rng = ChaCha8Rng::seed_from_u64(ep_seed);
            let (start, target) = perturb(s, actions, footprint, &mut rng);
            out.push(EvalEpisode {
                index: out.len(),
                scenario: si,
                category: g.clone(),
                start,
                target,
                seed: ep_seed,
            });
        }
    }
    out
}

/// A start among the walk's first 0.1 m and a target among its last 0.3 m (a scenario
/// without a walk keeps its own), the start's heading jittered by up to 0.05 rad where
/// that stays collision-free.
fn perturb(s: &Scenario, actions: &ActionSet, footprint: &Footprint, rng: &mut ChaCha8Rng) -> (Pose, Pose) {
    let poses = actions.replay_walk(s.start, &s.walk.actions);
    if poses.len() < 2 {
        return (s.start, s.target);
    }
    // The distance per sub-step of the first action that drives (a walk may begin by
    // rotating in place).
    let per = s
        .walk
        .actions
        .iter()
        .filter_map(|&a| actions.get(a as usize))
        .find(|a| a.v != 0.0)
        .map_or(0.015, |a| a.v.abs() * actions.dt() / actions.substeps() as f32);
    let head = ((0.1 / per) as usize).min(poses.len() / 4);
    let tail = ((0.3 / per) as usize).min(poses.len() / 4);
    let mut start = poses[rng.random_range(0..=head)];
    let target = poses[poses.len() - 1 - rng.random_range(0..=tail)];
    if let Ok(world) = World::new(s.obstacles.clone()) {
        let jittered = Pose::new(start.x, start.y, start.theta + rng.random_range(-0.05..=0.05));
        if !world.collides(footprint, &jittered) {
            start = jittered;
        }
    }
    (start, target)
}

/// The scenes an evaluation runs, with their worlds: the scenario file `dir`, the scenario
/// files under `dir` (and its sub-folders), or the fixed test set generated from `config` on `threads` threads.
pub fn test_set(
    config: &escape_config::Config,
    dir: Option<&std::path::Path>,
    threads: usize,
) -> anyhow::Result<(Vec<Scenario>, Vec<std::sync::Arc<World>>)> {
    use anyhow::Context;
    use escape_sim::scenario::sets::{self, SetName};
    let test = match dir {
        // One scenario file is a set of one.
        Some(file) if file.is_file() => {
            vec![Scenario::load(file, &Footprint::from_config(&config.robot))?]
        }
        Some(dir) => {
            let s = sets::load_dir(dir, &Footprint::from_config(&config.robot))?;
            if s.is_empty() {
                anyhow::bail!(
                    "{}: no scenario files (*.json) in this folder or its sub-folders",
                    dir.display()
                );
            }
            s
        }
        None => {
            let (r, a, sc) = (&config.robot, &config.actions, &config.scenarios);
            let g = sets::generate_set(SetName::Test, r, a, sc, threads, &|_| {});
            g.into_iter().map(|g| g.scenario).collect()
        }
    };
    let worlds = test
        .iter()
        .map(|s| s.world().map(std::sync::Arc::new))
        .collect::<Result<_, _>>()
        .context("a test scenario's obstacles")?;
    Ok((test, worlds))
}
