//! The pieces the scene families are built of: the [`Walker`] that drives a walk and
//! records its every sub-step pose, the [`KeepOut`] sweep that free furniture stays out
//! of, the furniture itself, and the [`Draft`] a family's generator hands on to be walled
//! in and checked ([`super::families::generate_family`]).

use super::Walk;
use crate::actions::ActionSet;
use crate::geometry::{Pose, wrap_angle};
use crate::world::Obstacle;
use glam::Vec2;
use parry2d::query::intersection_test;
use parry2d::shape::{Ball, Cuboid, Shape};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::f32::consts::PI;

pub(super) fn uniform(rng: &mut ChaCha8Rng, (a, b): (f32, f32)) -> f32 {
    if b <= a {
        return a;
    }
    rng.random_range(a..=b)
}

/// The walk being driven, with every sub-step pose.
pub struct Walker<'a> {
    actions: &'a ActionSet,
    pose: Pose,
    seq: Vec<u8>,
    poses: Vec<Pose>,
    substeps: Vec<Pose>,
    /// Alternation state of the straight runs (L R R L L R R ...: no mean heading drift).
    wiggle: u32,
}

impl<'a> Walker<'a> {
    pub fn new(actions: &'a ActionSet, start: Pose) -> Self {
        Self { actions, pose: start, seq: Vec::new(), poses: Vec::new(), substeps: vec![start], wiggle: 0 }
    }

    pub fn pose(&self) -> Pose {
        self.pose
    }

    /// Drives action `a` for one whole interval (an index outside the action set drives
    /// nothing).
    pub fn push(&mut self, a: u8) {
        let Some(action) = self.actions.get(a as usize) else { return };
        self.substeps.extend(self.actions.interval_poses(self.pose, action));
        self.pose = *self.substeps.last().unwrap_or(&self.pose);
        self.poses.push(self.pose);
        self.seq.push(a);
    }

    fn quad(&self) -> usize {
        self.actions.len() / 4 - 1
    }

    /// Index of the arc of radius index `r`, turning left or right, forwards or in reverse.
    fn arc_index(r: usize, left: bool, forward: bool) -> u8 {
        (2 + 4 * r + if forward { 0 } else { 2 } + if left { 0 } else { 1 }) as u8
    }

    /// Rotates in place `n` intervals (left: counter-clockwise).
    pub fn rotate(&mut self, n: usize, left: bool) {
        for _ in 0..n {
            self.push(if left { 0 } else { 1 });
        }
    }

    /// Rotates in place until the heading is within half a rotation step of `heading`.
    pub fn face(&mut self, heading: f32) {
        let per = self.actions.get(0).map_or(0.5, |a| a.w.abs() * self.actions.dt());
        for _ in 0..16 {
            let err = wrap_angle(heading - self.pose.theta);
            if err.abs() <= 0.5 * per {
                break;
            }
            self.push(if err > 0.0 { 0 } else { 1 });
        }
    }

    /// Drives nearly straight for at least `metres`, forwards or in reverse, on the
    /// straightest arcs alternated so that the heading does not drift.
    pub fn straight(&mut self, metres: f32, forward: bool) {
        let r = self.quad();
        let mut done = 0.0;
        while done < metres {
            let left = matches!(self.wiggle % 4, 0 | 3);
            self.wiggle += 1;
            let a = Self::arc_index(r, left, forward);
            done += self.actions.get(a as usize).map_or(0.15, |x| x.v.abs() * self.actions.dt());
            self.push(a);
        }
    }

    /// `n` intervals of the arc of radius index `r`.
    pub fn arc(&mut self, r: usize, n: usize, left: bool, forward: bool) {
        for _ in 0..n {
            self.push(Self::arc_index(r.min(self.quad()), left, forward));
        }
    }

