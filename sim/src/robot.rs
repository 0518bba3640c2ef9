//! The robot: a rectangular footprint centred on the rotation centre, and the exact arc a
//! differential drive follows under a constant (w, v) command (paper eq. 3).

use crate::config::RobotConfig;
use crate::geometry::{Pose, convex_intersection_area};
use glam::Vec2;

/// The robot's rectangular footprint, centred on the rotation centre and the lidar.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Footprint {
    /// Half the length (x) and half the width (y), metres.
    pub half_extents: Vec2,
}

impl Footprint {
    pub fn from_config(robot: &RobotConfig) -> Self {
        Self { half_extents: Vec2::new(0.5 * robot.length, 0.5 * robot.width) }
    }

    /// Radius of the circle through the corners.
    pub fn circumscribed_radius(&self) -> f32 {
        self.half_extents.length()
    }

    /// Radius of the largest circle inside.
    pub fn inscribed_radius(&self) -> f32 {
        self.half_extents.min_element()
    }

    pub fn area(&self) -> f32 {
        4.0 * self.half_extents.x * self.half_extents.y
    }

    /// The four corners at `pose`, counter-clockwise, starting rear-right.
    pub fn corners(&self, pose: &Pose) -> [Vec2; 4] {
        let h = self.half_extents;
        [
            pose.transform_point(Vec2::new(-h.x, -h.y)),
            pose.transform_point(Vec2::new(h.x, -h.y)),
            pose.transform_point(Vec2::new(h.x, h.y)),
            pose.transform_point(Vec2::new(-h.x, h.y)),
        ]
    }

    /// Intersection over union of this footprint at `a` and at `b`.
    pub fn iou(&self, a: &Pose, b: &Pose) -> f32 {
        let d = a.position().distance(b.position());
        if d >= 2.0 * self.circumscribed_radius() {
            return 0.0;
        }
        let inter = convex_intersection_area(&self.corners(a), &self.corners(b));
        let union = 2.0 * self.area() - inter;
        if union <= 0.0 { 0.0 } else { (inter / union).clamp(0.0, 1.0) }
    }

    pub fn to_parry(&self) -> parry2d::shape::Cuboid {
        parry2d::shape::Cuboid::new(self.half_extents)
    }
}

/// sin(u) / u, accurate near 0.
fn sinc(u: f32) -> f32 {
    if u.abs() < 1e-3 { 1.0 - u * u / 6.0 } else { u.sin() / u }
}

/// The pose reached from `pose` after `t` seconds at constant angular speed `w` and linear
/// speed `v`: the exact arc of the paper's equation (3), a straight line when `w` is 0 and a
/// rotation in place when `v` is 0.
///
/// Written in chord form, `x' = x + v t sinc(w t / 2) cos(theta + w t / 2)` (likewise y),
/// which is the same arc as eq. (3) but keeps its precision in f32 for nearly straight
/// motion, where `v / w (sin theta' - sin theta)` cancels catastrophically.
pub fn arc(pose: &Pose, w: f32, v: f32, t: f32) -> Pose {
    let half = 0.5 * w * t;
    let chord = v * t * sinc(half);
    let (s, c) = (pose.theta + half).sin_cos();
    Pose::new(pose.x + chord * c, pose.y + chord * s, crate::geometry::wrap_angle(pose.theta + w * t))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::wrap_angle;

    /// The closed form the other way round: the robot runs on a circle of radius v/w about a
    /// centre to its left (w and v of the same sign) or right.
    fn on_circle(p: &Pose, w: f32, v: f32, t: f32) -> Pose {
        let r = v / w;
        let centre = Vec2::new(p.x - r * p.theta.sin(), p.y + r * p.theta.cos());
        let phi = p.theta + w * t;
        Pose::new(centre.x + r * phi.sin(), centre.y - r * phi.cos(), wrap_angle(phi))
    }

    fn close(a: &Pose, b: &Pose, tol: f32) -> bool {
        (a.x - b.x).abs() < tol && (a.y - b.y).abs() < tol && wrap_angle(a.theta - b.theta).abs() < tol
    }

    #[test]
    fn arc_matches_the_circle() {
        let start = Pose::new(1.0, 2.0, 0.4);
        for (w, v) in [(1.0, 0.01), (-1.0, 0.3), (0.4, -0.3), (-0.05, -0.2), (1.0, 0.3)] {
            for t in [0.05, 0.25, 0.5, 3.0] {
                let a = arc(&start, w, v, t);
                let b = on_circle(&start, w, v, t);
                assert!(close(&a, &b, 1e-5), "w {w} v {v} t {t}: {a:?} vs {b:?}");
                // The distance from the turning centre stays |v / w|.
                let r = v / w;
                let c = Vec2::new(start.x - r * start.theta.sin(), start.y + r * start.theta.cos());
                assert!((a.position().distance(c) - r.abs()).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn arc_matches_numerical_integration() {
        // Unicycle ODE x' = v cos(theta), y' = v sin(theta), theta' = w, midpoint rule in f64.
        for (w, v) in [(1.0f64, 0.01f64), (-0.9375, 0.3), (0.117, -0.3), (1.0, 0.0), (0.0, 0.3)] {
            let (mut x, mut y, mut th) = (0.2f64, -0.1f64, -1.0f64);
            let n = 20_000;
            let h = 0.5 / n as f64;
            for _ in 0..n {
                let mid = th + 0.5 * h * w;
                x += h * v * mid.cos();
                y += h * v * mid.sin();
                th += h * w;
            }
            let a = arc(&Pose::new(0.2, -0.1, -1.0), w as f32, v as f32, 0.5);
            assert!(close(&a, &Pose::new(x as f32, y as f32, th as f32), 1e-5), "w {w} v {v}: {a:?}");
        }
    }

    #[test]
    fn straight_line_and_rotation_in_place() {
        let start = Pose::new(-1.0, 0.5, 2.0);
        let s = arc(&start, 0.0, 0.3, 0.5);
        assert!(close(&s, &Pose::new(-1.0 + 0.15 * 2f32.cos(), 0.5 + 0.15 * 2f32.sin(), 2.0), 1e-6));
        let r = arc(&start, -1.0, 0.0, 0.5);
        assert!(close(&r, &Pose::new(-1.0, 0.5, 1.5), 1e-6));
        // Continuity: a tiny w is (almost) the straight line.
        let tiny = arc(&start, 1e-5, 0.3, 0.5);
        assert!(close(&tiny, &s, 1e-5), "{tiny:?} vs {s:?}");
        // Reverse retraces forward.
        let fwd = arc(&start, 0.5, 0.2, 0.5);
        let back = arc(&fwd, -0.5, -0.2, 0.5);
        assert!(close(&back, &start, 1e-5));
    }

    #[test]
    fn footprint_measures_and_iou() {
        let f = Footprint::from_config(&RobotConfig::default());
        assert!((f.circumscribed_radius() - 0.247_487).abs() < 1e-5);
        assert!((f.inscribed_radius() - 0.175).abs() < 1e-6);
        let p = Pose::new(0.0, 0.0, 0.3);
        assert!((f.iou(&p, &p) - 1.0).abs() < 1e-5);
        // Shifted by half a side along its own x: overlap 1/2, IoU 1/3.
        let q = p.compose(&Pose::new(0.175, 0.0, 0.0));
        assert!((f.iou(&p, &q) - 1.0 / 3.0).abs() < 1e-4);
        assert_eq!(f.iou(&p, &Pose::new(1.0, 0.0, 0.0)), 0.0);
    }
}
