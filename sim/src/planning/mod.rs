//! Map-based planning: the A* guidance used during training (SPEC section 8) and the
//! rule-based baselines of the paper's Tables I and II (SPEC section 10). These know the
//! map; the learned policy never does.
//!
//! - [`plan_astar`]: A* on the scenario's clearance grid (8-connected, octile heuristic)
//!   for a robot centre that keeps `inflation` from every obstacle — the occupancy grid
//!   inflated by that radius.
//! - [`rrt::plan_rrt`]: a bidirectional RRT (RRT-Connect) with path shortening, the
//!   "FastBKRRT"-style planner for narrow passages.
//! - [`controller::Tracker`]: a DWA-style path follower over the robot's own discrete
//!   actions (same limits, same execution as the policy).
//! - [`plan_widest`]: A* at the largest inflation that still has a path (the widest
//!   route's narrowest clearance), for the guide's narrow fallback.
//! - [`guide::Guide`]: the hybrid training guide — A* inflated by the circumscribed radius,
//!   followed by rotating in place towards the next waypoint or driving the straightest
//!   forward action; where that finds no path, the widest path followed by the tracker
//!   over the actions the lidar mask allows.

pub mod controller;
pub mod guide;
pub mod rrt;

use crate::grid::ClearanceGrid;
use crate::world::World;
use glam::Vec2;
use std::ops::Deref;

/// A planned path for the robot centre, in world coordinates.
#[derive(Debug, Clone, PartialEq)]
pub struct Path {
    pub points: Vec<Vec2>,
}

impl Path {
    pub fn length(&self) -> f32 {
        self.points.windows(2).map(|w| w[0].distance(w[1])).sum()
    }

    /// Removes grid staircase: keeps a point only where the straight line from the last
    /// kept point to the next one would leave the free space (clearance >= `inflation`).
    pub fn shortcut(&self, grid: &mut ClearanceGrid<impl Deref<Target = World>>, inflation: f32) -> Path {
        if self.points.len() <= 2 {
            return self.clone();
        }
        let mut out = vec![self.points[0]];
        let mut anchor = 0;
        let mut i = 1;
        while i < self.points.len() {
            let next = i + 1;
            if next < self.points.len()
                && segment_free(grid, self.points[anchor], self.points[next], inflation)
            {
                i = next;
                continue;
            }
            out.push(self.points[i]);
            anchor = i;
            i += 1;
        }
        Path { points: out }
    }
}

/// Whether every point of segment a-b (sampled at half a cell) has clearance >= `inflation`.
pub fn segment_free(
    grid: &mut ClearanceGrid<impl Deref<Target = World>>,
    a: Vec2,
    b: Vec2,
    inflation: f32,
) -> bool {
    let n = ((a.distance(b) / (0.5 * grid.cell_size())).ceil() as usize).max(1);
    (0..=n).all(|k| {
        let p = a.lerp(b, k as f32 / n as f32);
        grid.cell_of(p).is_some_and(|(x, y)| grid.clearance(x, y) >= inflation)
    })
}

/// A* from `start` to `goal` for a robot centre keeping `inflation` from obstacles, on a
/// grid of `cell` metres over `bounds`, shortcut to straight segments. None when there is
/// no such path.
pub fn plan_astar(
    world: &World,
    bounds: (Vec2, Vec2),
    start: Vec2,
    goal: Vec2,
    inflation: f32,
    cell: f32,
) -> Option<Path> {
    let mut grid = ClearanceGrid::new(world, bounds.0, bounds.1, cell, inflation.max(0.3) + 0.05);
    astar_shortcut(&mut grid, start, goal, inflation)
}

/// A* on `grid` at `inflation`, from the exact ends rather than their cell centres, shortcut
/// to straight segments.
fn astar_shortcut(
    grid: &mut ClearanceGrid<impl Deref<Target = World>>,
    start: Vec2,
    goal: Vec2,
    inflation: f32,
) -> Option<Path> {
    let mut points = grid.astar(start, goal, inflation)?.points;
    points[0] = start;
    if let Some(last) = points.last_mut() {
        *last = goal;
    }
    Some(Path { points }.shortcut(grid, inflation))
}

/// The path with the most room: A* at the largest inflation, at most `max_inflation` and at
/// least `min_inflation`, for which a path exists — the narrowest clearance along the widest
/// route from `start` to `goal` — shortcut to straight segments. Returns the path and the
/// inflation it keeps, or None when even `min_inflation` leaves no path.
pub fn plan_widest(
    world: &World,
    bounds: (Vec2, Vec2),
    start: Vec2,
    goal: Vec2,
    max_inflation: f32,
    min_inflation: f32,
    cell: f32,
) -> Option<(Path, f32)> {
    let mut grid = ClearanceGrid::new(world, bounds.0, bounds.1, cell, max_inflation.max(0.3) + 0.05);
    let (widest, _) = grid.widest_path(start, goal, 0.0, min_inflation)?;
    let inflation = widest.min(max_inflation);
    Some((astar_shortcut(&mut grid, start, goal, inflation)?, inflation))
}
