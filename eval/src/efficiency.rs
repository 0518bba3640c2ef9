//! Path efficiency: SPL (success weighted by path length, Anderson et al. 2018) and the
//! time ratio, against a reference path computed once per evaluation episode.
//!
//! **The reference path** `l` of an episode is the shortest path of the robot centre from
//! its start to its target that keeps the footprint's *inscribed* radius (half the width,
//! 0.175 m for the default robot) from every obstacle, found by A* on the scenario's
//! clearance grid (8-connected, octile heuristic) and shortcut to straight segments; the
//! grid's half diagonal is taken off the radius so that the cells of an exact start or
//! target never read as blocked. Wherever the footprint fits in any orientation, so does its
//! inscribed disc, so every collision-free path of the exact footprint is a path of this
//! search: `l` is a lower bound on the footprint's own shortest path (rotations in place
//! add no length, a diff-drive base can turn where it fits), SPL computed with it is a lower
//! bound on the exact SPL, and an episode with no such path has no collision-free path at
//! all. Those episodes are counted (`no_reference`) and left out of SPL and the time ratio.
//!
//! - SPL = mean over the episodes with a reference of `S · l / max(l, p)`, S = 1 for a
//!   success, p = the distance driven by the robot centre.
//! - Time ratio = mean over the *successful* episodes with a reference of
//!   `steps / ceil(l / (v_max · dt))`: how many control intervals the method took for each
//!   one the reference path needs at full speed (1 is the planner's pace; cf. the BARN
//!   Challenge's OT).

use crate::episodes::EvalEpisode;
use escape_sim::planning::plan_astar;
use escape_sim::scenario::Scenario;
use escape_sim::{Footprint, World};
use glam::Vec2;
use std::sync::Arc;

/// The grid cell of the reference search, m (the guide's default cell).
pub const REFERENCE_CELL: f32 = 0.02;

/// An episode's reference path: its length and the control intervals it needs at v_max.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reference {
    /// m.
    pub length: f32,
    /// `ceil(length / (v_max · dt))`, at least 1.
    pub steps: u32,
}

/// The radius the reference search keeps from obstacles for `footprint` on a grid of `cell`.
pub fn reference_radius(footprint: &Footprint, cell: f32) -> f32 {
    (footprint.inscribed_radius() - cell * std::f32::consts::FRAC_1_SQRT_2).max(0.0)
}

/// The reference path of one episode (None: no collision-free path exists).
pub fn reference(
    world: &World,
    bounds: (Vec2, Vec2),
    (s, t): (Vec2, Vec2),
    footprint: &Footprint,
    step_length: f32,
) -> Option<Reference> {
    let length = if s.distance(t) < 1e-6 {
        0.0
    } else {
        plan_astar(world, bounds, s, t, reference_radius(footprint, REFERENCE_CELL), REFERENCE_CELL)?.length()
    };
    let steps = ((length / step_length.max(1e-6)).ceil() as u32).max(1);
    Some(Reference { length, steps })
}

/// The reference of every episode, in episode order, on `threads` threads (the result does
/// not depend on their number). `step_length` is v_max · dt.
pub fn references(
    test: &[Scenario],
    worlds: &[Arc<World>],
    episodes: &[EvalEpisode],
    footprint: &Footprint,
    step_length: f32,
    threads: usize,
) -> Vec<Option<Reference>> {
    escape_sim::parallel::ordered_map(
        episodes.len(),
        threads,
        || (),
        |_, i| {
            let ep = &episodes[i];
            let sc = &test[ep.scenario];
            let bounds = (sc.bounds.min.into(), sc.bounds.max.into());
            let ends = (ep.start.position(), ep.target.position());
            reference(&worlds[ep.scenario], bounds, ends, footprint, step_length)
        },
    )
}

/// Writes each episode's reference into its result (results and references both in
/// episode order, as [`crate::run::evaluate`] and [`references`] return them).
pub fn attach(results: &mut [crate::run::EpisodeResult], refs: &[Option<Reference>]) {
    for r in results {
        let reference = refs.get(r.episode).copied().flatten();
        r.reference_length = reference.map(|x| x.length);
        r.reference_steps = reference.map(|x| x.steps);
    }
}

