//! The feature classifier: labels any scenario — generated, hand-made or imported — with
//! N / C / S / L from its geometry alone (it never looks at the generator's walk or
//! requested category), using the thresholds of SPEC section 9.
//!
//! - **N** (narrow exit): the widest route from start to target (on a clearance grid,
//!   ignoring `exit_ignore_radius` around both ends) has its narrowest opening, twice the
//!   bottleneck clearance, between the robot's width and its circumscribed diameter.
//! - **C** (constrained space): the footprint at the start is within
//!   `constrained_distance` of an obstacle.
//! - **S** (sparse obstacles): at least `sparse_min_gaps` false gaps — two obstacles
//!   `sparse_min_gap`..robot width apart, the gap's middle within `sparse_radius` of the
//!   start, and a lidar ray from the start through it that carries on at least 0.3 m (the
//!   gap looks like a way out).
//! - **L** (long corridor): the shortest route of the robot's inscribed disc is longer than
//!   `long_route`.

use super::{Feature, Measures};
use crate::config::{RobotConfig, ScenarioConfig};
use crate::geometry::Pose;
use crate::grid::ClearanceGrid;
use crate::robot::Footprint;
use crate::world::World;
use glam::Vec2;
use parry2d::query::closest_points;

/// How far a ray must carry on past a gap for the gap to look like an exit, metres.
const SEE_THROUGH: f32 = 0.3;

/// Measures and labels of one scenario.
pub fn classify(
    world: &World,
    bounds: (Vec2, Vec2),
    start: &Pose,
    target: &Pose,
    robot: &RobotConfig,
    cfg: &ScenarioConfig,
) -> (Vec<Feature>, Measures) {
    let footprint = Footprint::from_config(robot);
    let width = {
        let h = footprint.half_box();
        2.0 * h.x.min(h.y)
    };
    let diameter = 2.0 * footprint.circumscribed_radius();

    let start_clearance = world.clearance(&footprint, start, 1.0);
    let mut grid = ClearanceGrid::new(world, bounds.0, bounds.1, cfg.grid_cell, 1.0);
    let widest = grid.widest_path(start.position(), target.position(), cfg.exit_ignore_radius, 0.0);
    let exit_width = widest.map(|(c, _)| 2.0 * c);
    let exit_at = widest.map(|(_, p)| [p.x, p.y]);
    let route_length =
        grid.astar(start.position(), target.position(), footprint.inscribed_radius()).map(|p| p.length);
    let false_gaps = false_gaps(world, start.position(), width, cfg);

    let mut labels = Vec::new();
    if exit_width.is_some_and(|w| w > width && w < diameter) {
        labels.push(Feature::N);
    }
    if start_clearance <= cfg.constrained_distance {
        labels.push(Feature::C);
    }
    if false_gaps >= cfg.sparse_min_gaps {
        labels.push(Feature::S);
    }
    if route_length.is_some_and(|l| l > cfg.long_route) {
        labels.push(Feature::L);
    }
    (labels, Measures { exit_width, exit_at, start_clearance, route_length, false_gaps })
}

/// Gaps narrower than the robot that the lidar at `from` sees through.
pub fn false_gaps(world: &World, from: Vec2, robot_width: f32, cfg: &ScenarioConfig) -> u32 {
    let bodies = &world.bodies;
    let mut count = 0;
    for i in 0..bodies.len() {
        for j in i + 1..bodies.len() {
            let (a, b) = (&bodies[i], &bodies[j]);
            let centre_gap = a.centre.distance(b.centre) - a.radius - b.radius;
            if centre_gap >= robot_width {
                continue;
            }
            if a.centre.distance(from) - a.radius > cfg.sparse_radius + robot_width {
                continue;
            }
            let cp = closest_points(&a.pose, a.shape.as_shape(), &b.pose, b.shape.as_shape(), robot_width);
            let Ok(parry2d::query::ClosestPoints::WithinMargin(pa, pb)) = cp else { continue };
            let gap = pa.distance(pb);
            if gap < cfg.sparse_min_gap || gap >= robot_width {
                continue;
            }
            let mid = 0.5 * (pa + pb);
            let d = mid.distance(from);
            if d > cfg.sparse_radius || d < 1e-3 {
                continue;
            }
            let dir = (mid - from) / d;
            let hit = world.cast_ray_reference(from, dir, d + 10.0).unwrap_or(f32::INFINITY);
            if hit >= d + SEE_THROUGH {
                count += 1;
            }
        }
    }
    count
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clutter::walls;
    use crate::world::Obstacle;

    fn labels_of(obstacles: Vec<Obstacle>, start: Pose, target: Pose) -> (Vec<Feature>, Measures) {
        let world = World::new(obstacles).unwrap();
        classify(
            &world,
            (Vec2::splat(-3.0), Vec2::splat(3.0)),
            &start,
            &target,
            &RobotConfig::default(),
            &ScenarioConfig::default(),
        )
    }

    /// A corridor along x at y = 0 with walls at +-half, from x = -2 to x = 1, in a room.
    fn corridor(half: f32) -> Vec<Obstacle> {
        let mut o = walls(Vec2::splat(3.0));
        o.push(Obstacle::rect(Vec2::new(-0.5, half + 0.1), Vec2::new(1.5, 0.1), 0.0));
        o.push(Obstacle::rect(Vec2::new(-0.5, -half - 0.1), Vec2::new(1.5, 0.1), 0.0));
        o.push(Obstacle::rect(Vec2::new(-2.1, 0.0), Vec2::new(0.1, half + 0.2), 0.0));
        o
    }

    #[test]
    fn hand_made_scenarios_get_the_right_labels() {
        let start = Pose::new(-1.5, 0.0, 0.0);
        let target = Pose::new(2.0, 0.0, 0.0);
        // A 1 m wide corridor: nothing special.
        let (l, m) = labels_of(corridor(0.5), start, target);
        assert_eq!(l, vec![], "{m:?}");
        assert!((m.exit_width.unwrap() - 1.0).abs() < 0.05, "{m:?}");
        assert!((m.route_length.unwrap() - 3.5).abs() < 0.1, "{m:?}");
        // A 0.46 m corridor (5.5 cm beside the robot): narrow exit.
        let (l, m) = labels_of(corridor(0.23), start, target);
        assert_eq!(l, vec![Feature::N], "{m:?}");
        assert!((m.exit_width.unwrap() - 0.46).abs() < 0.03, "{m:?}");
        // The same with the back wall 3 cm behind the robot: narrow and constrained.
        let (l, m) = labels_of(corridor(0.23), Pose::new(-1.795, 0.0, 0.0), target);
        assert_eq!(l, vec![Feature::N, Feature::C], "{m:?}");
        assert!((m.start_clearance - 0.03).abs() < 1e-3, "{m:?}");
        // A 0.30 m corridor: the robot cannot pass, so it is not a "narrow exit".
        let (l, m) = labels_of(corridor(0.15), start, target);
        assert!(!l.contains(&Feature::N) && m.route_length.is_none(), "{m:?}");
        // Chair legs 0.25 m apart beside a wide corridor: false gaps.
        let mut o = corridor(0.5);
        o.remove(4); // the left wall
        for k in 0..5 {
            o.push(Obstacle::disc(Vec2::new(-1.8 + 0.28 * k as f32, 0.55), 0.015));
        }
        let (l, m) = labels_of(o, start, target);
        assert!(l.contains(&Feature::S), "{m:?}");
        assert!(m.false_gaps >= 3, "{m:?}");
    }
}
