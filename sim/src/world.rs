//! The static world: obstacles as boxes, convex polygons and discs, with the exact
//! footprint-versus-world collision test (parry2d) that is the simulator's truth.

use crate::geometry::{Pose, cross, polygon_area};
use crate::robot::Footprint;
use glam::Vec2;
use parry2d::query::intersection_test;
use parry2d::shape::{Ball, ConvexPolygon, Cuboid, Shape};
use serde::{Deserialize, Serialize};

/// One obstacle, in the world frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum Obstacle {
    /// A rectangle: centre, half extents along its own axes, rotation (rad).
    Box { center: [f32; 2], half_extents: [f32; 2], angle: f32 },
    /// A convex polygon, vertices in either winding.
    Polygon { vertices: Vec<[f32; 2]> },
    /// A disc (a chair leg, a table foot).
    Disc { center: [f32; 2], radius: f32 },
}

impl Obstacle {
    pub fn rect(center: Vec2, half_extents: Vec2, angle: f32) -> Self {
        Obstacle::Box { center: center.into(), half_extents: half_extents.into(), angle }
    }

    pub fn disc(center: Vec2, radius: f32) -> Self {
        Obstacle::Disc { center: center.into(), radius }
    }

    /// The same obstacle moved by `by`.
    pub fn translated(&self, by: Vec2) -> Self {
        let add = |p: [f32; 2]| (Vec2::from(p) + by).into();
        match self {
            Obstacle::Box { center, half_extents, angle } => {
                Obstacle::Box { center: add(*center), half_extents: *half_extents, angle: *angle }
            }
            Obstacle::Disc { center, radius } => Obstacle::Disc { center: add(*center), radius: *radius },
            Obstacle::Polygon { vertices } => {
                Obstacle::Polygon { vertices: vertices.iter().map(|v| add(*v)).collect() }
            }
        }
    }

    /// The obstacle's outline as counter-clockwise vertices (None for a disc).
    pub fn outline(&self) -> Option<Vec<Vec2>> {
        match self {
            Obstacle::Box { center, half_extents, angle } => {
                let pose = Pose::new(center[0], center[1], *angle);
                let [hx, hy] = *half_extents;
                Some(vec![
                    pose.transform_point(Vec2::new(-hx, -hy)),
                    pose.transform_point(Vec2::new(hx, -hy)),
                    pose.transform_point(Vec2::new(hx, hy)),
                    pose.transform_point(Vec2::new(-hx, hy)),
                ])
            }
            Obstacle::Polygon { vertices } => {
                let mut v: Vec<Vec2> = vertices.iter().map(|p| Vec2::from(*p)).collect();
                if polygon_area(&v) < 0.0 {
                    v.reverse();
                }
                Some(v)
            }
            Obstacle::Disc { .. } => None,
        }
    }
}

/// An obstacle that cannot be used, with its index in the list.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("obstacle {index}: {problem}")]
pub struct ObstacleError {
    pub index: usize,
    pub problem: String,
}

/// An obstacle ready for queries.
#[derive(Debug, Clone)]
pub(crate) struct Body {
    pub shape: BodyShape,
    pub pose: parry2d::math::Pose,
    /// Bounding circle, for the broad phase.
    pub centre: Vec2,
    pub radius: f32,
}

#[derive(Debug, Clone)]
pub(crate) enum BodyShape {
    Cuboid(Cuboid),
    Polygon(ConvexPolygon),
    Ball(Ball),
}

impl Body {
    /// Distance from `p` to this obstacle (0 inside).
    pub fn point_distance(&self, p: Vec2) -> f32 {
        match &self.shape {
            BodyShape::Cuboid(c) => {
                let q = self.pose.inverse_transform_point(p).abs() - c.half_extents;
                q.max(Vec2::ZERO).length()
            }
            BodyShape::Ball(b) => (p.distance(self.pose.translation) - b.radius).max(0.0),
            BodyShape::Polygon(poly) => {
                use parry2d::query::PointQuery;
                poly.distance_to_point(&self.pose, p, true)
            }
        }
    }
}

impl BodyShape {
    pub fn as_shape(&self) -> &dyn Shape {
        match self {
            BodyShape::Cuboid(s) => s,
            BodyShape::Polygon(s) => s,
            BodyShape::Ball(s) => s,
        }
    }
}

/// The static world the robot moves in. Built once per scenario; cheap to share.
#[derive(Debug, Clone)]
pub struct World {
    obstacles: Vec<Obstacle>,
    pub(crate) bodies: Vec<Body>,
    /// Every polygon outline (boxes included), counter-clockwise, concatenated; the lidar
    /// sweep walks these edges.
    pub(crate) vertices: Vec<Vec2>,
    /// (start, len) of each outline in `vertices`, with its bounding circle.
    pub(crate) outlines: Vec<(u32, u32, Vec2, f32)>,
    /// Discs as (centre, radius).
    pub(crate) discs: Vec<(Vec2, f32)>,
}

