//! The hybrid training guide (paper "Hybrid Training Policy", SPEC section 8): A* on the
//! scenario's grid with obstacles inflated by the robot's circumscribed radius (so the robot
//! may turn anywhere on the path), simplified to straight segments; each step it rotates in
//! place towards the next waypoint when the heading error is large, else drives the
//! straightest forward action, bending towards the waypoint. Training only: evaluation and
//! serving never use it.
//!
//! The narrow fallback (our addition, off by default, `guide.min_inflation`): by definition
//! a narrow exit (category N) is narrower than the circumscribed diameter, and a
//! constrained start (C) has an obstacle closer than the circumscribed radius, so SPEC's A*
//! finds no path out of exactly the dead zones the guide is for. With the fallback on, the
//! guide plans the widest path there instead — A* at the largest inflation, down to
//! `min_inflation`, that has a path — and follows it with the baselines' tracker
//! ([`Tracker`]) over the actions that the lidar mask lets run their whole interval, since
//! turning in place is no longer safe everywhere on it. It made the trained policies worse
//! (docs/TRAINING.md), hence off. Either way an action the mask cuts short is never the
//! guide's: the policy acts instead, as it does where no path exists at all.

use super::controller::{Tracker, TrackerConfig};
use super::{Path, plan_astar, plan_widest};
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
    /// Where A* at `inflation` finds no path, plan the widest path that keeps at least this
    /// much clearance and follow it within the mask, metres (0.18 = the default robot's
    /// half width plus 5 mm); 0, the default, turns the fallback off: SPEC's guide alone,
    /// which trained the better "Ours" (docs/TRAINING.md).
    pub min_inflation: f32,
    /// A* grid cell, metres.
    pub cell: f32,
    /// Rotate in place when the bearing of the next waypoint is off by more than this, rad.
    pub rotate_threshold: f32,
    /// A waypoint counts as reached this close, metres.
    pub reach: f32,
}

impl Default for GuideConfig {
    fn default() -> Self {
        Self { inflation: 0.2475, min_inflation: 0.0, cell: 0.02, rotate_threshold: 0.3, reach: 0.08 }
    }
}

/// How the guide follows its path.
enum Follow {
    /// A path at the full inflation: rotate in place, then drive.
    Wide { path: Path, next: usize },
    /// The widest path at a smaller inflation: the tracker, within the mask.
    Narrow(Tracker),
}

