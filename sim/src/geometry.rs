//! Planar poses and the few pieces of polygon geometry the simulator needs (convex
//! clipping for IoU, a fast `atan2` for the lidar sweep).

use glam::Vec2;
use serde::{Deserialize, Serialize};
use std::f32::consts::{PI, TAU};

/// A pose in the plane: position in metres, heading in radians (REP 103: x forward, y left,
/// counter-clockwise positive).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose {
    pub x: f32,
    pub y: f32,
    pub theta: f32,
}

/// `x,y,theta` (metres, radians): three finite numbers, as a command line gives a pose.
impl std::str::FromStr for Pose {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let v: Vec<f32> = s
            .split(',')
            .map(|p| p.trim().parse::<f32>().map_err(|e| format!("{p:?}: {e}")))
            .collect::<Result<_, _>>()?;
        match v[..] {
            [x, y, theta] if v.iter().all(|x| x.is_finite()) => Ok(Pose::new(x, y, theta)),
            _ => Err(format!("expected x,y,theta (three finite numbers), got {s:?}")),
        }
    }
}

impl Pose {
    pub const fn new(x: f32, y: f32, theta: f32) -> Self {
        Self { x, y, theta }
    }

    pub fn position(&self) -> Vec2 {
        Vec2::new(self.x, self.y)
    }

    /// Unit vector along the heading.
    pub fn heading(&self) -> Vec2 {
        let (s, c) = self.theta.sin_cos();
        Vec2::new(c, s)
    }

    /// A point given in this pose's frame, in the parent frame.
    pub fn transform_point(&self, p: Vec2) -> Vec2 {
        let (s, c) = self.theta.sin_cos();
        Vec2::new(self.x + c * p.x - s * p.y, self.y + s * p.x + c * p.y)
    }

    /// A point given in the parent frame, in this pose's frame.
    pub fn inverse_transform_point(&self, p: Vec2) -> Vec2 {
        let (s, c) = self.theta.sin_cos();
        let d = p - self.position();
        Vec2::new(c * d.x + s * d.y, -s * d.x + c * d.y)
    }

    /// `other` (given in this pose's frame) composed onto this pose.
    pub fn compose(&self, other: &Pose) -> Pose {
        let p = self.transform_point(other.position());
        Pose::new(p.x, p.y, wrap_angle(self.theta + other.theta))
    }

    /// `other` expressed in this pose's frame.
    pub fn relative(&self, other: &Pose) -> Pose {
        let p = self.inverse_transform_point(other.position());
        Pose::new(p.x, p.y, wrap_angle(other.theta - self.theta))
    }

    /// The pose a fraction `f` of the way from `self` to `b` (positions linear, the heading
    /// along the shorter turn).
    pub fn lerp(&self, b: &Pose, f: f32) -> Pose {
        Pose::new(
            self.x + f * (b.x - self.x),
            self.y + f * (b.y - self.y),
            wrap_angle(self.theta + f * wrap_angle(b.theta - self.theta)),
        )
    }

    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.theta.is_finite()
    }

    pub fn to_parry(&self) -> parry2d::math::Pose {
        parry2d::math::Pose::new(self.position(), self.theta)
    }
}

/// Wraps an angle to (-pi, pi].
pub fn wrap_angle(a: f32) -> f32 {
    let mut a = a % TAU;
    if a > PI {
        a -= TAU;
    } else if a <= -PI {
        a += TAU;
    }
    a
}

/// 2D cross product (z of the 3D one).
#[inline]
pub fn cross(a: Vec2, b: Vec2) -> f32 {
    a.x * b.y - a.y * b.x
}

/// `atan2(y, x)` mapped to [0, 2*pi), with an absolute error below 5e-4 rad. Several times
/// faster than `f32::atan2`; the lidar sweep only uses it to choose which beams to test, with
/// a beam of slack, so the error never changes a range.
#[inline]
pub fn fast_angle(y: f32, x: f32) -> f32 {
    let ax = x.abs();
    let ay = y.abs();
    let (mn, mx) = if ax < ay { (ax, ay) } else { (ay, ax) };
    if mx == 0.0 {
        return 0.0;
    }
    let a = mn / mx;
    let s = a * a;
    // Minimax polynomial for atan on [0, 1], max error ~1e-5 rad.
    let mut r = ((-0.046_496_47 * s + 0.159_314_22) * s - 0.327_622_76) * s * a + a;
    if ay > ax {
        r = std::f32::consts::FRAC_PI_2 - r;
    }
    if x < 0.0 {
        r = PI - r;
    }
    if y < 0.0 {
        r = TAU - r;
    }
    if r >= TAU { 0.0 } else { r }
}