    /// A random drive onwards in the open, `metres` long in all, never turning more than
    /// 100 degrees away from `away` (so that it does not fold back into a trap).
    pub fn wander(&mut self, rng: &mut ChaCha8Rng, metres: f32, away: f32) {
        let start_len = self.length();
        let mut guard = 0;
        while self.length() - start_len < metres && guard < 40 {
            guard += 1;
            let left_over = metres - (self.length() - start_len);
            match rng.random_range(0..3) {
                0 => {
                    let h = away + uniform(rng, (-1.6, 1.6));
                    self.face(h);
                    self.straight(uniform(rng, (0.3, 2.0)).min(left_over.max(0.15)), true);
                }
                1 => {
                    let r = self.quad().saturating_sub(rng.random_range(1..=4));
                    let off = wrap_angle(self.pose.theta - away);
                    let left = if off.abs() > 1.2 { off < 0.0 } else { rng.random::<bool>() };
                    self.arc(r, rng.random_range(2..=6), left, true);
                }
                _ => self.straight(uniform(rng, (0.3, 1.5)).min(left_over.max(0.15)), true),
            }
        }
    }

    /// Driven length of the robot centre, metres.
    pub fn length(&self) -> f32 {
        self.substeps.windows(2).map(|w| (w[1].position() - w[0].position()).length()).sum()
    }

    /// Every sub-step pose from the start.
    pub fn substeps(&self) -> &[Pose] {
        &self.substeps
    }

    pub(super) fn into_walk(self) -> (Walk, Vec<Pose>) {
        (
            Walk { actions: self.seq, poses: self.poses.iter().map(|p| [p.x, p.y, p.theta]).collect() },
            self.substeps,
        )
    }
}

/// The swept footprint of the walk, grown by a clearance: what free obstacles keep out of.
pub(super) struct KeepOut {
    rects: Vec<(parry2d::math::Pose, Cuboid, f32)>,
}

impl KeepOut {
    pub(super) fn new(poses: &[Pose], half: Vec2, clearance: f32) -> Self {
        let h = half + Vec2::splat(clearance);
        let shape = Cuboid::new(h);
        Self { rects: poses.iter().step_by(2).map(|p| (p.to_parry(), shape, h.length())).collect() }
    }

    fn hit(&self, shape: &dyn Shape, pose: &parry2d::math::Pose) -> bool {
        let radius = shape.compute_local_bounding_sphere().radius();
        self.rects.iter().any(|(rp, rect, r)| {
            let reach = r + radius;
            rp.translation.distance_squared(pose.translation) <= reach * reach
                && intersection_test(pose, shape, rp, rect).map_or(true, |i| i.intersecting)
        })
    }

    pub(super) fn admits(&self, o: &Obstacle) -> bool {
        match o {
            Obstacle::Box { center, half_extents, angle } => !self.hit(
                &Cuboid::new(Vec2::from(*half_extents)),
                &parry2d::math::Pose::new(Vec2::from(*center), *angle),
            ),
            Obstacle::Disc { center, radius } => {
                !self.hit(&Ball::new(*radius), &parry2d::math::Pose::new(Vec2::from(*center), 0.0))
            }
            Obstacle::Polygon { .. } => true,
        }
    }
}