/// The guide for one episode.
pub struct Guide {
    config: GuideConfig,
    follow: Option<Follow>,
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
        let (s, g) = (start.position(), target.position());
        let follow = match plan_astar(world, bounds, s, g, config.inflation, config.cell) {
            Some(path) => Some(Follow::Wide { path, next: 1 }),
            None if config.min_inflation > 0.0 && config.min_inflation < config.inflation => {
                plan_widest(world, bounds, s, g, config.inflation, config.min_inflation, config.cell).map(
                    |(path, inflation)| {
                        Follow::Narrow(Tracker::new(path, *target, inflation, TrackerConfig::default()))
                    },
                )
            }
            None => None,
        };
        Self { config: config.clone(), follow }
    }

    pub fn has_path(&self) -> bool {
        self.follow.is_some()
    }

    pub fn path(&self) -> Option<&Path> {
        match self.follow.as_ref()? {
            Follow::Wide { path, .. } => Some(path),
            Follow::Narrow(tracker) => Some(tracker.path()),
        }
    }

    /// The inflation the path keeps: `inflation`, or less on the narrow fallback.
    pub fn path_inflation(&self) -> Option<f32> {
        match self.follow.as_ref()? {
            Follow::Wide { .. } => Some(self.config.inflation),
            Follow::Narrow(tracker) => Some(tracker.inflation()),
        }
    }

    /// The guide's action from `pose`, given the observation's action `mask` (the fraction
    /// of the interval each action may run), or None when it has no path, has run it to the
    /// end, or would take an action the mask cuts short: then the policy acts.
    pub fn act(&mut self, pose: &Pose, actions: &ActionSet, mask: &[f32]) -> Option<usize> {
        let whole = |i: usize| mask.get(i).is_some_and(|&m| m >= 1.0);
        match self.follow.as_mut()? {
            Follow::Wide { path, next } => {
                Self::act_wide(&self.config, path, next, pose, actions).filter(|&i| whole(i))
            }
            Follow::Narrow(tracker) => tracker.act_among(pose, actions, |i, _| whole(i)),
        }
    }

    fn act_wide(
        config: &GuideConfig,
        path: &Path,
        next: &mut usize,
        pose: &Pose,
        actions: &ActionSet,
    ) -> Option<usize> {
        let p = pose.position();
        // Advance past waypoints reached or passed (projected beyond their segment's end).
        while *next < path.points.len() {
            let w = path.points[*next];
            let prev = path.points[*next - 1];
            let seg = w - prev;
            let passed = seg.length_squared() > 0.0 && (p - prev).dot(seg) >= seg.length_squared();
            if p.distance(w) < config.reach || (passed && *next + 1 < path.points.len()) {
                *next += 1;
            } else {
                break;
            }
        }
        let w = *path.points.get(*next)?;
        let to = w - p;
        let bearing = wrap_angle(to.y.atan2(to.x) - pose.theta);
        if bearing.abs() > config.rotate_threshold {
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
        assert_eq!(guide.path_inflation(), Some(0.2475), "the wide path, not the fallback");
        assert_eq!(drive(&spec, &mut guide, world, start, target), Some(Outcome::Success));
    }

    /// Drives the guide alone, within the mask, for up to 300 steps.
    fn drive(
        spec: &Arc<EnvSpec>,
        guide: &mut Guide,
        world: Arc<World>,
        start: Pose,
        target: Pose,
    ) -> Option<Outcome> {
        let mut env = Env::new(spec.clone(), 1);
        let mut obs = env.reset(world, start, target).unwrap();
        for _ in 0..300 {
            let a = guide.act(&env.pose(), &spec.actions, &obs.mask).expect("the guide has an action");
            assert!(obs.mask[a] >= 1.0, "the guide took action {a}, which the mask cuts short");
            let step = env.step(a).unwrap();
            if step.outcome.is_some() {
                return step.outcome;
            }
            obs = step.observation;
        }
        None
    }

    #[test]
    fn through_a_narrow_gap_the_guide_falls_back_to_the_widest_path() {
        // A wall across the room with a 0.42 m gap: narrower than the circumscribed
        // diameter (0.495 m), wider than the robot (0.35 m).
        let spec = EnvSpec::new(SimConfig::default()).unwrap();
        let mut o = crate::clutter::walls(Vec2::new(2.0, 2.0));
        o.push(Obstacle::rect(Vec2::new(0.0, 1.105), Vec2::new(0.05, 0.895), 0.0));
        o.push(Obstacle::rect(Vec2::new(0.0, -1.105), Vec2::new(0.05, 0.895), 0.0));
        let world = Arc::new(World::new(o).unwrap());
        let bounds = (Vec2::splat(-2.1), Vec2::splat(2.1));
        let (start, target) = (Pose::new(-1.0, 0.3, 0.0), Pose::new(1.0, -0.3, 0.0));
        let spec_only = GuideConfig::default();
        assert_eq!(spec_only.min_inflation, 0.0, "the fallback is off by default");
        assert!(
            !Guide::plan(&world, bounds, &start, &target, &spec_only).has_path(),
            "SPEC's A* has no path"
        );
        let narrow = GuideConfig { min_inflation: 0.18, ..GuideConfig::default() };
        let mut guide = Guide::plan(&world, bounds, &start, &target, &narrow);
        let r = guide.path_inflation().expect("the fallback finds the gap");
        assert!((0.18..0.2475).contains(&r), "plans at the gap's clearance (0.21 m), got {r}");
        assert!((r - 0.21).abs() < 0.02, "plans at the gap's clearance (0.21 m), got {r}");
        assert_eq!(drive(&spec, &mut guide, world.clone(), start, target), Some(Outcome::Success));
        // A gap narrower than the robot: no path at all, and the policy acts.
        let mut o = crate::clutter::walls(Vec2::new(2.0, 2.0));
        o.push(Obstacle::rect(Vec2::new(0.0, 1.07), Vec2::new(0.05, 0.93), 0.0));
        o.push(Obstacle::rect(Vec2::new(0.0, -1.07), Vec2::new(0.05, 0.93), 0.0));
        let closed = World::new(o).unwrap();
        assert!(!Guide::plan(&closed, bounds, &start, &target, &narrow).has_path());
    }
}
