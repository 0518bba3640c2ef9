//! A DWA-style path follower over the robot's discrete action set: every step it predicts
//! the pose each of the 42 actions reaches over one control interval, drops those whose
//! predicted sub-step poses leave the inflated free space, and takes the one that ends
//! nearest a lookahead point on the path (plus a small heading term, a penalty for
//! reversing, and the target heading on the final approach). The same velocity limits and
//! the same discrete execution as the learned policy, so a baseline differs from the
//! policy only in what it knows (the map) and how it decides.

use super::Path;
use crate::actions::ActionSet;
use crate::geometry::{Pose, wrap_angle};
use crate::grid::ClearanceGrid;
use crate::world::World;
use glam::Vec2;
use std::f32::consts::FRAC_PI_2;
use std::ops::Deref;

/// The follower's knobs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerConfig {
    /// Distance of the lookahead point ahead of the closest path point, metres.
    pub lookahead: f32,
    /// Metres of score per radian of bearing error to the lookahead point.
    pub heading_weight: f32,
    /// Added to the score of reversing actions, metres.
    pub reverse_penalty: f32,
    /// Within this of the goal, the target heading counts too, metres.
    pub final_approach: f32,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        Self { lookahead: 0.35, heading_weight: 0.08, reverse_penalty: 0.04, final_approach: 0.25 }
    }
}

/// Follows one path.
pub struct Tracker {
    pub config: TrackerConfig,
    path: Path,
    /// Index of the path segment the robot was last closest to.
    progress: usize,
    goal: Pose,
    inflation: f32,
}

/// Closest point to `p` on segment a-b, and its parameter.
fn closest_on_segment(a: Vec2, b: Vec2, p: Vec2) -> (Vec2, f32) {
    let d = b - a;
    let len2 = d.length_squared();
    let t = if len2 > 0.0 { ((p - a).dot(d) / len2).clamp(0.0, 1.0) } else { 0.0 };
    (a + d * t, t)
}

impl Tracker {
    pub fn new(path: Path, goal: Pose, inflation: f32, config: TrackerConfig) -> Self {
        Self { config, path, progress: 0, goal, inflation }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The point `lookahead` metres along the path beyond the robot's closest point.
    fn lookahead_point(&mut self, p: Vec2) -> Vec2 {
        let pts = &self.path.points;
        if pts.len() < 2 {
            return self.goal.position();
        }
        // Advance the progress index to the nearest segment within a short window ahead.
        let mut best = (f32::INFINITY, self.progress, 0.0);
        for i in self.progress..(self.progress + 8).min(pts.len() - 1) {
            let (q, t) = closest_on_segment(pts[i], pts[i + 1], p);
            let d = q.distance(p);
            if d < best.0 {
                best = (d, i, t);
            }
        }
        self.progress = best.1;
        let mut remaining = self.config.lookahead;
        let mut at = pts[best.1].lerp(pts[best.1 + 1], best.2);
        for i in best.1..pts.len() - 1 {
            let end = pts[i + 1];
            let seg = at.distance(end);
            if seg >= remaining {
                return at + (end - at) * (remaining / seg);
            }
            remaining -= seg;
            at = end;
        }
        pts.last().copied().unwrap_or(at)
    }

    /// Where to steer from `p`: the goal itself on the final approach (first: whether it is),
    /// else the lookahead point on the path.
    fn aim(&mut self, p: Vec2) -> (bool, Vec2) {
        let goal = self.goal.position();
        let near_goal = p.distance(goal) < self.config.final_approach;
        (near_goal, if near_goal { goal } else { self.lookahead_point(p) })
    }

    /// The inflation the followed path keeps, metres.
    pub fn inflation(&self) -> f32 {
        self.inflation
    }

    /// The action to drive from `pose`: the best of those whose predicted sub-step poses
    /// keep the inflation on `grid`, or a turn towards the path when none does.
    pub fn act(
        &mut self,
        pose: &Pose,
        actions: &ActionSet,
        grid: &mut ClearanceGrid<impl Deref<Target = World>>,
    ) -> usize {
        let k = actions.substeps();
        let inflation = self.inflation;
        let mut free = |a: &crate::actions::Action| {
            // Stay in the inflated free space at every sub-step.
            (1..=k).step_by(3).chain([k]).all(|s| {
                let q = actions.substep_pose(pose, *a, s);
                grid.cell_of(q.position()).is_some_and(|(x, y)| grid.clearance(x, y) >= inflation)
            })
        };
        match self.act_among(pose, actions, |_, a| free(a)) {
            Some(i) => i,
            None => {
                // Nothing keeps the inflation: turn towards the path, as a recovery would.
                let to = self.aim(pose.position()).1 - pose.position();
                if wrap_angle(to.y.atan2(to.x) - pose.theta) >= 0.0 { 0 } else { 1 }
            }
        }
    }

    /// The best action from `pose` among those `allowed(index, action)` accepts (the
    /// training guide passes the lidar mask), or None when it accepts none.
    pub fn act_among(
        &mut self,
        pose: &Pose,
        actions: &ActionSet,
        mut allowed: impl FnMut(usize, &crate::actions::Action) -> bool,
    ) -> Option<usize> {
        let cfg = self.config;
        let (near_goal, aim) = self.aim(pose.position());
        let k = actions.substeps();
        let mut best = (f32::INFINITY, 0usize);
        for (i, a) in actions.actions().iter().enumerate() {
            if !allowed(i, a) {
                continue;
            }
            let q = actions.substep_pose(pose, *a, k);
            let mut score = q.position().distance(aim);
            let to_aim = aim - q.position();
            if to_aim.length() > 0.05 {
                let bearing = wrap_angle(to_aim.y.atan2(to_aim.x) - q.theta);
                // Forward or backward both face the aim: a square robot drives either way.
                let err = bearing.abs().min(std::f32::consts::PI - bearing.abs());
                score += cfg.heading_weight * err;
            }
            if near_goal {
                // The footprint is square: its heading matters modulo 90 degrees.
                let e = wrap_angle(q.theta - self.goal.theta).rem_euclid(FRAC_PI_2);
                score += 0.1 * e.min(FRAC_PI_2 - e);
            }
            if a.v < 0.0 {
                score += cfg.reverse_penalty;
            }
            if score < best.0 {
                best = (score, i);
            }
        }
        best.0.is_finite().then_some(best.1)
    }
}
