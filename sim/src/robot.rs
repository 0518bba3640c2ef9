//! The robot: its footprint about the rotation centre — a rectangle, a circle or a convex
//! polygon, as Nav2's costmap writes them (`robot_radius`, `footprint`) — and the exact arc
//! a differential drive follows under a constant (w, v) command (paper eq. 3).

use crate::config::RobotConfig;
use crate::geometry::{Pose, convex_intersection_area, cross, polygon_area};
use glam::Vec2;
use std::sync::Arc;

/// Sides of the polygon a circle is drawn and overlapped as (IoU, rendering); its collision
/// test, mask and self-filter use the circle itself.
const CIRCLE_SIDES: usize = 48;

/// What the footprint is, in the robot's frame (x forward, y left, origin at the rotation
/// centre).
#[derive(Debug, Clone, PartialEq)]
pub enum FootprintShape {
    /// `[robot] length` x `width`, centred: half the length and half the width.
    Rectangle { half_extents: Vec2 },
    /// `[robot] robot_radius`: a round robot centred on the rotation centre.
    Circle { radius: f32 },
    /// `[robot] footprint`: a convex polygon around the rotation centre, counter-clockwise.
    Polygon { points: Arc<[Vec2]> },
}

/// The footprint, with what the simulator, the mask and the collision test ask of it
/// computed once.
#[derive(Debug, Clone)]
pub struct Footprint {
    shape: FootprintShape,
    /// The outline, counter-clockwise (a circle's: a polygon of [`CIRCLE_SIDES`] sides
    /// through its boundary).
    outline: Arc<[Vec2]>,
    /// Each edge's outward unit normal n and offset c: inside is n . p <= c for all edges
    /// (the rectangle's and the polygon's; empty for the circle).
    edges: Arc<[(Vec2, f32)]>,
    parry: Arc<ParryShape>,
    circumscribed: f32,
    inscribed: f32,
    area: f32,
}

#[derive(Debug)]
enum ParryShape {
    Cuboid(parry2d::shape::Cuboid),
    Ball(parry2d::shape::Ball),
    Polygon(parry2d::shape::ConvexPolygon),
}

impl PartialEq for Footprint {
    fn eq(&self, other: &Self) -> bool {
        self.shape == other.shape
    }
}

/// Why `points` is not a footprint polygon this project can use, if it is not: at least
/// three finite points, convex, with area, and the rotation centre strictly inside. The
/// order may be either way round (Nav2 takes both).
pub fn polygon_error(points: &[[f32; 2]]) -> Option<String> {
    if points.len() < 3 {
        return Some(format!("needs at least 3 points [x, y] (got {})", points.len()));
    }
    if let Some(p) = points.iter().find(|p| !(p[0].is_finite() && p[1].is_finite())) {
        return Some(format!("point {p:?} is not finite"));
    }
    let ccw = counter_clockwise(points);
    if ccw.len() < 3 || polygon_area(&ccw) <= 1e-6 {
        return Some("has no area (its points are on a line, or repeated)".into());
    }
    let n = ccw.len();
    for i in 0..n {
        let (a, b, c) = (ccw[i], ccw[(i + 1) % n], ccw[(i + 2) % n]);
        if cross(b - a, c - b) < -1e-6 {
            return Some(format!(
                "is not convex at ({}, {}): give its convex hull (the mask and the collision test take convex footprints)",
                b.x, b.y
            ));
        }
        if cross(b - a, Vec2::ZERO - a) <= 1e-6 {
            return Some(format!(
                "must have the rotation centre (0, 0) strictly inside (the edge ({}, {}) -> ({}, {}) does not)",
                a.x, a.y, b.x, b.y
            ));
        }
    }
    None
}

fn counter_clockwise(points: &[[f32; 2]]) -> Vec<Vec2> {
    let mut v: Vec<Vec2> = Vec::with_capacity(points.len());
    for &p in points {
        // A point repeated (the outline closed by its first point, as some write it) is one.
        if v.last().is_none_or(|q: &Vec2| q.distance(Vec2::from(p)) > 1e-6) {
            v.push(Vec2::from(p));
        }
    }
    if v.len() > 1 && v[0].distance(v[v.len() - 1]) <= 1e-6 {
        v.pop();
    }
    if polygon_area(&v) < 0.0 {
        v.reverse();
    }
    v
}

impl Footprint {
    /// The footprint `[robot]` describes: `footprint` if given, else `robot_radius` if given,
    /// else the `length` x `width` rectangle. (`SimConfig::validate` refuses more than one,
    /// and a polygon [`polygon_error`] rejects; unvalidated, such a polygon becomes its
    /// convex hull.)
    pub fn from_config(robot: &RobotConfig) -> Self {
        if let Some(points) = robot.footprint.as_ref().filter(|p| p.len() >= 3) {
            return Self::polygon(points);
        }
        match robot.robot_radius {
            Some(r) if r > 0.0 && r.is_finite() => Self::circle(r),
            _ => Self::rectangle(Vec2::new(0.5 * robot.length, 0.5 * robot.width)),
        }
    }

