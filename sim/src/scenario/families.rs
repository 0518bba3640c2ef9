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
//! clutter and one of the traps), `partition` (rooms split by walls with narrow openings),
//! `dining` (under a dining table with chairs pushed in, the furniture laid first) and
//! `chairs` (the same, packed tight). Targets lie 0.3-8 m away, in open space or just past a
//! mouth, at any heading.
//!
//! Out-of-distribution families ([`Family::HELD_OUT`]), never trained on: `doorway` (two
//! rooms joined by a door 0.40-0.55 m wide in a long wall), `bed` (the start under a bed:
//! a large frame of legs with slats on the sides, headboard against a wall) and `dense`
//! (thin cylinders at two to three times the clutter family's density).

use super::{Bounds, Scenario, ScenarioError, Walk};
use crate::actions::ActionSet;
use crate::config::{ActionsConfig, RobotConfig, ScenarioConfig};
use crate::geometry::{Pose, wrap_angle};
use crate::robot::Footprint;
use crate::world::{Obstacle, World};
use glam::Vec2;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f32::consts::{FRAC_PI_2, PI};

/// Every sub-step pose of a kept scene's walk is at least this far from every obstacle,
/// metres (the action mask's default margin is 0.01 m).
pub const MIN_CLEARANCE: f32 = 0.012;

