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
    pub category: Category,
    pub start: Pose,
    pub target: Pose,
    /// Seed of everything random in the episode (sensor noise, a planner's sampling).
    pub seed: u64,
}

/// The walk's sub-step poses, from the start.
fn walk_substeps(s: &Scenario, actions: &ActionSet) -> Vec<Pose> {
    let mut poses = vec![s.start];
    let mut p = s.start;
    for &a in &s.walk.actions {
        let Some(action) = actions.get(a as usize) else { break };
        for k in 1..=actions.substeps() {
            poses.push(actions.substep_pose(&p, action, k));
        }
        p = actions.substep_pose(&p, action, actions.substeps());
    }
    poses
}

/// `per_category` episodes for each category present in `test`, in Table I order.
pub fn episodes(
    test: &[Scenario],
    per_category: usize,
    seed: u64,
    actions: &ActionSet,
    footprint: &Footprint,
) -> Vec<EvalEpisode> {
    let mut out = Vec::new();
    for c in Category::ALL {
        let members: Vec<usize> = (0..test.len()).filter(|&i| test[i].category == Some(c)).collect();
        if members.is_empty() {
            continue;
        }
        for j in 0..per_category {
            let si = members[j % members.len()];
            let s = &test[si];
            let ep_seed = mix(mix(seed ^ (c as u64) << 32) ^ j as u64);
            let mut rng = ChaCha8Rng::seed_from_u64(ep_seed);
            let (start, target) = perturb(s, actions, footprint, &mut rng);
            out.push(EvalEpisode {
                index: out.len(),
                scenario: si,
                category: c,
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
    let poses = walk_substeps(s, actions);
    if poses.len() < 2 {
        return (s.start, s.target);
    }
    let per = actions
        .get(s.walk.actions[0] as usize)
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
