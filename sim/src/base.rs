//! The base model: a differential drive that ramps to each velocity command at its
//! acceleration limits, as ros2_control's diff_drive_controller and Nav2's velocity_smoother
//! make a real base do, instead of reaching it at once.
//!
//! Each axis (linear x, angular z) moves towards its command on its own: at `max_accel`
//! while the speed grows in magnitude, at `max_decel` while it shrinks or changes sign (the
//! rule of Nav2's velocity_smoother). The pose follows the mean velocity of each short
//! integration step along an exact arc ([`crate::robot::arc`]); at 40 steps a second (25 ms)
//! the end pose is within a fraction of a millimetre of the exact solution.
//!
//! The same integrator drives `escape eval --base accel` (the judge: nothing enforces the
//! mask there) and sweeps the footprint for the safe commands of [`crate::safety`], so what
//! the mask checks is what the base does.

use crate::actions::Action;
use crate::config::RobotConfig;
use crate::geometry::Pose;

/// A base's acceleration limits, all > 0 (infinite: it reaches the speed at once).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Linear acceleration while speeding up, m/s².
    pub accel_v: f32,
    /// Angular acceleration while speeding up, rad/s².
    pub accel_w: f32,
    /// Linear deceleration while slowing down or reversing, m/s² (a magnitude).
    pub decel_v: f32,
    /// Angular deceleration, rad/s² (a magnitude).
    pub decel_w: f32,
}

impl Limits {
    /// `[robot] max_accel` / `max_decel`, in Nav2's form `[x, y, theta]` (decelerations
    /// negative); y is ignored on a differential drive.
    pub fn from_config(robot: &RobotConfig) -> Self {
        Self {
            accel_v: robot.max_accel[0],
            accel_w: robot.max_accel[2],
            decel_v: -robot.max_decel[0],
            decel_w: -robot.max_decel[2],
        }
    }

    /// The bases the mask is swept for ([`SWEPT_BASES`] of them): these limits; each of
    /// acceleration and deceleration also unlimited (the four corners of "at least this
    /// hard"); and both scaled together by 1.5 to 8 between. A base that brakes harder
    /// starts reversing and straightens out sooner, one that accelerates harder gets
    /// further along: the paths of bases between the corners are not between the corners'
    /// paths (two paths can pass either side of a chair leg that one between them hits), so
    /// the family is sampled densely enough that neighbours differ by less than the margin.
    pub fn swept(self) -> [Self; SWEPT_BASES] {
        let inf = f32::INFINITY;
        let scaled = |s: f32| Self {
            accel_v: self.accel_v * s,
            accel_w: self.accel_w * s,
            decel_v: self.decel_v * s,
            decel_w: self.decel_w * s,
        };
        [
            self,
            Self { accel_v: inf, accel_w: inf, ..self },
            Self { decel_v: inf, decel_w: inf, ..self },
            Self { accel_v: inf, accel_w: inf, decel_v: inf, decel_w: inf },
            scaled(1.5),
            scaled(2.25),
            scaled(3.4),
            scaled(5.0),
            scaled(8.0),
        ]
    }

    /// Time to come to rest from `velocity` under a zero command.
    pub fn stopping_time(&self, velocity: Action) -> f32 {
        (velocity.v.abs() / self.decel_v).max(velocity.w.abs() / self.decel_w)
    }
}

/// How many bases [`Limits::swept`] gives.
pub const SWEPT_BASES: usize = 9;

/// The base's pose and its actual velocity (what odometry's twist reports).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaseState {
    pub pose: Pose,
    pub velocity: Action,
}

/// One axis over `h` seconds from `cur` towards `target`: the new speed and the distance
/// covered (the integral of the piecewise-linear speed).
pub fn ramp(cur: f32, target: f32, accel: f32, decel: f32, h: f32) -> (f32, f32) {
    let (mut x, mut left, mut dist) = (cur, h, 0.0f32);
    // At most three phases: slow to 0 (a sign change), speed up, reach the target.
    for _ in 0..4 {
        if x == target || left <= 0.0 {
            break;
        }
        let speeding_up = x * target >= 0.0 && target.abs() > x.abs();
        let rate = if speeding_up { accel } else { decel };
        // Through a sign change the speed first falls to 0 at the deceleration.
        let goal = if !speeding_up && x * target < 0.0 { 0.0 } else { target };
        if !rate.is_finite() {
            x = goal;
            continue;
        }
        let tau = (goal - x).abs() / rate;
        if tau >= left {
            let next = x + (goal - x).signum() * rate * left;
            dist += 0.5 * (x + next) * left;
            x = next;
            left = 0.0;
        } else {
            dist += 0.5 * (x + goal) * tau;
            left -= tau;
            x = goal;
        }
    }
    if left > 0.0 {
        dist += x * left;
    }
    (x, dist)
}

/// Integration steps per second of driving: 40 (25 ms; 20 per default 0.5 s interval). The
/// judge of `escape eval --base accel` checks collision at every step, the mask every
/// second one.
pub const STEPS_PER_SECOND: f32 = 40.0;

