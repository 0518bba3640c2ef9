//! Scene families: domain randomisation beyond the path-first corridors of the fixed sets.
//!
//! Every family is built **walk first**, as the corridors are: a sequence of the robot's
//! own actions is driven from the start (rotations in place, straight runs forwards or in
//! reverse, arcs), its swept footprint is kept free, and the family's structures are laid
//! around it — the narrow mouth of a pocket exactly where the walk leaves it, a ring's one
//! real gap where the walk crosses it, chair legs around a start under the chair — while
//! free furniture and clutter is dropped wherever it would touch the kept-free sweep. The
//! walk's end is the target, so every scene has an escape by construction; a scene is kept
//! only when every sub-step pose of the walk clears the obstacles by [`MIN_CLEARANCE`]
//! (more than the action mask's margin), and the tests replay the walks in the simulator.
//!
//! Training families ([`Family::TRAINING`]): `corridor` (the path-first generator of
//! [`super::generate`], its five categories), `room` (an open room of random size with
//! chairs, tables, beds, sofas and boxes; the start sometimes under a chair), `clutter`
//! (cylinders and boxes at a random density), `pocket` (a pocket just big enough to turn
//! in, behind a narrow mouth), `deadend` (a narrow dead-end corridor 1-5 m long: reverse out),
//! `ring` (an enclosure of boxes with false gaps and one real exit) and `mix` (a room with
//! clutter and one of the traps). Targets lie 0.3-8 m away, in open space or just past a
//! mouth, at any heading.
//!
//! Out-of-distribution families ([`Family::HELD_OUT`]), never trained on: `doorway` (two
//! rooms joined by a door 0.40-0.55 m wide in a long wall), `bed` (the start under a bed:
//! a large frame of legs with slats on the sides, headboard against a wall) and `dense`
//! (thin cylinders at two to three times the clutter family's density).

use super::{Bounds, Scenario, Walk};
use crate::actions::ActionSet;
use crate::config::{ActionsConfig, RobotConfig, ScenarioConfig};
use crate::geometry::{Pose, wrap_angle};
use crate::robot::Footprint;
use crate::world::{Obstacle, World};
use glam::Vec2;
use parry2d::query::intersection_test;
use parry2d::shape::{Ball, Cuboid, Shape};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f32::consts::{FRAC_PI_2, PI};

/// Every sub-step pose of a kept scene's walk is at least this far from every obstacle,
/// metres (the action mask's default margin is 0.01 m).
pub const MIN_CLEARANCE: f32 = 0.012;

/// A family of scenes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Family {
    Corridor,
    Room,
    Clutter,
    Pocket,
    DeadEnd,
    Ring,
    Mix,
    Doorway,
    Bed,
    Dense,
    /// Added after the others: the discriminants (which seed each family) stay as they were.
    Partition,
}

impl Family {
    /// The families `escape train` draws from.
    pub const TRAINING: [Family; 8] = [
        Family::Corridor,
        Family::Room,
        Family::Clutter,
        Family::Pocket,
        Family::DeadEnd,
        Family::Ring,
        Family::Mix,
        Family::Partition,
    ];
    /// The out-of-distribution families: never in training.
    pub const HELD_OUT: [Family; 3] = [Family::Doorway, Family::Bed, Family::Dense];

    pub fn as_str(self) -> &'static str {
        match self {
            Family::Corridor => "corridor",
            Family::Room => "room",
            Family::Clutter => "clutter",
            Family::Pocket => "pocket",
            Family::DeadEnd => "deadend",
            Family::Ring => "ring",
            Family::Mix => "mix",
            Family::Partition => "partition",
            Family::Doorway => "doorway",
            Family::Bed => "bed",
            Family::Dense => "dense",
        }
    }

    pub fn parse(s: &str) -> Option<Family> {
        Self::TRAINING.into_iter().chain(Self::HELD_OUT).find(|f| f.as_str().eq_ignore_ascii_case(s))
    }

    pub fn held_out(self) -> bool {
        Self::HELD_OUT.contains(&self)
    }
}