/// Farthest an obstacle's centre may lie from the origin, metres: beyond, f32 loses the
/// centimetres that collision checks need (and no room is that far).
pub const MAX_COORDINATE: f32 = 1.0e4;
/// Largest an obstacle may be (its bounding circle's radius), metres.
pub const MAX_OBSTACLE_RADIUS: f32 = 1.0e3;

fn finite_all(xs: &[f32]) -> bool {
    xs.iter().all(|x| x.is_finite())
}

impl World {
    /// Checks and prepares the obstacles. A degenerate or non-convex obstacle is an error
    /// that names it; nothing is silently dropped.
    pub fn new(obstacles: Vec<Obstacle>) -> Result<Self, ObstacleError> {
        let mut bodies = Vec::with_capacity(obstacles.len());
        let mut vertices = Vec::new();
        let mut outlines = Vec::new();
        let mut discs = Vec::new();
        for (index, o) in obstacles.iter().enumerate() {
            let bad = |problem: String| ObstacleError { index, problem };
            match o {
                Obstacle::Box { center, half_extents, angle } => {
                    if !finite_all(&[center[0], center[1], half_extents[0], half_extents[1], *angle]) {
                        return Err(bad("box has a non-finite value".into()));
                    }
                    if half_extents[0] <= 0.0 || half_extents[1] <= 0.0 {
                        return Err(bad(format!("box half_extents must be > 0 (got {half_extents:?})")));
                    }
                    let he = Vec2::from(*half_extents);
                    bodies.push(Body {
                        shape: BodyShape::Cuboid(Cuboid::new(he)),
                        pose: parry2d::math::Pose::new(Vec2::from(*center), *angle),
                        centre: Vec2::from(*center),
                        radius: he.length(),
                    });
                }
                Obstacle::Polygon { vertices: vs } => {
                    if vs.len() < 3 {
                        return Err(bad(format!("polygon needs at least 3 vertices (got {})", vs.len())));
                    }
                    if !vs.iter().all(|v| finite_all(v)) {
                        return Err(bad("polygon has a non-finite vertex".into()));
                    }
                    let outline = o.outline().unwrap_or_default();
                    if polygon_area(&outline) <= 1e-9 {
                        return Err(bad("polygon has no area".into()));
                    }
                    let n = outline.len();
                    for i in 0..n {
                        let (a, b, c) = (outline[i], outline[(i + 1) % n], outline[(i + 2) % n]);
                        if cross(b - a, c - b) < -1e-7 {
                            return Err(bad(format!("polygon is not convex at vertex {}", (i + 1) % n)));
                        }
                    }
                    let shape = ConvexPolygon::from_convex_polyline(outline.clone())
                        .ok_or_else(|| bad("polygon is degenerate".into()))?;
                    let centre = outline.iter().copied().sum::<Vec2>() / n as f32;
                    let radius = outline.iter().map(|v| v.distance(centre)).fold(0.0, f32::max);
                    bodies.push(Body {
                        shape: BodyShape::Polygon(shape),
                        pose: parry2d::math::Pose::identity(),
                        centre,
                        radius,
                    });
                }
                Obstacle::Disc { center, radius } => {
                    if !finite_all(&[center[0], center[1], *radius]) {
                        return Err(bad("disc has a non-finite value".into()));
                    }
                    if *radius <= 0.0 {
                        return Err(bad(format!("disc radius must be > 0 (got {radius})")));
                    }
                    bodies.push(Body {
                        shape: BodyShape::Ball(Ball::new(*radius)),
                        pose: parry2d::math::Pose::new(Vec2::from(*center), 0.0),
                        centre: Vec2::from(*center),
                        radius: *radius,
                    });
                    discs.push((Vec2::from(*center), *radius));
                }
            }
            if let Some(b) = bodies.last() {
                if b.centre.x.abs() > MAX_COORDINATE || b.centre.y.abs() > MAX_COORDINATE {
                    return Err(bad(format!(
                        "centre ({}, {}) is beyond +-{MAX_COORDINATE} m (no room is that far)",
                        b.centre.x, b.centre.y
                    )));
                }
                if b.radius > MAX_OBSTACLE_RADIUS {
                    return Err(bad(format!("{} m across: at most {MAX_OBSTACLE_RADIUS} m", 2.0 * b.radius)));
                }
            }
            if let (Some(outline), Some(b)) = (o.outline(), bodies.last()) {
                outlines.push((vertices.len() as u32, outline.len() as u32, b.centre, b.radius));
                vertices.extend(outline);
            }
        }
        Ok(Self { obstacles, bodies, vertices, outlines, discs })
    }

    pub fn obstacles(&self) -> &[Obstacle] {
        &self.obstacles
    }