    pub fn rectangle(half_extents: Vec2) -> Self {
        let h = half_extents;
        let outline =
            [Vec2::new(-h.x, -h.y), Vec2::new(h.x, -h.y), Vec2::new(h.x, h.y), Vec2::new(-h.x, h.y)];
        let edges = [(Vec2::X, h.x), (Vec2::Y, h.y), (Vec2::NEG_X, h.x), (Vec2::NEG_Y, h.y)];
        Self {
            shape: FootprintShape::Rectangle { half_extents: h },
            outline: outline.into(),
            edges: edges.into(),
            parry: Arc::new(ParryShape::Cuboid(parry2d::shape::Cuboid::new(h))),
            circumscribed: h.length(),
            inscribed: h.min_element(),
            area: 4.0 * h.x * h.y,
        }
    }

    pub fn circle(radius: f32) -> Self {
        let outline: Vec<Vec2> = (0..CIRCLE_SIDES)
            .map(|i| Vec2::from_angle(std::f32::consts::TAU * i as f32 / CIRCLE_SIDES as f32) * radius)
            .collect();
        Self {
            shape: FootprintShape::Circle { radius },
            outline: outline.into(),
            edges: Arc::new([]),
            parry: Arc::new(ParryShape::Ball(parry2d::shape::Ball::new(radius))),
            circumscribed: radius,
            inscribed: radius,
            area: std::f32::consts::PI * radius * radius,
        }
    }

    /// A convex polygon (either way round); see [`polygon_error`] for what is refused. A
    /// polygon it refuses is replaced by its convex hull.
    pub fn polygon(points: &[[f32; 2]]) -> Self {
        let ccw = counter_clockwise(points);
        let convex = if polygon_error(points).is_none() {
            parry2d::shape::ConvexPolygon::from_convex_polyline(ccw.clone())
        } else {
            None
        };
        let Some(poly) = convex.or_else(|| parry2d::shape::ConvexPolygon::from_convex_hull(&ccw)) else {
            // Nothing with area: validation refuses this; the default body stands in.
            return Self::rectangle(Vec2::splat(0.175));
        };
        let outline: Vec<Vec2> = poly.points().to_vec();
        let n = outline.len();
        let edges: Vec<(Vec2, f32)> = (0..n)
            .map(|i| {
                let (a, b) = (outline[i], outline[(i + 1) % n]);
                let e = b - a;
                let normal = Vec2::new(e.y, -e.x).normalize_or_zero();
                (normal, normal.dot(a))
            })
            .collect();
        let circumscribed = outline.iter().map(|p| p.length()).fold(0.0, f32::max);
        let inscribed = edges.iter().map(|&(_, c)| c).fold(f32::INFINITY, f32::min).max(0.0);
        let area = polygon_area(&outline).abs();
        Self {
            shape: FootprintShape::Polygon { points: outline.clone().into() },
            outline: outline.into(),
            edges: edges.into(),
            parry: Arc::new(ParryShape::Polygon(poly)),
            circumscribed,
            inscribed,
            area,
        }
    }

    pub fn shape(&self) -> &FootprintShape {
        &self.shape
    }