/// The pieces of one piece of furniture at `at` (its centre) turned by `angle`.
pub(super) fn furniture(rng: &mut ChaCha8Rng, at: Vec2, angle: f32, kind: u32) -> Vec<Obstacle> {
    let rot = |p: Vec2| Pose::new(at.x, at.y, angle).transform_point(p);
    let legs = |a: f32, b: f32, r: f32| -> Vec<Obstacle> {
        [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
            .iter()
            .map(|(sx, sy)| Obstacle::disc(rot(Vec2::new(sx * a, sy * b)), r))
            .collect()
    };
    match kind {
        // A chair: four thin legs, sometimes a backrest.
        0 => {
            let a = 0.5 * uniform(rng, (0.38, 0.52));
            let mut v = legs(a, a, uniform(rng, (0.012, 0.025)));
            if rng.random_bool(0.4) {
                v.push(Obstacle::rect(rot(Vec2::new(-a, 0.0)), Vec2::new(0.02, a), angle));
            }
            v
        }
        // A table: four legs, round or square.
        1 => {
            let (a, b) = (0.5 * uniform(rng, (0.7, 1.6)), 0.5 * uniform(rng, (0.6, 1.0)));
            if rng.random_bool(0.5) {
                legs(a, b, uniform(rng, (0.02, 0.04)))
            } else {
                let s = uniform(rng, (0.02, 0.035));
                [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
                    .iter()
                    .map(|(sx, sy)| Obstacle::rect(rot(Vec2::new(sx * a, sy * b)), Vec2::splat(s), angle))
                    .collect()
            }
        }
        // A bed or a sofa seen from below the lidar's plane: a solid box.
        2 => vec![Obstacle::rect(
            at,
            Vec2::new(0.5 * uniform(rng, (0.8, 2.0)), 0.5 * uniform(rng, (0.6, 1.6))),
            angle,
        )],
        // A box or a bin.
        3 => vec![Obstacle::rect(at, Vec2::new(uniform(rng, (0.05, 0.3)), uniform(rng, (0.05, 0.3))), angle)],
        // A round thing: a bin, a plant pot, a pillar.
        _ => vec![Obstacle::disc(at, uniform(rng, (0.03, 0.2)))],
    }
}

/// The parts of a scene before the room walls.
pub(super) struct Draft {
    pub(super) walk: Walk,
    pub(super) substeps: Vec<Pose>,
    pub(super) obstacles: Vec<Obstacle>,
    /// Extra room around the walk, metres.
    pub(super) margin: f32,
}

/// Scatters free obstacles around the walk: `n` pieces of furniture of the kinds `kinds`
/// within `spread` of the walk's bounding box.
pub(super) fn scatter(
    rng: &mut ChaCha8Rng,
    keep: &KeepOut,
    substeps: &[Pose],
    spread: f32,
    n: usize,
    kinds: &[u32],
    out: &mut Vec<Obstacle>,
) {
    let (lo, hi) = extent(substeps.iter().map(|p| p.position()));
    let (lo, hi) = (lo - Vec2::splat(spread), hi + Vec2::splat(spread));
    for _ in 0..n {
        let at = Vec2::new(rng.random_range(lo.x..=hi.x), rng.random_range(lo.y..=hi.y));
        let kind = kinds[rng.random_range(0..kinds.len())];
        let angle = rng.random_range(-PI..PI);
        for o in furniture(rng, at, angle, kind) {
            if keep.admits(&o) {
                out.push(o);
            }
        }
    }
}

pub(super) fn extent(points: impl Iterator<Item = Vec2>) -> (Vec2, Vec2) {
    points.fold((Vec2::splat(f32::INFINITY), Vec2::splat(f32::NEG_INFINITY)), |(lo, hi), p| {
        (lo.min(p), hi.max(p))
    })
}

/// Ends a family's draft: free furniture (`count` pieces of `kinds`, kept out of the walk's
/// sweep grown by a clearance drawn from `clear`) around the walk, and the room's margin
/// drawn from `margin`.
#[allow(clippy::too_many_arguments)]
pub(super) fn furnish(
    rng: &mut ChaCha8Rng,
    w: Walker,
    half: Vec2,
    mut obstacles: Vec<Obstacle>,
    clear: (f32, f32),
    count: std::ops::Range<usize>,
    kinds: &[u32],
    margin: (f32, f32),
) -> Draft {
    let keep = KeepOut::new(w.substeps(), half, uniform(rng, clear));
    let n = rng.random_range(count);
    scatter(rng, &keep, w.substeps(), 1.0, n, kinds, &mut obstacles);
    let (walk, substeps) = w.into_walk();
    Draft { walk, substeps, obstacles, margin: uniform(rng, margin) }
}