fn uniform(rng: &mut ChaCha8Rng, (a, b): (f32, f32)) -> f32 {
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

    /// Drives action `a` for one whole interval.
    pub fn push(&mut self, a: u8) {
        let action = self.actions.get(a as usize).expect("an index of the action set");
        let k = self.actions.substeps();
        for j in 1..=k {
            self.substeps.push(self.actions.substep_pose(&self.pose, action, j));
        }
        self.pose = self.actions.substep_pose(&self.pose, action, k);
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

    fn into_walk(self) -> (Walk, Vec<Pose>) {
        (
            Walk { actions: self.seq, poses: self.poses.iter().map(|p| [p.x, p.y, p.theta]).collect() },
            self.substeps,
        )
    }
}

/// The swept footprint of the walk, grown by a clearance: what free obstacles keep out of.
struct KeepOut {
    rects: Vec<(parry2d::math::Pose, Cuboid, f32)>,
}

impl KeepOut {
    fn new(poses: &[Pose], half: Vec2, clearance: f32) -> Self {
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

    fn admits(&self, o: &Obstacle) -> bool {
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
fn furniture(rng: &mut ChaCha8Rng, at: Vec2, angle: f32, kind: u32) -> Vec<Obstacle> {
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
struct Draft {
    walk: Walk,
    substeps: Vec<Pose>,
    obstacles: Vec<Obstacle>,
    /// Extra room around the walk, metres.
    margin: f32,
}

/// Scatters free obstacles around the walk: `n` pieces of furniture of the kinds `kinds`
/// within `spread` of the walk's bounding box.
fn scatter(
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

fn extent(points: impl Iterator<Item = Vec2>) -> (Vec2, Vec2) {
    points.fold((Vec2::splat(f32::INFINITY), Vec2::splat(f32::NEG_INFINITY)), |(lo, hi), p| {
        (lo.min(p), hi.max(p))
    })
}

/// Ends a family's draft: free furniture (`count` pieces of `kinds`, kept out of the walk's
/// sweep grown by a clearance drawn from `clear`) around the walk, and the room's margin
/// drawn from `margin`.
#[allow(clippy::too_many_arguments)]
fn furnish(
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

/// A U-shaped pocket around the start whose mouth of `width` faces `heading`; `inner` is the
/// half size of its inside (square), `depth` the thickness of the mouth's jaws.
fn pocket_walls(centre: Vec2, heading: f32, inner: f32, width: f32, jaw: f32) -> Vec<Obstacle> {
    let f = Pose::new(centre.x, centre.y, heading);
    let t = 0.05;
    let side = inner + 2.0 * t;
    let mut v = vec![
        // back wall and the two sides
        Obstacle::rect(f.transform_point(Vec2::new(-inner - t, 0.0)), Vec2::new(t, side), heading),
        Obstacle::rect(f.transform_point(Vec2::new(0.0, inner + t)), Vec2::new(inner + t, t), heading),
        Obstacle::rect(f.transform_point(Vec2::new(0.0, -inner - t)), Vec2::new(inner + t, t), heading),
    ];
    // The front: two jaws leaving the mouth open.
    let half_jaw = 0.5 * (inner + 2.0 * t - 0.5 * width);
    if half_jaw > 0.005 {
        let y = 0.5 * width + half_jaw;
        for s in [1.0, -1.0] {
            v.push(Obstacle::rect(
                f.transform_point(Vec2::new(inner + 0.5 * jaw, s * y)),
                Vec2::new(0.5 * jaw, half_jaw),
                heading,
            ));
        }
    }
    v
}

/// One scene of `family` from `seed` (before the clearance check; see [`generate_family`]).
fn draft(family: Family, rng: &mut ChaCha8Rng, actions: &ActionSet, half: Vec2) -> Draft {
    let start = Pose::new(0.0, 0.0, rng.random_range(-PI..PI));
    let mut w = Walker::new(actions, start);
    let mut obstacles = Vec::new();
    let circ = half.length();
    // Where the target goes: within 0.3-8 m (the target is the walk's end).
    let open_walk = |rng: &mut ChaCha8Rng| {
        let r: f32 = rng.random();
        if r < 0.3 {
            uniform(rng, (0.3, 1.2))
        } else if r < 0.8 {
            uniform(rng, (1.2, 4.0))
        } else {
            uniform(rng, (4.0, 8.0))
        }
    };
    let end_turn = |rng: &mut ChaCha8Rng, w: &mut Walker| {
        if rng.random_bool(0.5) {
            w.rotate(rng.random_range(1..=4), rng.random::<bool>());
        }
    };
    match family {
        Family::Room | Family::Clutter | Family::Dense | Family::Mix => {
            // Often start under a chair (room, mix): rotate to face a side and drive out.
            let chair = matches!(family, Family::Room | Family::Mix) && rng.random_bool(0.4);
            let mut chair_pose = None;
            if chair {
                w.rotate(rng.random_range(0..=6), rng.random::<bool>());
                chair_pose = Some(w.pose());
                w.straight(uniform(rng, (0.5, 0.8)), true);
            } else if family == Family::Mix {
                // A pocket or a ring in the room.
                let kind = if rng.random::<bool>() { Family::Pocket } else { Family::Ring };
                return trap(rng, actions, half, kind, true);
            }
            let away = w.pose().theta;
            let len = open_walk(rng);
            w.wander(rng, len, away);
            end_turn(rng, &mut w);
            let clear = uniform(rng, (0.03, 0.25));
            let keep = KeepOut::new(w.substeps(), half, clear);
            if let Some(c) = chair_pose {
                let a = 0.5 * uniform(rng, (0.44, 0.52));
                let r = uniform(rng, (0.012, 0.022));
                for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                    obstacles.push(Obstacle::disc(c.transform_point(Vec2::new(sx * a, sy * a)), r));
                }
            }
            let area = {
                let (lo, hi) = extent(w.substeps().iter().map(|p| p.position()));
                let d = hi - lo + Vec2::splat(2.0);
                d.x * d.y
            };
            let (n, kinds): (usize, &[u32]) = match family {
                Family::Room | Family::Mix => {
                    ((area * uniform(rng, (0.2, 0.5))) as usize, &[0, 0, 1, 2, 2, 3, 4])
                }
                Family::Clutter => ((area * uniform(rng, (0.3, 1.2))) as usize, &[3, 4, 4]),
                _ => ((area * uniform(rng, (2.5, 3.5))) as usize, &[5]),
            };
            if family == Family::Dense {
                // Thin cylinders only.
                let (lo, hi) = extent(w.substeps().iter().map(|p| p.position()));
                let (lo, hi) = (lo - Vec2::splat(1.0), hi + Vec2::splat(1.0));
                for _ in 0..n {
                    let at = Vec2::new(rng.random_range(lo.x..=hi.x), rng.random_range(lo.y..=hi.y));
                    let o = Obstacle::disc(at, uniform(rng, (0.01, 0.03)));
                    if keep.admits(&o) {
                        obstacles.push(o);
                    }
                }
            } else {
                scatter(rng, &keep, w.substeps(), 1.0, n, kinds, &mut obstacles);
                if family == Family::Mix {
                    scatter(rng, &keep, w.substeps(), 1.0, (area * 0.4) as usize, &[3, 4], &mut obstacles);
                }
            }
            let (walk, substeps) = w.into_walk();
            Draft { walk, substeps, obstacles, margin: uniform(rng, (0.3, 1.5)) }
        }
        Family::Pocket | Family::Ring => trap(rng, actions, half, family, false),
        Family::DeadEnd => {
            // Deep in a dead end, facing its end: reverse out the whole way.
            let width = uniform(rng, (0.40, 0.50));
            let length = uniform(rng, (1.0, 5.0));
            let end_gap = uniform(rng, (0.02, 0.12));
            w.straight(length + half.x + 0.3, false);
            let out_heading = start.theta + PI;
            if rng.random_bool(0.7) {
                w.face(out_heading + uniform(rng, (-1.5, 1.5)));
                let len = open_walk(rng).min(4.0);
                w.wander(rng, len, out_heading);
            }
            end_turn(rng, &mut w);
            let f = start;
            let t = uniform(rng, (0.05, 0.12));
            let hl = 0.5 * (length + half.x + end_gap);
            let cx = half.x + end_gap - hl; // the corridor's centre along x, in the start's frame
            for s in [1.0f32, -1.0] {
                obstacles.push(Obstacle::rect(
                    f.transform_point(Vec2::new(cx, s * (0.5 * width + t))),
                    Vec2::new(hl, t),
                    f.theta,
                ));
            }
            obstacles.push(Obstacle::rect(
                f.transform_point(Vec2::new(half.x + end_gap + t, 0.0)),
                Vec2::new(t, 0.5 * width + 2.0 * t),
                f.theta,
            ));
            furnish(rng, w, half, obstacles, (0.05, 0.2), 0..8, &[2, 3, 4], (0.3, 1.2))
        }
        Family::Partition => {
            // Rooms split by partition walls at any angle to the route, each with one to
            // three openings 0.45-1.2 m wide (the route takes one of them), and furniture.
            let walls = rng.random_range(1..=2);
            let mut crossings = Vec::new();
            for _ in 0..walls {
                let run = uniform(rng, (0.5, 2.0));
                w.straight(run, true);
                crossings.push(w.pose());
                w.straight(half.x + 0.3, true);
                if rng.random_bool(0.6) {
                    let away = w.pose().theta;
                    w.face(away + uniform(rng, (-0.8, 0.8)));
                }
            }
            let away = w.pose().theta;
            let len = uniform(rng, (0.3, 2.5));
            w.wander(rng, len, away);
            end_turn(rng, &mut w);
            for c in &crossings {
                // The wall through the crossing, at up to 35 degrees off square to the route.
                let tilt = uniform(rng, (-0.6, 0.6));
                let along = c.theta + FRAC_PI_2 + tilt;
                let dir = Vec2::new(along.cos(), along.sin());
                let t = uniform(rng, (0.04, 0.1));
                // The route's opening, widened for the tilt, and a few others along the wall.
                let mut openings = vec![(0.0f32, uniform(rng, (0.45, 1.2)) / tilt.cos())];
                for _ in 0..rng.random_range(0..=2) {
                    let at = uniform(rng, (0.8, 3.0)) * if rng.random::<bool>() { 1.0 } else { -1.0 };
                    openings.push((at, uniform(rng, (0.2, 1.0))));
                }
                openings.sort_by(|a, b| a.0.total_cmp(&b.0));
                // Wall pieces between the openings, along [-4, 4] m of the wall's line.
                let mut piece = |from: f32, to: f32| {
                    if to - from > 0.05 {
                        let mid = 0.5 * (from + to);
                        obstacles.push(Obstacle::rect(
                            c.position() + dir * mid,
                            Vec2::new(0.5 * (to - from), t),
                            along,
                        ));
                    }
                };
                let mut from = -4.0f32;
                for (at, width) in openings.iter().copied() {
                    piece(from, at - 0.5 * width);
                    from = from.max(at + 0.5 * width);
                }
                piece(from, 4.0);
            }
            furnish(rng, w, half, obstacles, (0.05, 0.25), 2..12, &[0, 1, 2, 3, 4], (0.3, 1.0))
        }
        Family::Doorway => {
            // Cross a long wall through a door, from one room into the next.
            let before = uniform(rng, (0.6, 2.5));
            w.straight(before, true);
            let door = w.pose();
            w.straight(half.x + 0.5, true);
            let away = w.pose().theta;
            let len = uniform(rng, (0.5, 3.0));
            w.wander(rng, len, away);
            end_turn(rng, &mut w);
            let width = uniform(rng, (0.40, 0.55));
            let t = uniform(rng, (0.05, 0.1));
            let wall = 6.0;
            for s in [1.0f32, -1.0] {
                obstacles.push(Obstacle::rect(
                    door.transform_point(Vec2::new(0.0, s * (0.5 * width + 0.5 * wall))),
                    Vec2::new(t, 0.5 * wall),
                    door.theta,
                ));
            }
            furnish(rng, w, half, obstacles, (0.05, 0.25), 2..10, &[0, 1, 2, 3, 4], (0.3, 1.0))
        }
        Family::Bed => {
            // Under a bed: legs at the corners, slats (false gaps) along one long side, the
            // headboard a solid wall; out through a gap between the foot's legs or the side.
            w.rotate(rng.random_range(0..=6), rng.random::<bool>());
            let out = w.pose();
            let (a, b) = (0.5 * uniform(rng, (1.4, 2.0)), 0.5 * uniform(rng, (0.9, 1.6)));
            // The robot sits off centre: the exit side (the +x side of `out`) is `a` away.
            let off = uniform(rng, (0.0, (a - circ - 0.1).max(0.0)));
            let centre = out.transform_point(Vec2::new(-off, 0.0));
            w.straight(a - off + half.x + 0.3, true);
            let away = w.pose().theta;
            let len = uniform(rng, (0.3, 3.0));
            w.wander(rng, len, away);
            end_turn(rng, &mut w);
            let f = Pose::new(centre.x, centre.y, out.theta);
            let r = uniform(rng, (0.02, 0.04));
            for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                obstacles.push(Obstacle::disc(f.transform_point(Vec2::new(sx * a, sy * b)), r));
            }
            // Headboard opposite the exit.
            obstacles.push(Obstacle::rect(
                f.transform_point(Vec2::new(-a - 0.05, 0.0)),
                Vec2::new(0.05, b),
                f.theta,
            ));
            // Slats along one side: boxes with gaps narrower than the robot.
            let side = if rng.random::<bool>() { 1.0 } else { -1.0 };
            let mut x = -a + 0.1;
            while x < a - 0.1 {
                let hw = uniform(rng, (0.02, 0.06));
                obstacles.push(Obstacle::rect(
                    f.transform_point(Vec2::new(x + hw, side * b)),
                    Vec2::new(hw, 0.02),
                    f.theta,
                ));
                x += 2.0 * hw + uniform(rng, (0.12, 0.3));
            }
            furnish(rng, w, half, obstacles, (0.05, 0.2), 1..6, &[0, 2, 3], (0.3, 1.0))
        }
        Family::Corridor => unreachable!("the corridor family is the path-first generator"),
    }
}

/// A pocket or a ring around the start, in a room (with clutter when `cluttered`).
fn trap(rng: &mut ChaCha8Rng, actions: &ActionSet, half: Vec2, family: Family, cluttered: bool) -> Draft {
    let start = Pose::new(0.0, 0.0, rng.random_range(-PI..PI));
    let mut w = Walker::new(actions, start);
    let mut obstacles = Vec::new();
    let circ = half.length();
    let exit_heading;
    match family {
        Family::Pocket => {
            let width = uniform(rng, (0.39, 0.47));
            let jaw = uniform(rng, (0.05, 0.25));
            let reverse = rng.random_bool(0.3);
            let inner;
            if reverse {
                // Facing into the pocket's back: reverse out (no room to turn).
                inner = uniform(rng, (half.y + 0.02, circ - 0.02));
                exit_heading = start.theta + PI;
                w.straight(inner + jaw + half.x + 0.3, false);
                w.face(exit_heading + uniform(rng, (-1.2, 1.2)));
            } else {
                // Just big enough to turn in: turn to the mouth and drive out.
                inner = circ + uniform(rng, (0.015, 0.06));
                w.rotate(rng.random_range(1..=6), rng.random::<bool>());
                exit_heading = w.pose().theta;
                w.straight(inner + jaw + half.x + 0.3, true);
            }
            let mouth = Pose::new(0.0, 0.0, exit_heading);
            let walls = pocket_walls(mouth.position(), exit_heading, inner, width, jaw);
            obstacles.extend(walls);
        }
        _ => {
            // A ring of boxes around the start: gaps narrower than the robot, one real exit.
            let radius = uniform(rng, (0.55, 1.2));
            w.rotate(rng.random_range(0..=6), rng.random::<bool>());
            exit_heading = w.pose().theta;
            w.straight(radius + half.x + 0.35, true);
            let exit_width = uniform(rng, (0.42, 0.6));
            let t = uniform(rng, (0.04, 0.1));
            let exit_half = (0.5 * exit_width / radius).asin();
            let mut a = exit_half;
            let end = 2.0 * PI - exit_half;
            while a < end - 0.05 {
                let seg = uniform(rng, (0.15, 0.6)).min(radius * (end - a));
                let da = seg / radius;
                if da < 0.02 {
                    break;
                }
                let mid = exit_heading + a + 0.5 * da;
                let c = Vec2::new(mid.cos(), mid.sin()) * (radius + t);
                obstacles.push(Obstacle::rect(c, Vec2::new(t, 0.5 * seg), mid));
                a += da + uniform(rng, (0.08, 0.3)) / radius;
            }
        }
    }
    let len = uniform(rng, (0.3, 4.0));
    w.wander(rng, len, exit_heading);
    if rng.random_bool(0.5) {
        w.rotate(rng.random_range(1..=4), rng.random::<bool>());
    }
    let keep = KeepOut::new(w.substeps(), half, uniform(rng, (0.05, 0.25)));
    let n = if cluttered { rng.random_range(5..25) } else { rng.random_range(0..8) };
    let kinds: &[u32] = if cluttered { &[0, 1, 2, 3, 4] } else { &[2, 3, 4] };
    // Keep furniture out of the trap itself: only what lies outside it.
    let mut free = Vec::new();
    scatter(rng, &keep, w.substeps(), 1.0, n, kinds, &mut free);
    let trap_r = 1.3;
    obstacles.extend(free.into_iter().filter(|o| match o {
        Obstacle::Box { center, .. } | Obstacle::Disc { center, .. } => Vec2::from(*center).length() > trap_r,
        _ => true,
    }));
    let (walk, substeps) = w.into_walk();
    Draft { walk, substeps, obstacles, margin: uniform(rng, (0.3, 1.2)) }
}

/// One scene of a walk-first `family` (not `corridor`) from `seed`: None when the attempt
/// fails its clearance check (the caller draws another seed).
pub fn generate_family(
    family: Family,
    seed: u64,
    robot: &RobotConfig,
    actions_cfg: &ActionsConfig,
    cfg: &ScenarioConfig,
) -> Option<Scenario> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let actions = ActionSet::new(robot, actions_cfg);
    let half = Vec2::new(0.5 * robot.length, 0.5 * robot.width);
    let Draft { walk, substeps, mut obstacles, margin } = draft(family, &mut rng, &actions, half);
    if walk.actions.is_empty() {
        return None;
    }
    let footprint = Footprint::from_config(robot);
    let world = World::new(obstacles.clone()).ok()?;
    if substeps.iter().any(|p| world.clearance(&footprint, p, MIN_CLEARANCE * 2.0) < MIN_CLEARANCE) {
        return None;
    }
    // The room: everything, plus a margin.
    let circ = half.length();
    let (lo, hi) = extent(substeps.iter().map(|p| p.position()));
    let (mut lo, mut hi) =
        crate::clutter::grow_to_obstacles(&world, lo - Vec2::splat(circ), hi + Vec2::splat(circ));
    // Long walls (the doorway's) are cut to the room: the room is the walk's surroundings.
    let (wlo, whi) = extent(substeps.iter().map(|p| p.position()));
    let cap = 2.5;
    lo = lo.max(wlo - Vec2::splat(cap));
    hi = hi.min(whi + Vec2::splat(cap));
    lo -= Vec2::splat(margin);
    hi += Vec2::splat(margin);
    obstacles.extend(crate::clutter::walls_around(lo, hi));
    lo -= Vec2::splat(0.1);
    hi += Vec2::splat(0.1);
    let world = World::new(obstacles.clone()).ok()?;
    if substeps.iter().any(|p| world.clearance(&footprint, p, MIN_CLEARANCE * 2.0) < MIN_CLEARANCE) {
        return None;
    }
    let start = substeps[0];
    let target = *substeps.last().expect("a walk has poses");
    if (target.position() - start.position()).length() < 0.3 {
        return None;
    }
    let (labels, measures) = super::classify::classify(&world, (lo, hi), &start, &target, robot, cfg);
    Some(Scenario {
        format: super::FORMAT.into(),
        version: super::VERSION,
        name: format!("{}-{seed:016x}", family.as_str()),
        seed,
        category: None,
        family: Some(family.as_str().into()),
        labels,
        measures,
        bounds: Bounds { min: lo.into(), max: hi.into() },
        start,
        target,
        walk,
        obstacles,
    })
}

/// Scene `index` of `family` for the set salted by `salt`: the first attempt that passes
/// the check (up to `cfg.max_attempts`; None when every attempt failed).
pub fn family_member(
    family: Family,
    set_seed: u64,
    salt: u64,
    index: usize,
    robot: &RobotConfig,
    actions: &ActionsConfig,
    cfg: &ScenarioConfig,
) -> Option<Scenario> {
    use super::sets::mix;
    (0..cfg.max_attempts.max(1) * 4).find_map(|attempt| {
        let seed = mix(mix(mix(set_seed ^ salt) ^ (family as u64) << 40 ^ index as u64) ^ attempt as u64);
        generate_family(family, seed, robot, actions, cfg).map(|mut s| {
            s.name = format!("{}-{index:04}", family.as_str());
            s
        })
    })
}

/// The configs a scene is generated from.
#[derive(Debug, Clone, Copy)]
pub struct Configs<'a> {
    pub robot: &'a RobotConfig,
    pub actions: &'a ActionsConfig,
    pub scenarios: &'a ScenarioConfig,
}

/// `count` scenes of `family` on `threads` threads, in index order (independent of the
/// thread count).
pub fn family_set(
    family: Family,
    set_seed: u64,
    salt: u64,
    count: usize,
    configs: Configs<'_>,
    threads: usize,
) -> Vec<Scenario> {
    let Configs { robot, actions, scenarios: cfg } = configs;
    let next = std::sync::atomic::AtomicUsize::new(0);
    let slots = std::sync::Mutex::new(vec![None; count]);
    std::thread::scope(|scope| {
        for _ in 0..threads.max(1) {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    if i >= count {
                        break;
                    }
                    let s = family_member(family, set_seed, salt, i, robot, actions, cfg);
                    slots.lock().expect("no panics under the lock")[i] = s;
                }
            });
        }
    });
    slots.into_inner().expect("threads joined").into_iter().flatten().collect()
}

/// The salt of the training pool and of the held-out suite: the two never share a seed.
pub const TRAIN_SALT: u64 = 0x6661_6d2d_7472_6169;
pub const SUITE_SALT: u64 = 0x6661_6d2d_6f6f_6421;