    /// "rectangle", "circle" or "polygon".
    pub fn kind(&self) -> &'static str {
        match self.shape {
            FootprintShape::Rectangle { .. } => "rectangle",
            FootprintShape::Circle { .. } => "circle",
            FootprintShape::Polygon { .. } => "polygon",
        }
    }

    /// Nav2's way of writing it: `robot_radius: r` or `footprint: "[[x, y], ...]"`.
    pub fn describe(&self) -> String {
        match &self.shape {
            FootprintShape::Circle { radius } => format!("robot_radius {radius}"),
            _ => {
                let pts: Vec<String> = self.outline.iter().map(|p| format!("[{}, {}]", p.x, p.y)).collect();
                format!("footprint [{}]", pts.join(", "))
            }
        }
    }

    /// Radius of the circle about the rotation centre through the farthest point.
    pub fn circumscribed_radius(&self) -> f32 {
        self.circumscribed
    }

    /// Radius of the largest circle about the rotation centre inside.
    pub fn inscribed_radius(&self) -> f32 {
        self.inscribed
    }

    pub fn area(&self) -> f32 {
        self.area
    }

    /// Half-extents of the axis-aligned box around the footprint in the robot's frame.
    pub fn half_box(&self) -> Vec2 {
        match self.shape {
            FootprintShape::Rectangle { half_extents } => half_extents,
            FootprintShape::Circle { radius } => Vec2::splat(radius),
            FootprintShape::Polygon { .. } => self.outline.iter().fold(Vec2::ZERO, |m, p| m.max(p.abs())),
        }
    }

    /// The outline in the robot's frame, counter-clockwise (a circle's as a polygon).
    pub fn outline_local(&self) -> &[Vec2] {
        &self.outline
    }

    /// The outline at `pose`, counter-clockwise.
    pub fn outline(&self, pose: &Pose) -> Vec<Vec2> {
        self.outline.iter().map(|&p| pose.transform_point(p)).collect()
    }

    /// The four corners of a rectangle at `pose`, counter-clockwise from rear-right (for
    /// another shape, its outline's points).
    pub fn corners(&self, pose: &Pose) -> Vec<Vec2> {
        self.outline(pose)
    }

    /// Whether `p` (in the robot's frame) lies inside the footprint grown by `margin`
    /// (touching counts). The rectangle and the polygon grow edge by edge (their corners
    /// square), the circle by its radius.
    #[inline]
    pub fn contains(&self, p: Vec2, margin: f32) -> bool {
        match self.shape {
            FootprintShape::Rectangle { half_extents: h } => {
                p.x.abs() <= h.x + margin && p.y.abs() <= h.y + margin
            }
            FootprintShape::Circle { radius } => p.length_squared() <= (radius + margin) * (radius + margin),
            FootprintShape::Polygon { .. } => self.edges.iter().all(|&(n, c)| n.dot(p) <= c + margin),
        }
    }

    /// Farthest distance along the ray from the origin with unit direction `d` at which it
    /// is inside the footprint placed at `pose`, or None when it never is.
    pub fn ray_far_exit(&self, pose: &Pose, d: Vec2) -> Option<f32> {
        // The ray in the footprint's frame: o + t * dir.
        let o = pose.inverse_transform_point(Vec2::ZERO);
        let (s, c) = pose.theta.sin_cos();
        let dir = Vec2::new(c * d.x + s * d.y, -s * d.x + c * d.y);
        match self.shape {
            FootprintShape::Rectangle { half_extents: half } => {
                let (mut t0, mut t1) = (0.0f32, f32::INFINITY);
                for (oi, di, hi) in [(o.x, dir.x, half.x), (o.y, dir.y, half.y)] {
                    if di.abs() < 1e-12 {
                        if oi.abs() > hi {
                            return None;
                        }
                    } else {
                        let (a, b) = ((-hi - oi) / di, (hi - oi) / di);
                        let (lo, hi) = if a < b { (a, b) } else { (b, a) };
                        t0 = t0.max(lo);
                        t1 = t1.min(hi);
                    }
                }
                (t1 >= t0).then_some(t1)
            }
            FootprintShape::Circle { radius } => {
                // |o + t dir|^2 = r^2, the larger root.
                let b = o.dot(dir);
                let disc = b * b - (o.length_squared() - radius * radius);
                if disc < 0.0 {
                    return None;
                }
                let t = -b + disc.sqrt();
                (t >= 0.0).then_some(t)
            }
            FootprintShape::Polygon { .. } => {
                // Cyrus–Beck: n . (o + t dir) <= c for every edge.
                let (mut t0, mut t1) = (0.0f32, f32::INFINITY);
                for &(n, c) in self.edges.iter() {
                    let (num, den) = (c - n.dot(o), n.dot(dir));
                    if den.abs() < 1e-12 {
                        if num < 0.0 {
                            return None;
                        }
                    } else if den > 0.0 {
                        t1 = t1.min(num / den);
                    } else {
                        t0 = t0.max(num / den);
                    }
                }
                (t1 >= t0).then_some(t1)
            }
        }
    }

    /// Intersection over union of this footprint at `a` and at `b` (a circle's as its
    /// polygon).
    pub fn iou(&self, a: &Pose, b: &Pose) -> f32 {
        let d = a.position().distance(b.position());
        if d >= 2.0 * self.circumscribed_radius() {
            return 0.0;
        }
        let (pa, pb) = (self.outline(a), self.outline(b));
        let inter = convex_intersection_area(&pa, &pb);
        let area = match self.shape {
            FootprintShape::Circle { .. } => polygon_area(&self.outline).abs(),
            _ => self.area,
        };
        let union = 2.0 * area - inter;
        if union <= 0.0 { 0.0 } else { (inter / union).clamp(0.0, 1.0) }
    }

    /// The shape parry2d tests collisions with.
    pub fn to_parry(&self) -> &dyn parry2d::shape::Shape {
        match &*self.parry {
            ParryShape::Cuboid(s) => s,
            ParryShape::Ball(s) => s,
            ParryShape::Polygon(s) => s,
        }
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

    fn d_shape() -> Footprint {
        // Clockwise on purpose: Nav2 takes either order.
        let mut points = vec![[-0.1, 0.16], [0.06, 0.16]];
        for i in 1..8 {
            let a = std::f32::consts::FRAC_PI_2 - std::f32::consts::PI * i as f32 / 8.0;
            points.push([0.06 + 0.16 * a.cos(), 0.16 * a.sin()]);
        }
        points.push([0.06, -0.16]);
        points.push([-0.1, -0.16]);
        assert_eq!(polygon_error(&points), None);
        Footprint::polygon(&points)
    }

    /// Marches along the ray: the last t at which it is inside the footprint at `pose`.
    fn march(f: &Footprint, pose: &Pose, d: Vec2) -> Option<f32> {
        let mut last = None;
        for i in 0..=20_000 {
            let t = i as f32 * 5e-5;
            if f.contains(pose.inverse_transform_point(d * t), 0.0) {
                last = Some(t);
            }
        }
        last
    }

    #[test]
    fn every_shape_answers_the_ray_and_the_point_as_parry_does() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for f in [Footprint::rectangle(Vec2::new(0.2, 0.15)), Footprint::circle(0.17), d_shape()] {
            for _ in 0..200 {
                let p = Vec2::new(rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3));
                let parry = f.to_parry().contains_local_point(p);
                let dist = f.to_parry().distance_to_local_point(p, true);
                if dist > 1e-4 {
                    assert_eq!(f.contains(p, 0.0), parry, "{} at {p}", f.kind());
                }
                // Grown by a margin, it takes in what lies within the margin of it.
                if !parry && dist < 0.009 {
                    assert!(f.contains(p, 0.01), "{} at {p}: {dist} from it", f.kind());
                }
            }
            for _ in 0..40 {
                let pose = Pose::new(
                    rng.random_range(-0.2..0.2),
                    rng.random_range(-0.2..0.2),
                    rng.random_range(-3.0..3.0),
                );
                let a: f32 = rng.random_range(-3.1..3.1);
                let d = Vec2::new(a.cos(), a.sin());
                match (f.ray_far_exit(&pose, d), march(&f, &pose, d)) {
                    (Some(t), Some(m)) => assert!((t - m).abs() < 2e-4, "{}: {t} vs {m}", f.kind()),
                    (None, None) => {}
                    (t, m) => {
                        // Grazing rays may disagree by the marching step only.
                        assert!(
                            t.unwrap_or(0.0).max(m.unwrap_or(0.0)) < 1e-3 || t.is_some(),
                            "{}: {t:?} vs {m:?}",
                            f.kind()
                        )
                    }
                }
            }
        }
    }

    #[test]
    fn a_circle_and_a_polygon_measure_themselves() {
        let c = Footprint::circle(0.17);
        assert_eq!(
            (c.circumscribed_radius(), c.inscribed_radius(), c.half_box()),
            (0.17, 0.17, Vec2::splat(0.17))
        );
        let p = Pose::new(0.0, 0.0, 0.3);
        assert!((c.iou(&p, &p) - 1.0).abs() < 1e-5);
        // Any heading overlaps a circle with itself.
        assert!(c.iou(&p, &Pose::new(0.0, 0.0, 1.2)) > 0.99);
        let d = d_shape();
        assert!((d.circumscribed_radius() - 0.22).abs() < 1e-3, "{}", d.circumscribed_radius());
        assert!((d.inscribed_radius() - 0.1).abs() < 1e-4, "{}", d.inscribed_radius());
        assert!((d.iou(&p, &p) - 1.0).abs() < 1e-4);
        assert!(d.iou(&p, &Pose::new(0.0, 0.0, 0.3 + std::f32::consts::PI)) < 0.9);
        assert_eq!(d.outline_local().len(), 11);
        assert!(polygon_area(d.outline_local()) > 0.0, "kept counter-clockwise");
    }

    #[test]
    fn polygons_that_cannot_be_used_are_named() {
        assert!(polygon_error(&[[0.1, 0.0], [0.0, 0.1]]).unwrap().contains("at least 3"));
        assert!(polygon_error(&[[0.1, 0.0], [0.2, 0.0], [0.3, 0.0]]).unwrap().contains("no area"));
        let dart = [[0.2, 0.0], [-0.2, 0.2], [-0.05, 0.0], [-0.2, -0.2]];
        assert!(polygon_error(&dart).unwrap().contains("not convex"), "{:?}", polygon_error(&dart));
        let beside = [[0.1, 0.1], [0.3, 0.1], [0.3, 0.3], [0.1, 0.3]];
        assert!(polygon_error(&beside).unwrap().contains("rotation centre"));
        assert!(polygon_error(&[[0.1, f32::NAN], [0.0, 0.1], [-0.1, 0.0]]).unwrap().contains("finite"));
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
