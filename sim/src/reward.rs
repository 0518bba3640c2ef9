//! The reward (paper "Reward Design", SPEC section 7), reported by part so that a learning
//! curve can show which term drives the return.

use crate::config::RewardConfig;
use serde::{Deserialize, Serialize};

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// IoU(robot, target) reached `success_iou`.
    Success,
    /// The exact footprint met an obstacle at a sub-step.
    Collision,
    /// Every action was invalid: the robot cannot move safely.
    Stuck,
    /// `max_steps` steps without another ending (the only truncation).
    Timeout,
}

impl Outcome {
    /// Gymnasium's `terminated`: the task itself ended, so the value beyond is 0. A timeout
    /// is `truncated` instead: the learner must bootstrap through it.
    pub fn terminated(self) -> bool {
        !matches!(self, Outcome::Timeout)
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Outcome::Success => "success",
            Outcome::Collision => "collision",
            Outcome::Stuck => "stuck",
            Outcome::Timeout => "timeout",
        }
    }
}

/// One step's reward, by part, each already multiplied by `reward_scale`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RewardParts {
    /// -w_time * tanh(t / T).
    pub time: f32,
    /// w_dist * (d_prev - d) / max(d_0, 1 m).
    pub distance: f32,
    /// w_iou * max(0, IoU_t - max IoU so far).
    pub iou: f32,
    /// The terminal reward of the outcome, if the episode ended.
    pub terminal: f32,
    /// -w_reverse * the metres driven in reverse this step (the prefer-forward term).
    #[serde(default)]
    pub reverse: f32,
}

impl RewardParts {
    pub fn total(&self) -> f32 {
        self.time + self.distance + self.iou + self.terminal + self.reverse
    }
}

/// The metres of `poses` (one interval's, from `from`) the centre drove against the
/// heading: each sub-step's displacement counted where it points behind the robot.
pub fn reversed_metres(from: crate::geometry::Pose, poses: &[crate::geometry::Pose]) -> f32 {
    let mut last = from;
    let mut back = 0.0;
    for p in poses {
        let d = p.position() - last.position();
        if d.dot(glam::Vec2::from_angle(last.lerp(p, 0.5).theta)) < 0.0 {
            back += d.length();
        }
        last = *p;
    }
    back
}

/// The per-episode state the reward needs: the first distance, the last one and the best IoU.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RewardTracker {
    d0: f32,
    d_prev: f32,
    best_iou: f32,
}

impl RewardTracker {
    pub fn new(distance: f32, iou: f32) -> Self {
        Self { d0: distance, d_prev: distance, best_iou: iou }
    }

    /// The reward of step `t` (1-based) that left the robot `distance` from the target with
    /// IoU `iou`, ending with `outcome` if it ended.
    pub fn step(
        &mut self,
        cfg: &RewardConfig,
        t: u32,
        distance: f32,
        iou: f32,
        outcome: Option<Outcome>,
    ) -> RewardParts {
        let s = cfg.reward_scale;
        let time = -cfg.w_time * (t as f32 / cfg.time_horizon).tanh();
        let progress = cfg.w_dist * (self.d_prev - distance) / self.d0.max(1.0);
        let gain = cfg.w_iou * (iou - self.best_iou).max(0.0);
        self.d_prev = distance;
        self.best_iou = self.best_iou.max(iou);
        let terminal = match outcome {
            None => 0.0,
            Some(Outcome::Success) => cfg.success,
            Some(Outcome::Collision) => cfg.collision,
            Some(Outcome::Stuck) => cfg.stuck,
            Some(Outcome::Timeout) => cfg.timeout,
        };
        RewardParts {
            time: s * time,
            distance: s * progress,
            iou: s * gain,
            terminal: s * terminal,
            reverse: 0.0,
        }
    }

    /// As [`Self::step`], with the prefer-forward term for `reversed` metres driven in reverse.
    pub fn step_driven(
        &mut self,
        cfg: &RewardConfig,
        t: u32,
        (distance, iou): (f32, f32),
        outcome: Option<Outcome>,
        reversed: f32,
    ) -> RewardParts {
        let mut parts = self.step(cfg, t, distance, iou, outcome);
        parts.reverse = -cfg.reward_scale * cfg.w_reverse * reversed;
        parts
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parts_by_hand() {
        let cfg = RewardConfig::default();
        let mut r = RewardTracker::new(2.0, 0.0);
        // Step 1: 0.1 m closer, IoU 0.
        let p = r.step(&cfg, 1, 1.9, 0.0, None);
        assert!((p.time - 0.1 * -(1.0f32 / 2000.0).tanh()).abs() < 1e-7);
        assert!((p.distance - 0.1 * 5.0 * 0.1 / 2.0).abs() < 1e-6);
        assert_eq!(p.iou, 0.0);
        // Step 2: IoU rises to 0.3, then falls: only the rise above the best is rewarded.
        let p = r.step(&cfg, 2, 1.9, 0.3, None);
        assert!((p.iou - 0.1 * 10.0 * 0.3).abs() < 1e-6 && p.distance == 0.0);
        let p = r.step(&cfg, 3, 1.95, 0.2, None);
        assert_eq!(p.iou, 0.0);
        assert!(p.distance < 0.0);
        let p = r.step(&cfg, 4, 1.95, 0.7, Some(Outcome::Success));
        assert!((p.iou - 0.1 * 10.0 * 0.4).abs() < 1e-6);
        assert!((p.terminal - 5.0).abs() < 1e-6);
        // d_0 below 1 m divides by 1 m.
        let mut short = RewardTracker::new(0.5, 0.0);
        assert!((short.step(&cfg, 1, 0.4, 0.0, None).distance - 0.1 * 5.0 * 0.1).abs() < 1e-6);
        assert!(Outcome::Collision.terminated() && !Outcome::Timeout.terminated());
    }

    #[test]
    fn reversing_costs_what_the_weight_says() {
        use crate::geometry::Pose;
        let cfg = RewardConfig { w_reverse: 2.0, ..RewardConfig::default() };
        let from = Pose::new(0.0, 0.0, 0.0);
        // 0.3 m backwards in three sub-steps, then 0.1 m forwards: 0.3 m reversed.
        let poses = [-0.1f32, -0.2, -0.3, -0.2].map(|x| Pose::new(x, 0.0, 0.0));
        assert!((reversed_metres(from, &poses) - 0.3).abs() < 1e-6);
        // Turning in place drives nothing in reverse; a forward arc neither.
        assert_eq!(reversed_metres(from, &[Pose::new(0.0, 0.0, 0.5), Pose::new(0.0, 0.0, 1.0)]), 0.0);
        assert_eq!(reversed_metres(from, &[Pose::new(0.1, 0.02, 0.2), Pose::new(0.2, 0.06, 0.4)]), 0.0);
        let mut r = RewardTracker::new(2.0, 0.0);
        let p = r.step_driven(&cfg, 1, (2.0, 0.0), None, 0.3);
        assert!((p.reverse - -0.1 * 2.0 * 0.3).abs() < 1e-6);
        assert!((p.total() - (p.time + p.reverse)).abs() < 1e-7);
        // Weight 0: the paper's reward, bit for bit.
        let mut a = RewardTracker::new(2.0, 0.0);
        let mut b = RewardTracker::new(2.0, 0.0);
        let zero = RewardConfig { w_reverse: 0.0, ..RewardConfig::default() };
        assert_eq!(
            a.step_driven(&zero, 1, (1.9, 0.1), None, 0.3).total(),
            b.step(&zero, 1, 1.9, 0.1, None).total()
        );
    }
}
