//! The discrete action set of the paper (eq. 5-6): two rotations in place and, for each of
//! `radius_count` turning radii r_i = radius_base * radius_growth^i, the four sign
//! combinations of (w_i, v_i), with w_i = min(w_max, v_max / r_i) and
//! v_i = min(v_max, w_max * r_i). Every action of radius r_i keeps |v / w| = r_i.
//!
//! The index order is fixed and part of the checkpoint format:
//!
//! | index          | action                     |
//! |----------------|----------------------------|
//! | 0              | (+w_max, 0): rotate left   |
//! | 1              | (-w_max, 0): rotate right  |
//! | 2 + 4i + 0     | (+w_i, +v_i): forward, turning centre on the left  |
//! | 2 + 4i + 1     | (-w_i, +v_i): forward, turning centre on the right |
//! | 2 + 4i + 2     | (+w_i, -v_i): reverse, turning centre on the right |
//! | 2 + 4i + 3     | (-w_i, -v_i): reverse, turning centre on the left  |
//!
//! With the defaults that is 42 actions; i = 9 (r = 5.12 m) is the straightest. Names
//! (`r0.32 fwd-left`) give the radius, the direction of travel and the side of the turning
//! centre.

use crate::config::{ActionsConfig, RobotConfig};
use crate::geometry::Pose;
use crate::robot::arc;
use serde::{Deserialize, Serialize};

/// One velocity command, held for one control interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Action {
    /// Angular speed, rad/s (counter-clockwise positive).
    pub w: f32,
    /// Linear speed, m/s (forward positive).
    pub v: f32,
}

/// The fixed, ordered set of discrete actions, with the control interval.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionSet {
    actions: Vec<Action>,
    dt: f32,
    substeps: usize,
}

impl ActionSet {
    pub fn new(robot: &RobotConfig, config: &ActionsConfig) -> Self {
        let mut actions = vec![Action { w: robot.w_max, v: 0.0 }, Action { w: -robot.w_max, v: 0.0 }];
        for i in 0..config.radius_count {
            let r = config.radius_base * config.radius_growth.powi(i as i32);
            let w = robot.w_max.min(robot.v_max / r);
            let v = robot.v_max.min(robot.w_max * r);
            actions.extend([
                Action { w, v },
                Action { w: -w, v },
                Action { w, v: -v },
                Action { w: -w, v: -v },
            ]);
        }
        Self { actions, dt: config.dt, substeps: config.substeps }
    }

    pub fn len(&self) -> usize {
        self.actions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    pub fn get(&self, index: usize) -> Option<Action> {
        self.actions.get(index).copied()
    }

    pub fn actions(&self) -> &[Action] {
        &self.actions
    }

    /// Control interval, seconds.
    pub fn dt(&self) -> f32 {
        self.dt
    }

    /// Collision sub-steps per interval (K).
    pub fn substeps(&self) -> usize {
        self.substeps
    }

    /// The pose after sub-step `k` of `K` of action `a` from `pose` (k = K is the full
    /// interval).
    pub fn substep_pose(&self, pose: &Pose, a: Action, k: usize) -> Pose {
        arc(pose, a.w, a.v, self.dt * k as f32 / self.substeps as f32)
    }

    /// The sub-step poses of one interval of action `a` from `pose`: sub-steps 1..=K, the
    /// last the pose after the whole interval.
    pub fn interval_poses(&self, pose: Pose, a: Action) -> impl Iterator<Item = Pose> + '_ {
        (1..=self.substeps).map(move |k| self.substep_pose(&pose, a, k))
    }

    /// The one walk replay: the sub-step poses of the action indices `walk` driven from
    /// `start` for whole intervals, `start` first (K per action). An index outside the
    /// set ends the walk there.
    pub fn replay_walk(&self, start: Pose, walk: &[u8]) -> Vec<Pose> {
        let mut poses = Vec::with_capacity(1 + walk.len() * self.substeps);
        poses.push(start);
        let mut p = start;
        for &a in walk {
            let Some(action) = self.get(a as usize) else { break };
            poses.extend(self.interval_poses(p, action));
            p = *poses.last().unwrap_or(&p);
        }
        poses
    }

    /// The command for action `a` that is safe to hold (docs/SERVING.md, "Safe to hold"): a
    /// real base holds a Twist until the next one arrives, so the command answered for an
    /// action the mask allows for only `fraction` of the interval is the same arc driven
    /// slower — (w, v) scaled by `fraction · dt / (dt + latency)` — and, held for the whole
    /// interval plus `latency` seconds, it ends at (or short of) the last safe sub-step the
    /// simulator's masked robot would stop at. A fully allowed action is scaled by
    /// `dt / (dt + latency)` only (1 with no latency). The fraction is clamped to [0, 1];
    /// NaN or a negative latency read as 0.
    pub fn hold_command(&self, a: Action, fraction: f32, latency: f32) -> Action {
        let f = if fraction.is_nan() { 0.0 } else { fraction.clamp(0.0, 1.0) };
        let l = if latency.is_nan() { 0.0 } else { latency.max(0.0) };
        let s = f * self.dt / (self.dt + l);
        Action { w: a.w * s, v: a.v * s }
    }

    /// How much more room the mask must keep when a new command takes effect `latency`
    /// seconds after its scan, `previous` running meanwhile: the farthest any point of the
    /// footprint moves under `previous` in that time, `latency · (|v| + |w| · R)` with R the
    /// circumscribed radius. `escape serve --hold-latency` and `escape eval --base hold
    /// --latency` take a command's safe fraction from the scan with this more margin.
    pub fn latency_margin(robot: &RobotConfig, previous: Action, latency: f32) -> f32 {
        let r = robot.circumscribed_radius();
        let l = if latency.is_nan() { 0.0 } else { latency.max(0.0) };
        let (v, w) = (previous.v.abs(), previous.w.abs());
        if !(v.is_finite() && w.is_finite()) {
            return l * (robot.v_max + robot.w_max * r);
        }
        l * (v.min(robot.v_max) + w.min(robot.w_max) * r)
    }