    /// Distance from `p` to the nearest obstacle (0 inside one; infinite in an empty world):
    /// what a renderer asks of each pixel.
    pub fn point_distance(&self, p: Vec2) -> f32 {
        self.bodies.iter().map(|b| b.point_distance(p)).fold(f32::INFINITY, f32::min)
    }

    /// Whether `footprint` placed at `pose` meets any obstacle (touching counts).
    pub fn collides(&self, footprint: &Footprint, pose: &Pose) -> bool {
        let r = footprint.circumscribed_radius();
        let centre = pose.position();
        let shape = footprint.to_parry();
        let robot_pose = pose.to_parry();
        self.bodies.iter().any(|b| {
            let reach = r + b.radius;
            b.centre.distance_squared(centre) <= reach * reach
                && intersection_test(&robot_pose, shape, &b.pose, b.shape.as_shape())
                    .map_or(true, |i| i.intersecting)
        })
    }

    /// Distance from the footprint at `pose` to the nearest obstacle (0 when touching or
    /// overlapping), looking no farther than `max_distance`.
    pub fn clearance(&self, footprint: &Footprint, pose: &Pose, max_distance: f32) -> f32 {
        let r = footprint.circumscribed_radius();
        let centre = pose.position();
        let shape = footprint.to_parry();
        let robot_pose = pose.to_parry();
        let mut best = max_distance;
        for b in &self.bodies {
            if b.centre.distance(centre) - r - b.radius >= best {
                continue;
            }
            let d = parry2d::query::distance(&robot_pose, shape, &b.pose, b.shape.as_shape())
                .map_or(0.0, |d| d.distance);
            best = best.min(d.max(0.0));
        }
        best
    }

    /// Casts one ray with parry2d, the slow reference the lidar sweep is checked against.
    pub fn cast_ray_reference(&self, origin: Vec2, dir: Vec2, max: f32) -> Option<f32> {
        use parry2d::query::Ray;
        let ray = Ray::new(origin, dir);
        self.bodies
            .iter()
            .filter_map(|b| b.shape.as_shape().cast_ray(&b.pose, &ray, max, true))
            .fold(None, |acc: Option<f32>, t| Some(acc.map_or(t, |a| a.min(t))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::RobotConfig;

    #[test]
    fn collision_with_each_kind() {
        let f = Footprint::from_config(&RobotConfig::default());
        let w = World::new(vec![
            Obstacle::rect(Vec2::new(1.0, 0.0), Vec2::new(0.1, 0.5), 0.0),
            Obstacle::disc(Vec2::new(0.0, 1.0), 0.05),
            Obstacle::Polygon { vertices: vec![[-1.0, -0.1], [-1.0, 0.1], [-1.3, 0.0]] },
        ])
        .unwrap();
        assert!(!w.collides(&f, &Pose::new(0.0, 0.0, 0.0)));
        // Box face at x = 0.9: the robot's front at x + 0.175.
        assert!(!w.collides(&f, &Pose::new(0.72, 0.0, 0.0)));
        assert!(w.collides(&f, &Pose::new(0.73, 0.0, 0.0)));
        // Rotated 45 degrees, the corner reaches 0.2475 ahead.
        assert!(w.collides(&f, &Pose::new(0.66, 0.0, std::f32::consts::FRAC_PI_4)));
        assert!(!w.collides(&f, &Pose::new(0.64, 0.0, std::f32::consts::FRAC_PI_4)));
        // Disc bottom at y = 0.95.
        assert!(!w.collides(&f, &Pose::new(0.0, 0.77, 0.0)));
        assert!(w.collides(&f, &Pose::new(0.0, 0.78, 0.0)));
        // Polygon (given clockwise) tip at x = -1.0.
        assert!(!w.collides(&f, &Pose::new(-0.82, 0.0, 0.0)));
        assert!(w.collides(&f, &Pose::new(-0.83, 0.0, 0.0)));
        let c = w.clearance(&f, &Pose::new(0.5, 0.0, 0.0), 5.0);
        assert!((c - 0.225).abs() < 1e-4, "{c}");
    }

    #[test]
    fn bad_obstacles_are_named() {
        let e = World::new(vec![
            Obstacle::disc(Vec2::ZERO, 0.1),
            Obstacle::rect(Vec2::ZERO, Vec2::new(-0.1, 0.1), 0.0),
        ])
        .unwrap_err();
        assert_eq!(e.index, 1);
        let e = World::new(vec![Obstacle::disc(Vec2::new(f32::NAN, 0.0), 0.1)]).unwrap_err();
        assert!(e.problem.contains("non-finite"));
        let e = World::new(vec![Obstacle::Polygon {
            vertices: vec![[0.0, 0.0], [1.0, 0.0], [0.2, 0.2], [0.0, 1.0]],
        }])
        .unwrap_err();
        assert!(e.problem.contains("not convex"), "{e}");
        assert!(World::new(vec![Obstacle::Polygon { vertices: vec![[0.0, 0.0], [1.0, 0.0]] }]).is_err());
    }
}
