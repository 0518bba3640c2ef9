//! What the policy sees (paper "State Representation", SPEC section 5): the scan divided by
//! range_max, the target as (d, cos theta_t, sin theta_t, cos phi_t, sin phi_t) in the robot
//! frame, and the action mask. No map.

use crate::geometry::{Pose, wrap_angle};

/// Length of the target encoding.
pub const TARGET_LEN: usize = 5;

/// One observation, in the network's units.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Observation {
    /// Ranges divided by range_max, in [0, 1], beam 0 along the heading.
    pub lidar: Vec<f32>,
    /// (d / distance_scale, cos theta_t, sin theta_t, cos phi_t, sin phi_t).
    pub target: [f32; TARGET_LEN],
    /// The action mask, fraction of the interval each action may run, in [0, 1].
    pub mask: Vec<f32>,
}

impl Observation {
    /// Total number of values: beams + 5 + actions.
    pub fn len(&self) -> usize {
        self.lidar.len() + TARGET_LEN + self.mask.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The one assembly of what the policy sees, in the simulator ([`crate::Env`]) and on a
    /// real robot (`escape serve`) alike: `lidar` already in the network's units (range /
    /// range_max), the target pose encoded in the frame of the robot at `robot`, and the
    /// mask's fractions.
    pub fn assemble(
        lidar: Vec<f32>,
        robot: &Pose,
        target: &Pose,
        distance_scale: f32,
        mask: &crate::mask::ActionMask,
    ) -> Self {
        Self { lidar, target: encode_target(robot, target, distance_scale), mask: mask.fractions().collect() }
    }

    /// lidar, then target, then mask, as one vector.
    pub fn to_flat(&self) -> Vec<f32> {
        let mut v = Vec::with_capacity(self.len());
        v.extend_from_slice(&self.lidar);
        v.extend_from_slice(&self.target);
        v.extend_from_slice(&self.mask);
        v
    }
}

/// The target encoding for a robot at `robot` and a target pose `target` (world frame).
/// theta_t is the bearing of the target position, phi_t the target heading minus the
/// robot heading.
pub fn encode_target(robot: &Pose, target: &Pose, distance_scale: f32) -> [f32; TARGET_LEN] {
    let rel = robot.inverse_transform_point(target.position());
    let d = rel.length();
    let bearing = if d > 0.0 { rel.y.atan2(rel.x) } else { 0.0 };
    let phi = wrap_angle(target.theta - robot.theta);
    [d / distance_scale, bearing.cos(), bearing.sin(), phi.cos(), phi.sin()]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn target_in_the_robot_frame() {
        // Robot at (1, 1) facing +y; target at (1, 3) facing -x: 2 m straight ahead, heading
        // +90 degrees relative.
        let t = encode_target(
            &Pose::new(1.0, 1.0, std::f32::consts::FRAC_PI_2),
            &Pose::new(1.0, 3.0, std::f32::consts::PI),
            5.0,
        );
        let want = [0.4, 1.0, 0.0, 0.0, 1.0];
        for (a, b) in t.iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{t:?}");
        }
        // Target behind and to the right.
        let t = encode_target(&Pose::new(0.0, 0.0, 0.0), &Pose::new(-1.0, -1.0, 0.0), 1.0);
        assert!((t[0] - 2f32.sqrt()).abs() < 1e-5);
        let k = std::f32::consts::FRAC_1_SQRT_2;
        assert!((t[1] + k).abs() < 1e-5 && (t[2] + k).abs() < 1e-5);
    }
}