pub use super::family::Family;
pub use super::walker::Walker;
use super::walker::{Draft, KeepOut, extent, furnish, scatter, uniform};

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
        Family::Slot => slot(rng, actions, half),
        Family::Maze => maze(rng, actions, half),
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
        Family::Dining | Family::Chairs => {
            // `chairs` is the same corner packed tight (issue #24's kitchen, whose ways out
            // are 0.47-0.58 m where `dining`'s are 0.68-0.85 at the quartiles): chairs a few
            // centimetres apart, nearly always one at each end, so the way out is under a
            // chair between its legs or past a table leg. `dining`'s draws are untouched.
            let tight = family == Family::Chairs;
            // Under a dining table with chairs pushed in around it (the kitchen of
            // scenarios/rooms is one). The furniture goes first here, then the walk: of the
            // robot's rotations in place followed by a straight run out (forwards or in
            // reverse), in random order, the first that clears every leg is the escape — out
            // past the end of the table, between two chairs, or under a chair between its
            // legs — and the other sides stay a fence of legs with gaps narrower than the
            // robot. A layout with no such way out is redrawn (the caller's next seed).
            let (a, b) = (0.5 * uniform(rng, (0.8, 1.6)), 0.5 * uniform(rng, (0.6, 1.0)));
            let (dx, dy) = ((a - 0.25).max(0.0), (b - 0.25).max(0.0));
            // The table's pose in the start's frame (the start is the origin).
            let table =
                Pose::new(uniform(rng, (-dx, dx)), uniform(rng, (-dy, dy)), rng.random_range(-PI..PI));
            let at = |x: f32, y: f32| table.transform_point(Vec2::new(x, y));
            let square = rng.random_bool(0.5);
            let leg = uniform(rng, (0.02, 0.035));
            let mut layout = Vec::new();
            for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                let c = at(sx * a, sy * b);
                layout.push(if square {
                    Obstacle::rect(c, Vec2::splat(leg), table.theta)
                } else {
                    Obstacle::disc(c, leg)
                });
            }
            // A chair of half size `s` centred at (x, y) of the table's frame, facing the
            // table along `facing` (its backrest, when it has one, on the far side).
            let chair =
                |rng: &mut ChaCha8Rng, x: f32, y: f32, s: f32, facing: f32, out: &mut Vec<Obstacle>| {
                    let r = uniform(rng, (0.012, 0.025));
                    let c = Pose::new(x, y, facing);
                    for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                        let p = c.transform_point(Vec2::new(sx * s, sy * s));
                        out.push(Obstacle::disc(at(p.x, p.y), r));
                    }
                    if rng.random_bool(0.4) {
                        let p = c.transform_point(Vec2::new(-s, 0.0));
                        out.push(Obstacle::rect(at(p.x, p.y), Vec2::new(0.02, s), table.theta + facing));
                    }
                };
            // Along both long sides, pushed in so that the front legs stand near the edge.
            for side in [-1.0f32, 1.0] {
                let mut x = -a + uniform(rng, (-0.1, 0.15));
                loop {
                    let s = 0.5 * uniform(rng, (0.38, 0.5));
                    if x + 2.0 * s > a + 0.15 {
                        break;
                    }
                    if rng.random_bool(if tight { 0.97 } else { 0.9 }) {
                        let y = side * (b + uniform(rng, (0.0, s + 0.03)));
                        chair(rng, x + s, y, s, if side > 0.0 { -FRAC_PI_2 } else { FRAC_PI_2 }, &mut layout);
                    }
                    x += 2.0 * s + uniform(rng, if tight { (0.0, 0.08) } else { (0.04, 0.3) });
                }
            }
            // Often one at an end.
            for end in [-1.0f32, 1.0] {
                if rng.random_bool(if tight { 0.85 } else { 0.4 }) {
                    let s = 0.5 * uniform(rng, (0.38, 0.5));
                    let x = end * (a + uniform(rng, (0.0, s + 0.03)));
                    let y = uniform(rng, (-0.1, 0.1));
                    chair(rng, x, y, s, if end > 0.0 { PI } else { 0.0 }, &mut layout);
                }
            }
            let mut ways: Vec<(usize, bool, bool)> = (0..=6)
                .flat_map(|n| [(n, true, true), (n, false, true), (n, true, false), (n, false, false)])
                .collect();
            ways.shuffle(rng);
            let clear = uniform(rng, (0.015, 0.04));
            let out_len = uniform(rng, (0.9, 1.6));
            let found = ways.into_iter().find_map(|(n, left, forward)| {
                let mut t = Walker::new(actions, start);
                t.rotate(n, left);
                let turned = t.pose();
                t.straight(out_len, forward);
                let keep = KeepOut::new(t.substeps(), half, clear);
                layout.iter().all(|o| keep.admits(o)).then_some((t, turned, forward))
            });
            let Some((found, turned, forward)) = found else {
                return Draft { walk: Walk::default(), substeps: Vec::new(), obstacles, margin: 0.0 };
            };
            if tight {
                // A chair pulled in close on the way out: a leg on each side of the straight
                // run, 0.25-0.6 m from the start, the gap between them the robot's width, the
                // clearance on both sides and 0-10 cm more (the kitchen's is 0.47 m for this
                // 0.35 m robot). A leg that the rotation's sweep would touch is left out.
                let dir = Vec2::from_angle(turned.theta) * if forward { 1.0 } else { -1.0 };
                let centre = turned.position() + dir * uniform(rng, (0.25, 0.6));
                let r = uniform(rng, (0.012, 0.025));
                let gap = 2.0 * (half.y + clear) + uniform(rng, (0.0, 0.1));
                let keep = KeepOut::new(found.substeps(), half, clear);
                for side in [-1.0f32, 1.0] {
                    let leg = Obstacle::disc(centre + dir.perp() * side * (0.5 * gap + r), r);
                    if keep.admits(&leg) {
                        layout.push(leg);
                    }
                }
            }
            w = found;
            obstacles.extend(layout);
            let away = w.pose().theta;
            let len = open_walk(rng).min(4.0);
            w.wander(rng, len, away);
            end_turn(rng, &mut w);
            furnish(rng, w, half, obstacles, (0.05, 0.2), 1..5, &[0, 2, 3], (0.3, 1.0))
        }
        // Refused by `generate_family`: no walk, so no scene.
        Family::Corridor => Draft { walk: Walk::default(), substeps: Vec::new(), obstacles, margin: 0.0 },
    }
}