    /// A short human name, for logs and tables: `rot+`, `r0.32 fwd-left`, ...
    pub fn name(&self, index: usize) -> String {
        match index {
            0 => "rotate-left".into(),
            1 => "rotate-right".into(),
            i if i < self.actions.len() => {
                let a = self.actions[i];
                let r = (a.v / a.w).abs();
                let dir = if a.v > 0.0 { "fwd" } else { "rev" };
                let side = if (a.w > 0.0) == (a.v > 0.0) { "left" } else { "right" };
                format!("r{r:.2} {dir}-{side}")
            }
            _ => format!("invalid({index})"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_walk_replays_into_k_substeps_per_action_and_stops_at_a_bad_index() {
        let set = ActionSet::new(&RobotConfig::default(), &ActionsConfig::default());
        let start = Pose::new(0.5, 0.25, -1.0);
        let walk = [0u8, 5, 12, 41];
        let poses = set.replay_walk(start, &walk);
        assert_eq!(poses.len(), 1 + walk.len() * set.substeps());
        assert_eq!(poses[0], start);
        let mut p = start;
        for (i, &a) in walk.iter().enumerate() {
            let action = set.get(a as usize).unwrap();
            for k in 1..=set.substeps() {
                assert_eq!(poses[i * set.substeps() + k], set.substep_pose(&p, action, k));
            }
            p = set.substep_pose(&p, action, set.substeps());
        }
        assert_eq!(*poses.last().unwrap(), p);
        let cut = set.replay_walk(start, &[0, 200, 5]);
        assert_eq!(cut.len(), 1 + set.substeps(), "an index outside the set ends the walk");
    }

    /// A held scaled command ends where the masked robot stops: scaling (w, v) by f and
    /// driving the whole interval is driving the full command for f of it.
    #[test]
    fn a_held_scaled_command_ends_at_the_safe_substep() {
        let set = ActionSet::new(&RobotConfig::default(), &ActionsConfig::default());
        let start = Pose::new(1.0, -2.0, 0.7);
        for i in 0..set.len() {
            let a = set.get(i).unwrap();
            for k in 0..=set.substeps() {
                let f = k as f32 / set.substeps() as f32;
                let held = set.hold_command(a, f, 0.0);
                let end = arc(&start, held.w, held.v, set.dt());
                let safe = set.substep_pose(&start, a, k);
                assert!((end.x - safe.x).abs() < 1e-5 && (end.y - safe.y).abs() < 1e-5, "action {i} f {f}");
                assert!(crate::geometry::wrap_angle(end.theta - safe.theta).abs() < 1e-5);
            }
            // With latency, held for dt + latency it still ends at the safe sub-step.
            let held = set.hold_command(a, 0.6, 0.15);
            let end = arc(&start, held.w, held.v, set.dt() + 0.15);
            let safe = set.substep_pose(&start, a, 6);
            assert!(
                (end.x - safe.x).abs() < 1e-5 && (end.y - safe.y).abs() < 1e-5,
                "action {i} with latency"
            );
        }
        let a = set.get(5).unwrap();
        assert_eq!(set.hold_command(a, f32::NAN, 0.0), Action { w: 0.0, v: 0.0 });
        assert_eq!(set.hold_command(a, 2.0, f32::NAN), a);
    }

    #[test]
    fn the_42_actions_in_order() {
        let set = ActionSet::new(&RobotConfig::default(), &ActionsConfig::default());
        assert_eq!(set.len(), 42);
        assert_eq!(set.get(0), Some(Action { w: 1.0, v: 0.0 }));
        assert_eq!(set.get(1), Some(Action { w: -1.0, v: 0.0 }));
        // i = 0: r = 0.01 -> w = min(1, 30) = 1, v = min(0.3, 0.01) = 0.01.
        assert_eq!(set.get(2), Some(Action { w: 1.0, v: 0.01 }));
        assert_eq!(set.get(3), Some(Action { w: -1.0, v: 0.01 }));
        assert_eq!(set.get(4), Some(Action { w: 1.0, v: -0.01 }));
        assert_eq!(set.get(5), Some(Action { w: -1.0, v: -0.01 }));
        // i = 5: r = 0.32 -> w = 0.3 / 0.32 = 0.9375, v = 0.3.
        let a = set.get(2 + 4 * 5).unwrap();
        assert!((a.w - 0.9375).abs() < 1e-6 && (a.v - 0.3).abs() < 1e-6);
        // i = 9: r = 5.12, the straightest.
        let a = set.get(41).unwrap();
        assert!((a.w + 0.3 / 5.12).abs() < 1e-6 && (a.v + 0.3).abs() < 1e-6);
        for (i, a) in set.actions().iter().enumerate().skip(2) {
            let r = 0.01 * 2f32.powi(((i - 2) / 4) as i32);
            assert!(((a.v / a.w).abs() - r).abs() < 1e-4 * r.max(1.0), "action {i}");
            assert!(a.w.abs() <= 1.0 + 1e-6 && a.v.abs() <= 0.3 + 1e-6);
        }
        assert_eq!(set.name(0), "rotate-left");
        assert_eq!(set.name(4), "r0.01 rev-right");
        assert_eq!(set.name(41), "r5.12 rev-left");
        assert!(set.get(42).is_none());
    }
}
