//! The hybrid training guide (paper "Hybrid Training Policy", SPEC section 8): A* on the
//! scenario's grid with obstacles inflated by the robot's circumscribed radius (so the robot
//! may turn anywhere on the path), simplified to straight segments; each step it rotates in
//! place towards the next waypoint when the heading error is large, else drives the
//! straightest forward action, bending towards the waypoint. Where A* finds no path the
//! guide has no opinion and the policy acts. Training only: evaluation and serving never
//! use it.

use super::{Path, plan_astar};
use crate::actions::ActionSet;
use crate::geometry::{Pose, wrap_angle};
use crate::world::World;
use glam::Vec2;
use serde::{Deserialize, Serialize};

/// The guide's knobs (config section `[guide]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GuideConfig {
    /// A* inflation radius, metres (default: the circumscribed radius of the default robot).
    pub inflation: f32,
    /// A* grid cell, metres.
    pub cell: f32,
    /// Rotate in place when the bearing of the next waypoint is off by more than this, rad.
    pub rotate_threshold: f32,
    /// A waypoint counts as reached this close, metres.
    pub reach: f32,
}

impl Default for GuideConfig {
    fn default() -> Self {
        Self { inflation: 0.2475, cell: 0.02, rotate_threshold: 0.3, reach: 0.08 }
    }
}

/// The guide for one episode.
pub struct Guide {
    config: GuideConfig,
    path: Option<Path>,
    next: usize,
}

impl Guide {
    /// Plans from `start` to `target`; [`Guide::has_path`] says whether it found one.
    pub fn plan(
        world: &World,
        bounds: (Vec2, Vec2),
        start: &Pose,
        target: &Pose,
        config: &GuideConfig,
    ) -> Self {
        let path =
            plan_astar(world, bounds, start.position(), target.position(), config.inflation, config.cell);
        Self { config: config.clone(), path, next: 1 }
    }

    pub fn has_path(&self) -> bool {
        self.path.is_some()
    }

    pub fn path(&self) -> Option<&Path> {
        self.path.as_ref()
    }

    /// The guide's action from `pose`, or None when it has no path or has run it to the end.
    pub fn act(&mut self, pose: &Pose, actions: &ActionSet) -> Option<usize> {
        let path = self.path.as_ref()?;
        let p = pose.position();
        // Advance past waypoints reached or passed (projected beyond their segment's end).
        while self.next < path.points.len() {
            let w = path.points[self.next];
            let prev = path.points[self.next - 1];
            let seg = w - prev;
            let passed = seg.length_squared() > 0.0 && (p - prev).dot(seg) >= seg.length_squared();
            if p.distance(w) < self.config.reach || (passed && self.next + 1 < path.points.len()) {
                self.next += 1;
            } else {
                break;
            }
        }
        let w = *path.points.get(self.next)?;
        let to = w - p;
        let bearing = wrap_angle(to.y.atan2(to.x) - pose.theta);
        if bearing.abs() > self.config.rotate_threshold {
            return Some(if bearing > 0.0 { 0 } else { 1 });
        }
        let d = to.length();
        let forward = actions.actions().iter().enumerate().filter(|(_, a)| a.v > 0.0);
        if d < 0.2 {
            // The last bit: the forward action that ends nearest the waypoint.
            let end =
                |a: &crate::actions::Action| actions.substep_pose(pose, *a, actions.substeps()).position();
            return forward
                .min_by(|x, y| end(x.1).distance(w).total_cmp(&end(y.1).distance(w)))
                .map(|(i, _)| i);
        }
        // The forward action whose curvature bends onto the waypoint (pure pursuit's
        // 2 sin(bearing) / d): the straightest one when the heading is right.
        let kappa = 2.0 * bearing.sin() / d;
        forward
            .min_by(|x, y| (x.1.w / x.1.v - kappa).abs().total_cmp(&(y.1.w / y.1.v - kappa).abs()))
            .map(|(i, _)| i)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;
    use crate::episode::{Env, EnvSpec};
    use crate::reward::Outcome;
    use crate::world::Obstacle;
    use std::sync::Arc;

    #[test]
    fn the_guide_drives_round_a_wall_to_the_target() {
        let spec = EnvSpec::new(SimConfig::default()).unwrap();
        let mut o = crate::clutter::walls(Vec2::new(2.0, 2.0));
        o.push(Obstacle::rect(Vec2::new(0.0, -0.5), Vec2::new(0.1, 1.5), 0.0));
        let world = Arc::new(World::new(o).unwrap());
        let (start, target) = (Pose::new(-1.0, -1.0, 0.0), Pose::new(1.0, -1.0, 0.0));
        let mut guide = Guide::plan(
            &world,
            (Vec2::splat(-2.1), Vec2::splat(2.1)),
            &start,
            &target,
            &GuideConfig::default(),
        );
        assert!(guide.has_path());
        assert!(guide.path().unwrap().length() > 4.0, "round the wall, not through it");
        let mut env = Env::new(spec.clone(), 1);
        env.reset(world, start, target).unwrap();
        let mut outcome = None;
        for _ in 0..200 {
            let a = guide.act(&env.pose(), &spec.actions).expect("the guide has a path");
            let step = env.step(a).unwrap();
            if step.outcome.is_some() {
                outcome = step.outcome;
                break;
            }
        }
        assert_eq!(outcome, Some(Outcome::Success));
    }
}