/// SPL's term of one episode: `S · l / max(l, p)`; None without a reference.
pub fn spl_term(success: bool, reference: Option<f32>, driven: f32) -> Option<f64> {
    let l = reference? as f64;
    if !success {
        return Some(0.0);
    }
    let p = driven as f64;
    Some(if l <= 0.0 && p <= 0.0 { 1.0 } else { l / l.max(p) })
}

#[cfg(test)]
mod tests {
    use super::*;
    use escape_sim::Obstacle;
    use glam::Vec2;

    #[test]
    fn spl_terms() {
        assert_eq!(spl_term(true, Some(2.0), 4.0), Some(0.5));
        assert_eq!(spl_term(true, Some(2.0), 1.9), Some(1.0));
        assert_eq!(spl_term(false, Some(2.0), 2.0), Some(0.0));
        assert_eq!(spl_term(true, None, 2.0), None);
    }

    fn footprint() -> Footprint {
        Footprint::from_config(&escape_sim::config::RobotConfig::default())
    }

    /// A wall along y = 0 with a gap at x in [1, 2]: the shortest path for a disc of radius
    /// r from (0, -2) to (0, 2) bends round the end of the wall's left part, a thin box with
    /// corners (1, -h) and (1, h): a tangent to the circle of radius r round (1, -h), an arc,
    /// 2h straight up at x = 1 + r, an arc, a tangent to (0, 2). Its length is known exactly.
    #[test]
    fn reference_round_a_corner_is_the_known_shortest_path() {
        let fp = footprint();
        let r = reference_radius(&fp, REFERENCE_CELL);
        let h = 0.01;
        let wall = |x0: f32, x1: f32| {
            Obstacle::rect(Vec2::new(0.5 * (x0 + x1), 0.0), Vec2::new(0.5 * (x1 - x0), h), 0.0)
        };
        let world = World::new(vec![wall(-6.0, 1.0), wall(2.0, 6.0)]).unwrap();
        let bounds = (Vec2::new(-3.0, -3.0), Vec2::new(3.0, 3.0));
        let ends = (Vec2::new(0.0, -2.0), Vec2::new(0.0, 2.0));
        let got = reference(&world, bounds, ends, &fp, 0.15).unwrap();
        // From P = (0, -2) to the circle round C = (1, -h): tangent length sqrt(d^2 - r^2);
        // the tangent point sits at angle alpha above the horizontal through C, where
        // alpha = asin(r / d) + atan((2 - h) / 1) - pi/2 ... measured from +x: the arc runs
        // from there up to the horizontal (angle 0), so its angle is alpha.
        let (p, c) = (Vec2::new(0.0, -2.0), Vec2::new(1.0, -h));
        let d = p.distance(c);
        let tangent = (d * d - r * r).sqrt();
        // Angle of C->P below the -x axis is atan((2 - h) / 1); the tangent point's angle
        // below +x is pi - that - acos(r / d).
        let alpha = std::f32::consts::PI - ((2.0 - h) / 1.0f32).atan() - (r / d).acos();
        let exact = 2.0 * tangent + 2.0 * r * alpha + 2.0 * h;
        assert!(
            (got.length - exact).abs() < 0.04,
            "reference {} vs the exact shortest path {exact} (tangents {tangent}, arc angle {alpha})",
            got.length
        );
        assert!(got.length > 4.0 + 0.1, "the detour is longer than the straight line: {}", got.length);
        assert_eq!(got.steps, (got.length / 0.15).ceil() as u32);
        // Straight line when nothing is in the way.
        let open = World::new(vec![]).unwrap();
        let straight = reference(&open, bounds, ends, &fp, 0.15).unwrap();
        assert!((straight.length - 4.0).abs() < 1e-3, "{}", straight.length);
        // A closed wall: no path at all; a gap narrower than the robot: none either.
        let closed = World::new(vec![wall(-6.0, 6.0)]).unwrap();
        assert!(reference(&closed, bounds, ends, &fp, 0.15).is_none());
        let narrow = World::new(vec![wall(-6.0, 1.0), wall(1.3, 6.0)]).unwrap();
        assert!(reference(&narrow, bounds, ends, &fp, 0.15).is_none(), "a 0.3 m gap fits no 0.35 m robot");
    }
}