/// A dead-end slot the robot starts deep inside (`slot`): the robot's width + 0.08-0.40 m
/// wide, 0.6-3 m deep, walls 2-20 cm thick, facing the end, sideways or out. Too narrow to
/// turn in (under the footprint's diagonal plus the clearance) it reverses the whole way
/// out; wide enough, it turns in place and drives out forwards half the time. The target
/// lies 0.3-6 m behind the mouth, among 0-12 pieces of furniture.
fn slot(rng: &mut ChaCha8Rng, actions: &ActionSet, half: Vec2) -> Draft {
    let start = Pose::new(0.0, 0.0, rng.random_range(-PI..PI));
    let circ = half.length();
    let width = 2.0 * half.y + uniform(rng, (0.08, 0.40));
    let t = uniform(rng, (0.02, 0.2));
    let turnable = width >= 2.0 * circ + 4.0 * MIN_CLEARANCE;
    let r: f32 = rng.random();
    let turn = turnable && r < 0.6;
    // The centre's distance to the end wall: the footprint's half length and a gap, or the
    // circumscribed radius and a gap where it turns in place.
    let end = if turn { circ + 2.0 * MIN_CLEARANCE } else { half.x } + uniform(rng, (0.02, 0.15));
    let depth = uniform(rng, (0.6, 3.0)).max(end + circ + 0.05);
    // The slot's frame is the start's: its end at +x, its mouth at x = mouth.
    let mouth = end - depth;
    let out_heading = start.theta + PI;
    // How far the centre drives to clear the mouth by 0.3 m.
    let out = -mouth + circ + 0.3;
    let mut w = Walker::new(actions, start);
    if turn && r < 0.25 {
        // Sideways (the slot is wide enough to turn in): turn to face out and drive.
        let side = if rng.random::<bool>() { FRAC_PI_2 } else { -FRAC_PI_2 };
        w = Walker::new(actions, Pose::new(0.0, 0.0, start.theta + side + uniform(rng, (-0.3, 0.3))));
        w.face(out_heading);
        w.straight(out, true);
    } else if turn {
        w.face(out_heading);
        w.straight(out, true);
    } else {
        // Facing the end: reverse out the whole way.
        w.straight(out, false);
    }
    // Behind the mouth: on to a target 0.3-6 m away, at any heading.
    let heading = w.pose().theta;
    let forward = wrap_angle(heading - out_heading).abs() < FRAC_PI_2;
    if !forward && rng.random_bool(0.7) {
        w.face(out_heading + uniform(rng, (-1.5, 1.5)));
    }
    let len = uniform(rng, (0.3, 6.0));
    w.wander(rng, len, out_heading);
    if rng.random_bool(0.5) {
        w.rotate(rng.random_range(1..=4), rng.random::<bool>());
    }
    let f = start;
    let hl = 0.5 * (end - mouth);
    let cx = mouth + hl;
    let mut obstacles = Vec::new();
    for s in [1.0f32, -1.0] {
        obstacles.push(Obstacle::rect(
            f.transform_point(Vec2::new(cx, s * (0.5 * width + 0.5 * t))),
            Vec2::new(hl, 0.5 * t),
            f.theta,
        ));
    }
    obstacles.push(Obstacle::rect(
        f.transform_point(Vec2::new(end + 0.5 * t, 0.0)),
        Vec2::new(0.5 * t, 0.5 * width + t),
        f.theta,
    ));
    furnish(rng, w, half, obstacles, (0.05, 0.3), 0..13, &[0, 1, 2, 3, 4], (0.3, 1.5))
}

