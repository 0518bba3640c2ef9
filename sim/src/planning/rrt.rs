//! The "FastBKRRT"-style planner: a bidirectional RRT (RRT-Connect: two trees, from the start
//! and from the goal, each extension of one followed by a greedy connect of the other),
//! which reaches through narrow passages far sooner than a one-tree RRT, then random
//! shortcutting of the path. Collision checks keep the robot centre `inflation` from
//! every obstacle, like the A* baseline, on the same clearance grid. Seeded.

use super::{Path, segment_free};
use crate::grid::ClearanceGrid;
use crate::world::World;
use glam::Vec2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::ops::Deref;

/// The planner's knobs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RrtConfig {
    /// Extension step, metres.
    pub step: f32,
    /// Samples before giving up.
    pub max_samples: usize,
    /// Probability of sampling the other tree's root (goal bias).
    pub goal_bias: f32,
    /// Random shortcut attempts on the found path.
    pub shortcuts: usize,
}

impl Default for RrtConfig {
    fn default() -> Self {
        Self { step: 0.08, max_samples: 20_000, goal_bias: 0.1, shortcuts: 200 }
    }
}

struct Tree {
    nodes: Vec<Vec2>,
    parent: Vec<usize>,
}

impl Tree {
    fn new(root: Vec2) -> Self {
        Self { nodes: vec![root], parent: vec![usize::MAX] }
    }

    fn nearest(&self, p: Vec2) -> usize {
        let mut best = (f32::INFINITY, 0);
        for (i, n) in self.nodes.iter().enumerate() {
            let d = n.distance_squared(p);
            if d < best.0 {
                best = (d, i);
            }
        }
        best.1
    }

    fn branch(&self, mut i: usize) -> Vec<Vec2> {
        let mut out = Vec::new();
        while i != usize::MAX {
            out.push(self.nodes[i]);
            i = self.parent[i];
        }
        out
    }
}

enum Extend {
    Reached(usize),
    Advanced(usize),
    Trapped,
}

fn extend(
    tree: &mut Tree,
    target: Vec2,
    step: f32,
    grid: &mut ClearanceGrid<impl Deref<Target = World>>,
    inflation: f32,
) -> Extend {
    let near = tree.nearest(target);
    let from = tree.nodes[near];
    let d = from.distance(target);
    let (to, reached) = if d <= step { (target, true) } else { (from + (target - from) * (step / d), false) };
    if !segment_free(grid, from, to, inflation) {
        return Extend::Trapped;
    }
    tree.nodes.push(to);
    tree.parent.push(near);
    let i = tree.nodes.len() - 1;
    if reached { Extend::Reached(i) } else { Extend::Advanced(i) }
}

/// A path from `start` to `goal` in `bounds`, or None after `max_samples`.
pub fn plan_rrt(
    grid: &mut ClearanceGrid<impl Deref<Target = World>>,
    bounds: (Vec2, Vec2),
    start: Vec2,
    goal: Vec2,
    inflation: f32,
    config: &RrtConfig,
    seed: u64,
) -> Option<Path> {
    let free = |p: Vec2, grid: &mut ClearanceGrid<_>| {
        grid.cell_of(p).is_some_and(|(x, y)| grid.clearance(x, y) >= inflation)
    };
    if !free(start, grid) || !free(goal, grid) {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut a = Tree::new(start);
    let mut b = Tree::new(goal);
    let mut a_is_start = true;
    for _ in 0..config.max_samples {
        let sample = if rng.random::<f32>() < config.goal_bias {
            b.nodes[0]
        } else {
            Vec2::new(rng.random_range(bounds.0.x..bounds.1.x), rng.random_range(bounds.0.y..bounds.1.y))
        };
        let new = match extend(&mut a, sample, config.step, grid, inflation) {
            Extend::Trapped => None,
            Extend::Reached(i) | Extend::Advanced(i) => Some(i),
        };
        if let Some(i) = new {
            // Connect: grow b greedily towards the new node.
            let q = a.nodes[i];
            loop {
                match extend(&mut b, q, config.step, grid, inflation) {
                    Extend::Advanced(_) => continue,
                    Extend::Reached(j) => {
                        let (mut from_a, from_b) = (a.branch(i), b.branch(j));
                        from_a.reverse();
                        let mut points = from_a;
                        points.extend(from_b.into_iter().skip(1));
                        if !a_is_start {
                            points.reverse();
                        }
                        return Some(shorten(Path { points }, grid, inflation, config.shortcuts, &mut rng));
                    }
                    Extend::Trapped => break,
                }
            }
        }
        std::mem::swap(&mut a, &mut b);
        a_is_start = !a_is_start;
    }
    None
}

/// Random shortcutting: join two random points of the path by a straight segment where
/// it is free, then drop the points between.
fn shorten(
    mut path: Path,
    grid: &mut ClearanceGrid<impl Deref<Target = World>>,
    inflation: f32,
    tries: usize,
    rng: &mut ChaCha8Rng,
) -> Path {
    for _ in 0..tries {
        let n = path.points.len();
        if n < 3 {
            break;
        }
        let i = rng.random_range(0..n - 2);
        let j = rng.random_range(i + 2..n);
        if segment_free(grid, path.points[i], path.points[j], inflation) {
            path.points.drain(i + 1..j);
        }
    }
    path
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::{Obstacle, World};

    #[test]
    fn finds_the_way_through_a_door() {
        // A wall across the room with a 0.5 m door.
        let world = World::new(vec![
            Obstacle::rect(Vec2::new(0.0, -1.25), Vec2::new(0.05, 1.0), 0.0),
            Obstacle::rect(Vec2::new(0.0, 1.25), Vec2::new(0.05, 1.0), 0.0),
        ])
        .unwrap();
        let bounds = (Vec2::splat(-2.0), Vec2::splat(2.0));
        let mut grid = ClearanceGrid::new(&world, bounds.0, bounds.1, 0.02, 0.5);
        let (s, g) = (Vec2::new(-1.5, -1.5), Vec2::new(1.5, 1.5));
        let p = plan_rrt(&mut grid, bounds, s, g, 0.2, &RrtConfig::default(), 1)
            .expect("a path through the door");
        assert_eq!(p.points[0], s);
        assert_eq!(*p.points.last().unwrap(), g);
        for w in p.points.windows(2) {
            assert!(segment_free(&mut grid, w[0], w[1], 0.2));
        }
        // Shortened: close to the two straight legs through the door (2 x 2.12 m).
        assert!(p.length() < 5.0, "{}", p.length());
        // Too wide a robot for the door: no path.
        assert!(
            plan_rrt(
                &mut grid,
                bounds,
                s,
                g,
                0.3,
                &RrtConfig { max_samples: 3000, ..RrtConfig::default() },
                1
            )
            .is_none()
        );
    }
}