/// Signed area of a polygon (positive when counter-clockwise).
pub fn polygon_area(points: &[Vec2]) -> f32 {
    let n = points.len();
    let mut twice = 0.0;
    for i in 0..n {
        twice += cross(points[i], points[(i + 1) % n]);
    }
    0.5 * twice
}

/// Area of the intersection of two convex counter-clockwise polygons (Sutherland–Hodgman).
pub fn convex_intersection_area(subject: &[Vec2], clip: &[Vec2]) -> f32 {
    let mut output: Vec<Vec2> = subject.to_vec();
    let mut input: Vec<Vec2> = Vec::with_capacity(subject.len() + clip.len());
    for i in 0..clip.len() {
        if output.is_empty() {
            return 0.0;
        }
        let a = clip[i];
        let b = clip[(i + 1) % clip.len()];
        let edge = b - a;
        std::mem::swap(&mut input, &mut output);
        output.clear();
        let inside = |p: Vec2| cross(edge, p - a) >= 0.0;
        for j in 0..input.len() {
            let p = input[j];
            let q = input[(j + 1) % input.len()];
            let (pin, qin) = (inside(p), inside(q));
            if pin {
                output.push(p);
            }
            if pin != qin {
                let dp = cross(edge, p - a);
                let dq = cross(edge, q - a);
                let t = dp / (dp - dq);
                output.push(p + (q - p) * t);
            }
        }
    }
    if output.len() < 3 { 0.0 } else { polygon_area(&output).max(0.0) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_angle_matches_atan2() {
        let mut worst = 0.0f32;
        for i in 0..20_000 {
            let a = i as f32 * 0.000_314_159_27 * 1.0001;
            for r in [0.01f32, 1.0, 100.0] {
                let (y, x) = (r * a.sin(), r * a.cos());
                let exact = y.atan2(x).rem_euclid(TAU);
                let mut d = (fast_angle(y, x) - exact).abs();
                d = d.min(TAU - d);
                worst = worst.max(d);
            }
        }
        assert!(worst < 5e-4, "worst error {worst}");
        assert_eq!(fast_angle(0.0, 0.0), 0.0);
        assert!((fast_angle(1.0, 0.0) - PI / 2.0).abs() < 1e-4);
        assert!((fast_angle(-1.0, 0.0) - 1.5 * PI).abs() < 1e-4);
    }

    #[test]
    fn pose_round_trips() {
        let a = Pose::new(1.0, -2.0, 0.7);
        let b = Pose::new(0.3, 0.4, -2.9);
        let ab = a.compose(&b);
        let back = a.relative(&ab);
        assert!((back.x - b.x).abs() < 1e-5 && (back.y - b.y).abs() < 1e-5);
        assert!((wrap_angle(back.theta - b.theta)).abs() < 1e-5);
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-5);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-5);
    }

    #[test]
    fn clipping_two_squares() {
        let sq = |cx: f32, cy: f32| {
            vec![
                Vec2::new(cx - 0.5, cy - 0.5),
                Vec2::new(cx + 0.5, cy - 0.5),
                Vec2::new(cx + 0.5, cy + 0.5),
                Vec2::new(cx - 0.5, cy + 0.5),
            ]
        };
        assert!((convex_intersection_area(&sq(0.0, 0.0), &sq(0.0, 0.0)) - 1.0).abs() < 1e-6);
        assert!((convex_intersection_area(&sq(0.0, 0.0), &sq(0.5, 0.0)) - 0.5).abs() < 1e-6);
        assert!((convex_intersection_area(&sq(0.0, 0.0), &sq(0.5, 0.5)) - 0.25).abs() < 1e-6);
        assert_eq!(convex_intersection_area(&sq(0.0, 0.0), &sq(2.0, 0.0)), 0.0);
        // A square rotated 45 degrees inside a unit square centred on it: the octagon.
        let h = 0.5f32;
        let diamond: Vec<Vec2> = (0..4)
            .map(|i| {
                let a = PI / 4.0 + i as f32 * PI / 2.0;
                Vec2::new(h * 2f32.sqrt() * a.cos(), h * 2f32.sqrt() * a.sin())
            })
            .map(|p| {
                let k = std::f32::consts::FRAC_1_SQRT_2;
                Vec2::new(k * (p.x - p.y), k * (p.x + p.y))
            })
            .collect();
        let a = convex_intersection_area(&sq(0.0, 0.0), &diamond);
        let octagon = 2.0 * (2f32.sqrt() - 1.0); // regular octagon inscribed in both squares
        assert!((a - octagon).abs() < 1e-3, "{a} vs {octagon}");
    }
}