/// A maze of square cells (`maze`, the validation family: a grid and a spanning tree, the
/// layout first and the walk read off it, unlike every training family): 3-5 by 3-5 cells
/// of the circumscribed diameter + 0.25-0.6 m, walls 3-8 cm thick, one opening in the outer
/// wall. The robot starts in a dead-end cell facing its closed end, turns, and drives the
/// tree's path from cell centre to cell centre out of the maze, to a target 0.3-2.5 m
/// outside.
fn maze(rng: &mut ChaCha8Rng, actions: &ActionSet, half: Vec2) -> Draft {
    let circ = half.length();
    let (nx, ny) = (rng.random_range(3..=5usize), rng.random_range(3..=5usize));
    let cell = 2.0 * circ + uniform(rng, (0.25, 0.6));
    let t = uniform(rng, (0.03, 0.08));
    let n = nx * ny;
    let id = |i: usize, j: usize| j * nx + i;
    let neighbours = |c: usize| {
        let (i, j) = (c % nx, c / nx);
        let mut v = Vec::with_capacity(4);
        if i > 0 {
            v.push(c - 1);
        }
        if i + 1 < nx {
            v.push(c + 1);
        }
        if j > 0 {
            v.push(c - nx);
        }
        if j + 1 < ny {
            v.push(c + nx);
        }
        v
    };
    // The spanning tree: a randomised depth-first search.
    let mut parent = vec![usize::MAX; n];
    let mut seen = vec![false; n];
    let mut open = std::collections::HashSet::new();
    let root = rng.random_range(0..n);
    let mut stack = vec![root];
    seen[root] = true;
    while let Some(&c) = stack.last() {
        let mut next: Vec<usize> = neighbours(c).into_iter().filter(|d| !seen[*d]).collect();
        if next.is_empty() {
            stack.pop();
            continue;
        }
        next.shuffle(rng);
        let d = next[0];
        seen[d] = true;
        parent[d] = c;
        open.insert((c.min(d), c.max(d)));
        stack.push(d);
    }
    let degree =
        |c: usize| neighbours(c).into_iter().filter(|d| open.contains(&(c.min(*d), c.max(*d)))).count();
    // The exit: a cell on the outer wall, and the side it opens to.
    let border: Vec<(usize, (i32, i32))> = (0..n)
        .flat_map(|c| {
            let (i, j) = (c % nx, c / nx);
            let mut v = Vec::new();
            if i == 0 {
                v.push((c, (-1, 0)));
            }
            if i + 1 == nx {
                v.push((c, (1, 0)));
            }
            if j == 0 {
                v.push((c, (0, -1)));
            }
            if j + 1 == ny {
                v.push((c, (0, 1)));
            }
            v
        })
        .collect();
    let (exit, exit_dir) = border[rng.random_range(0..border.len())];
    let leaves: Vec<usize> = (0..n).filter(|c| *c != exit && degree(*c) == 1).collect();
    let Some(&start_cell) = leaves.get(rng.random_range(0..leaves.len().max(1))) else {
        return Draft { walk: Walk::default(), substeps: Vec::new(), obstacles: Vec::new(), margin: 0.0 };
    };
    // The tree's path from the start to the exit: up from both to their common ancestor.
    let up = |mut c: usize| {
        let mut v = vec![c];
        while parent[c] != usize::MAX {
            c = parent[c];
            v.push(c);
        }
        v
    };
    let (a, b) = (up(start_cell), up(exit));
    let common = a.iter().find(|c| b.contains(c)).copied().unwrap_or(root);
    let mut path: Vec<usize> = a.iter().copied().take_while(|c| *c != common).collect();
    path.push(common);
    let down: Vec<usize> = b.iter().copied().take_while(|c| *c != common).collect();
    path.extend(down.into_iter().rev());
    // The maze's frame: the start cell's centre at the origin, rotated at random.
    let rot = rng.random_range(-PI..PI);
    let frame = Pose::new(0.0, 0.0, rot);
    let (si, sj) = ((start_cell % nx) as f32, (start_cell / nx) as f32);
    let at = |x: f32, y: f32| frame.transform_point(Vec2::new((x - si) * cell, (y - sj) * cell));
    let centre = |c: usize| at((c % nx) as f32, (c / nx) as f32);
    // Facing the start cell's closed end: away from its one opening.
    let opening = path.get(1).map_or(Vec2::X, |c| centre(*c) - centre(start_cell));
    let heading = opening.y.atan2(opening.x) + PI + uniform(rng, (-0.6, 0.6));
    let mut w = Walker::new(actions, Pose::new(0.0, 0.0, heading));
    let step = actions.get(actions.len() - 4).map_or(0.15, |x| x.v.abs() * actions.dt());
    let drive_to = |w: &mut Walker, goal: Vec2| {
        let d = goal - w.pose().position();
        w.face(d.y.atan2(d.x));
        w.straight((d.length() - 0.5 * step).max(0.0), true);
    };
    for c in path.iter().skip(1) {
        drive_to(&mut w, centre(*c));
    }
    let (ei, ej) = ((exit % nx) as f32, (exit / nx) as f32);
    let outside = at(ei + exit_dir.0 as f32, ej + exit_dir.1 as f32);
    drive_to(&mut w, outside);
    let away = w.pose().theta;
    let len = uniform(rng, (0.3, 2.5));
    w.wander(rng, len, away);
    if rng.random_bool(0.5) {
        w.rotate(rng.random_range(1..=4), rng.random::<bool>());
    }
    // The walls: every cell edge the tree does not pass, the exit's left open.
    let mut obstacles = Vec::new();
    let mut wall = |x: f32, y: f32, vertical: bool| {
        let half_extent = if vertical {
            Vec2::new(0.5 * t, 0.5 * (cell + t))
        } else {
            Vec2::new(0.5 * (cell + t), 0.5 * t)
        };
        obstacles.push(Obstacle::rect(at(x, y), half_extent, rot));
    };
    for j in 0..ny {
        for i in 0..=nx {
            let (l, r) = (i.checked_sub(1).map(|i| id(i, j)), (i < nx).then(|| id(i, j)));
            let passage = match (l, r) {
                (Some(l), Some(r)) => open.contains(&(l.min(r), l.max(r))),
                (None, Some(c)) => c == exit && exit_dir == (-1, 0),
                (Some(c), None) => c == exit && exit_dir == (1, 0),
                _ => false,
            };
            if !passage {
                wall(i as f32 - 0.5, j as f32, true);
            }
        }
    }
    for i in 0..nx {
        for j in 0..=ny {
            let (d, u) = (j.checked_sub(1).map(|j| id(i, j)), (j < ny).then(|| id(i, j)));
            let passage = match (d, u) {
                (Some(d), Some(u)) => open.contains(&(d.min(u), d.max(u))),
                (None, Some(c)) => c == exit && exit_dir == (0, -1),
                (Some(c), None) => c == exit && exit_dir == (0, 1),
                _ => false,
            };
            if !passage {
                wall(i as f32, j as f32 - 0.5, false);
            }
        }
    }
    let (walk, substeps) = w.into_walk();
    Draft { walk, substeps, obstacles, margin: uniform(rng, (0.3, 1.0)) }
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

/// One scene of a walk-first `family` from `seed`: None when the attempt fails its
/// clearance check (the caller draws another seed); an error for `corridor`, whose scenes
/// come from the path-first generator (`super::generate`), not from a walk.
pub fn generate_family(
    family: Family,
    seed: u64,
    robot: &RobotConfig,
    actions_cfg: &ActionsConfig,
    cfg: &ScenarioConfig,
) -> Result<Option<Scenario>, ScenarioError> {
    if family == Family::Corridor {
        return Err(ScenarioError::Family {
            family: family.as_str().into(),
            problem: "its scenes come from the path-first generator (the fixed sets), not from a walk".into(),
        });
    }
    Ok(walk_first(family, seed, robot, actions_cfg, cfg))
}

fn walk_first(
    family: Family,
    seed: u64,
    robot: &RobotConfig,
    actions_cfg: &ActionsConfig,
    cfg: &ScenarioConfig,
) -> Option<Scenario> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let actions = ActionSet::new(robot, actions_cfg);
    let half = Footprint::from_config(robot).half_box();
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
    let target = *substeps.last()?;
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
/// the check (up to `cfg.max_attempts`, at least one; None when every attempt failed).
pub fn family_member(
    family: Family,
    set_seed: u64,
    salt: u64,
    index: usize,
    robot: &RobotConfig,
    actions: &ActionsConfig,
    cfg: &ScenarioConfig,
) -> Result<Option<Scenario>, ScenarioError> {
    use super::sets::mix;
    // `chairs` packs its corner so tight that most layouts leave no straight way out: it is
    // given ten times the attempts (the first ones are every family's, so the scenes the
    // shorter search found stay the same).
    let attempts = cfg.max_attempts.max(1) * if family == Family::Chairs { 40 } else { 4 };
    for attempt in 0..attempts {
        let seed = mix(mix(mix(set_seed ^ salt) ^ (family as u64) << 40 ^ index as u64) ^ attempt as u64);
        if let Some(mut s) = generate_family(family, seed, robot, actions, cfg)? {
            s.name = format!("{}-{index:04}", family.as_str());
            return Ok(Some(s));
        }
    }
    Ok(None)
}

/// The configs a scene is generated from.
#[derive(Debug, Clone, Copy)]
pub struct Configs<'a> {
    pub robot: &'a RobotConfig,
    pub actions: &'a ActionsConfig,
    pub scenarios: &'a ScenarioConfig,
}