impl BaseState {
    pub fn at_rest(pose: Pose) -> Self {
        Self { pose, velocity: Action { w: 0.0, v: 0.0 } }
    }

    /// Drives `command` for `duration` seconds at `limits` in `n` equal steps, calling
    /// `visit` after each with the state reached.
    pub fn drive_steps(
        &mut self,
        limits: &Limits,
        command: Action,
        duration: f32,
        n: usize,
        visit: &mut dyn FnMut(&BaseState),
    ) {
        if duration.is_nan() || duration <= 0.0 || n == 0 {
            return;
        }
        let h = duration / n as f32;
        for _ in 0..n {
            let (v, dv) = ramp(self.velocity.v, command.v, limits.accel_v, limits.decel_v, h);
            let (w, dw) = ramp(self.velocity.w, command.w, limits.accel_w, limits.decel_w, h);
            self.pose = crate::robot::arc(&self.pose, dw / h, dv / h, h);
            self.velocity = Action { w, v };
            visit(self);
        }
    }

    /// As [`Self::drive_steps`] with [`STEPS_PER_SECOND`] (at least one step).
    pub fn drive(
        &mut self,
        limits: &Limits,
        command: Action,
        duration: f32,
        visit: &mut dyn FnMut(&BaseState),
    ) {
        let n = (duration * STEPS_PER_SECOND).ceil().max(1.0) as usize;
        self.drive_steps(limits, command, duration, n, visit);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> Limits {
        Limits { accel_v: 1.0, accel_w: 2.0, decel_v: 1.5, decel_w: 3.0 }
    }

    #[test]
    fn one_axis_ramps_and_brakes_at_its_limits() {
        // From rest to 0.3 at 1 m/s²: 0.3 s to reach it, 0.045 m meanwhile.
        let (v, d) = ramp(0.0, 0.3, 1.0, 1.5, 0.3);
        assert!((v - 0.3).abs() < 1e-6 && (d - 0.045).abs() < 1e-6, "{v} {d}");
        // Half way.
        let (v, d) = ramp(0.0, 0.3, 1.0, 1.5, 0.15);
        assert!((v - 0.15).abs() < 1e-6 && (d - 0.01125).abs() < 1e-6);
        // Reached mid-step, then held.
        let (v, d) = ramp(0.0, 0.3, 1.0, 1.5, 0.5);
        assert!((v - 0.3).abs() < 1e-6 && (d - (0.045 + 0.06)).abs() < 1e-6);
        // Braking uses the deceleration: 0.3 -> 0 in 0.2 s, 0.03 m.
        let (v, d) = ramp(0.3, 0.0, 1.0, 1.5, 1.0);
        assert!(v == 0.0 && (d - 0.03).abs() < 1e-6, "{v} {d}");
        // Reversing: decelerate to 0 (0.2 s, +0.03 m), then accelerate backwards for 0.1 s.
        let (v, d) = ramp(0.3, -0.3, 1.0, 1.5, 0.3);
        assert!((v + 0.1).abs() < 1e-6 && (d - (0.03 - 0.005)).abs() < 1e-6, "{v} {d}");
        // Unlimited acceleration jumps to the command.
        let (v, d) = ramp(0.0, 0.3, f32::INFINITY, 1.5, 0.5);
        assert!(v == 0.3 && (d - 0.15).abs() < 1e-6);
    }

    #[test]
    fn unlimited_limits_drive_the_exact_arc() {
        let inf = Limits {
            accel_v: f32::INFINITY,
            accel_w: f32::INFINITY,
            decel_v: f32::INFINITY,
            decel_w: f32::INFINITY,
        };
        let start = Pose::new(0.3, -0.2, 0.8);
        let mut s = BaseState::at_rest(start);
        s.drive(&inf, Action { w: 0.9375, v: 0.3 }, 0.5, &mut |_| {});
        let exact = crate::robot::arc(&start, 0.9375, 0.3, 0.5);
        assert!(s.pose.position().distance(exact.position()) < 1e-5, "{:?} vs {exact:?}", s.pose);
    }

    #[test]
    fn a_ramped_straight_move_and_its_stop_cover_the_closed_form_distance() {
        let l = limits();
        let mut s = BaseState::at_rest(Pose::default());
        s.drive(&l, Action { w: 0.0, v: 0.3 }, 0.5, &mut |_| {});
        // 0.045 m ramping up, then 0.2 s at 0.3.
        assert!((s.pose.x - 0.105).abs() < 1e-5, "{:?}", s.pose);
        let t = l.stopping_time(s.velocity);
        assert!((t - 0.2).abs() < 1e-6);
        s.drive(&l, Action { w: 0.0, v: 0.0 }, t, &mut |_| {});
        assert!((s.pose.x - 0.135).abs() < 1e-5 && s.velocity.v.abs() < 1e-6, "{:?}", s);
    }
}