/// `count` scenes of `family` on `threads` threads, in index order (independent of the
/// thread count); an index whose every attempt failed is left out.
pub fn family_set(
    family: Family,
    set_seed: u64,
    salt: u64,
    count: usize,
    configs: Configs<'_>,
    threads: usize,
) -> Result<Vec<Scenario>, ScenarioError> {
    let Configs { robot, actions, scenarios: cfg } = configs;
    let scenes = crate::parallel::ordered_map(
        count,
        threads,
        || (),
        |_, i| family_member(family, set_seed, salt, i, robot, actions, cfg),
    );
    let mut out = Vec::with_capacity(count);
    for s in scenes {
        out.extend(s?);
    }
    Ok(out)
}

/// The salt of the training pool and of the held-out suite: the two never share a seed.
pub const TRAIN_SALT: u64 = 0x6661_6d2d_7472_6169;
pub const SUITE_SALT: u64 = 0x6661_6d2d_6f6f_6421;
/// The salt of the validation set (`escape scenarios validation`).
pub const VALIDATION_SALT: u64 = 0x6661_6d2d_7661_6c69;
/// The salt of the promotion gate's set (`escape scenarios gate`, `escape eval --promote`):
/// the training families drawn from seeds no training pool, suite or recipe ever saw.
pub const GATE_SALT: u64 = 0x6661_6d2d_6761_7465;
