//! The path-first scenario generator (paper "Experimental Setup", SPEC section 9).
//!
//! 1. **Walk.** From the start, the robot drives a random sequence of the action set's
//!    forward actions — straight runs (the r = 5.12 m pair, alternated) and turns of
//!    r = 0.32 / 0.64 / 1.28 m — until the route length of the category. The walk is the
//!    escape: replaying its actions from the start reaches the target without collision.
//! 2. **Keep-out.** Each walk pose (every other sub-step) keeps free a rectangle: the
//!    footprint grown by 2 cm along the heading and by the clearance profile c(s) sideways.
//!    c(s) is the knob of the features: tight beside and behind the start (C), tight over a
//!    short window of the route (N), wider elsewhere. The start also keeps free a space
//!    behind it.
//! 3. **Walls.** Boxes are placed along both sides of the route and behind the start, each
//!    slid sideways from far out until it touches the keep-out (bisection), so the walls
//!    hug the route at exactly c(s). For S, a stretch of one side near the start is a row
//!    of chair legs (thin discs) with gaps narrower than the robot instead. The walls end
//!    before the target, which opens into the room; four room walls enclose it all.
//! 4. **Start and target.** The start is the walk's first pose, turned by pi half the time
//!    (the robot drove in forwards and must reverse out; its actions are mirrored), the
//!    target the walk's last pose.
//!
//! The classifier ([`super::classify`]) labels the result independently; the fixed sets
//! keep a scenario only when its labels are its category's ([`super::sets`]).

use super::{Bounds, Category, Feature, Scenario, Walk};
use crate::actions::ActionSet;
use crate::config::{ActionsConfig, RobotConfig, ScenarioConfig};
use crate::geometry::Pose;
use crate::world::{Obstacle, World};
use glam::Vec2;
use parry2d::query::intersection_test;
use parry2d::shape::{Ball, Cuboid, Shape};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f32::consts::PI;

/// Longitudinal growth of each keep-out rectangle, metres.
const LONG_GROWTH: f32 = 0.02;
/// How far a wall may be slid out from where it should stand at most, metres.
const MAX_SLIDE: f32 = 0.6;
/// Distance from the route's end at which the walls stop, metres.
const OPEN_END: f32 = 0.45;
/// Room walls are this far beyond everything else, metres.
const ROOM_MARGIN: f32 = 0.7;

/// The generator's knobs for one category (uniform ranges, metres).
#[derive(Debug, Clone, Copy)]
struct Profile {
    route: (f32, f32),
    c_route: (f32, f32),
    c_start: (f32, f32),
    c_exit: Option<(f32, f32)>,
    sparse: bool,
}

fn profile(category: Category) -> Profile {
    // Exit widths 0.39-0.49 m: the whole narrow range above the mask's margin.
    let narrow = Some((0.02, 0.07));
    let loose = (0.12, 0.3);
    let tight = (0.02, 0.04);
    match category {
        Category::Simple => {
            Profile { route: (1.5, 3.0), c_route: (0.14, 0.35), c_start: loose, c_exit: None, sparse: false }
        }
        Category::N => Profile {
            route: (1.8, 3.2),
            c_route: (0.12, 0.25),
            c_start: loose,
            c_exit: narrow,
            sparse: false,
        },
        Category::NC => Profile {
            route: (1.8, 3.2),
            c_route: (0.12, 0.25),
            c_start: tight,
            c_exit: narrow,
            sparse: false,
        },
        Category::NCS => {
            Profile { route: (1.8, 3.2), c_route: (0.12, 0.25), c_start: tight, c_exit: narrow, sparse: true }
        }
        Category::NCSL => {
            Profile { route: (5.0, 7.0), c_route: (0.11, 0.2), c_start: tight, c_exit: narrow, sparse: true }
        }
    }
}

fn uniform(rng: &mut ChaCha8Rng, (a, b): (f32, f32)) -> f32 {
    rng.random_range(a..=b)
}

/// A walk pose with its arc length from the start.
#[derive(Debug, Clone, Copy)]
struct Station {
    pose: Pose,
    s: f32,
}

/// The random forward walk: action indices, the pose after each, and sub-step stations.
/// With `exit_run`, the straight run after the first turn is that long, and its arc-length
/// range is returned (the narrow exit goes there: on a straight, the walls can close in to
/// exactly the exit width).
fn random_walk(
    rng: &mut ChaCha8Rng,
    actions: &ActionSet,
    length: f32,
    first: f32,
    exit_run: Option<f32>,
) -> Walked {
    let straightest = actions.len() / 4 - 1; // radius index of the last quadruple
    let idx = |radius: usize, left: bool| (2 + 4 * radius + if left { 0 } else { 1 }) as u8;
    let mut seq: Vec<u8> = Vec::new();
    let mut travelled = 0.0;
    let mut heading = 0.0f32; // relative to the start
    let step_len = |a: u8| actions.get(a as usize).map_or(0.0, |a| a.v.abs() * actions.dt());
    let straight = |seq: &mut Vec<u8>, metres: f32, travelled: &mut f32, heading: &mut f32| {
        let mut left = true;
        let mut done = 0.0;
        while done < metres {
            let a = idx(straightest, left);
            seq.push(a);
            let st = step_len(a);
            done += st;
            *travelled += st;
            *heading += actions.get(a as usize).map_or(0.0, |a| a.w * actions.dt());
            left = !left;
        }
    };
    straight(&mut seq, first, &mut travelled, &mut heading);
    let mut run = None;
    while travelled < length || (exit_run.is_some() && run.is_none()) {
        // A turn of r = 0.32, 0.64 or 1.28 m by 25-80 degrees, kept within 100 degrees of
        // the start heading so that the walk never folds back onto itself.
        let radius = straightest.saturating_sub(rng.random_range(2..=4));
        let mut left = rng.random::<bool>();
        // (idx() names an arc of the set: radius <= the straightest.)
        let per = actions.get(idx(radius, true) as usize).map_or(0.5, |a| a.w.abs() * actions.dt());
        let n = ((uniform(rng, (25.0, 80.0)).to_radians() / per).round() as usize).max(1);
        let turn = n as f32 * per;
        if (heading + if left { turn } else { -turn }).abs() > 100f32.to_radians() {
            left = !left;
        }
        for _ in 0..n {
            let a = idx(radius, left);
            seq.push(a);
            travelled += step_len(a);
            heading += if left { per } else { -per };
        }
        match exit_run {
            Some(len) if run.is_none() => {
                let from = travelled;
                straight(&mut seq, len, &mut travelled, &mut heading);
                run = Some((from, travelled));
            }
            _ => straight(&mut seq, uniform(rng, (0.3, 1.0)), &mut travelled, &mut heading),
        }
    }
    // Never cut the walk inside the exit's run.
    let length = length.max(run.map_or(0.0, |r| r.1 + OPEN_END + 0.15));

    // Cut the walk where it first reaches the category's route length.
    let mut driven = 0.0;
    let keep_n = seq.iter().position(|&a| {
        driven += step_len(a);
        driven >= length
    });
    if let Some(n) = keep_n {
        seq.truncate(n + 1);
    }

    let start = Pose::new(0.0, 0.0, rng.random_range(-PI..PI));
    let k = actions.substeps();
    let mut stations = vec![Station { pose: start, s: 0.0 }];
    let mut poses = Vec::with_capacity(seq.len());
    let mut p = start;
    let mut s = 0.0;
    for &a in &seq {
        let Some(action) = actions.get(a as usize) else { continue };
        let ds = action.v.abs() * actions.dt() / k as f32;
        for (j, q) in (1..=k).zip(actions.interval_poses(p, action)) {
            if j % 2 == 0 {
                stations.push(Station { pose: q, s: s + ds * j as f32 });
            }
            p = q;
        }
        s += action.v.abs() * actions.dt();
        poses.push(p);
    }
    Walked { seq, poses, stations, run }
}

/// What [`random_walk`] drove.
struct Walked {
    /// Action indices.
    seq: Vec<u8>,
    /// The pose after each action.
    poses: Vec<Pose>,
    /// Every other sub-step pose, with its arc length.
    stations: Vec<Station>,
    /// Arc-length range of the straight run kept for the exit.
    run: Option<(f32, f32)>,
}

/// A placed wall box, remembered so that gaps in the chain can be closed.
#[derive(Debug, Clone, Copy)]
struct WallBox {
    centre: Vec2,
    he: Vec2,
    angle: f32,
    out: Vec2,
}

/// The free space the walls must keep out of.
struct KeepOut {
    /// Pose, shape and circumradius of each rectangle.
    rects: Vec<(parry2d::math::Pose, Cuboid, f32)>,
}

impl KeepOut {
    fn push(&mut self, pose: Pose, half: Vec2) {
        self.rects.push((pose.to_parry(), Cuboid::new(half), half.length()));
    }

    /// Whether `shape` at `pose` (bounding radius `radius`) intersects the keep-out. Every
    /// rectangle is tested, not only those near in arc length: a walk may pass by itself.
    fn hit(&self, shape: &dyn Shape, pose: &parry2d::math::Pose, radius: f32) -> bool {
        self.rects.iter().any(|(rp, rect, r)| {
            let reach = r + radius;
            rp.translation.distance_squared(pose.translation) <= reach * reach
                && intersection_test(pose, shape, rp, rect).map_or(true, |i| i.intersecting)
        })
    }
}

/// Slides `shape` from `base` outwards along `dir` and returns the smallest offset (up to
/// `MAX_SLIDE`) at which it is clear of the keep-out, found by stepping out and then bisecting
/// the last step. None when it is not clear within `MAX_SLIDE`.
fn slide(keep: &KeepOut, shape: &dyn Shape, base: Vec2, dir: Vec2, angle: f32) -> Option<f32> {
    let at = |off: f32| parry2d::math::Pose::new(base + dir * off, angle);
    let radius = shape.compute_local_bounding_sphere().radius();
    const STEP: f32 = 0.02;
    let mut lo = 0.0f32;
    if !keep.hit(shape, &at(0.0), radius) {
        return Some(0.0);
    }
    loop {
        let hi = lo + STEP;
        if hi > MAX_SLIDE {
            return None;
        }
        if !keep.hit(shape, &at(hi), radius) {
            let (mut a, mut b) = (lo, hi); // a hits, b is clear
            for _ in 0..6 {
                let mid = 0.5 * (a + b);
                if keep.hit(shape, &at(mid), radius) {
                    a = mid;
                } else {
                    b = mid;
                }
            }
            return Some(b);
        }
        lo = hi;
    }
}

/// One generated scenario of `category` from `seed` (before any check of its labels).
pub fn generate(
    category: Category,
    seed: u64,
    robot: &RobotConfig,
    actions_cfg: &ActionsConfig,
    cfg: &ScenarioConfig,
) -> Scenario {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let actions = ActionSet::new(robot, actions_cfg);
    let prof = profile(category);
    let length = uniform(&mut rng, prof.route);
    let half = crate::robot::Footprint::from_config(robot).half_box();
    // The narrow window: long enough that its middle is beyond the reach of the wider
    // keep-out on either side (a footprint length plus growth), plus 0.15-0.4 m of narrow.
    let exit_len = prof.c_exit.map(|_| 2.0 * (half.x + LONG_GROWTH) + 0.2 + uniform(&mut rng, (0.15, 0.4)));
    // The first straight: the way out of the slot; for S it carries the chair legs.
    let first = if prof.sparse { uniform(&mut rng, (0.8, 1.0)) } else { uniform(&mut rng, (0.4, 0.8)) };
    let Walked { seq, poses, stations, run } =
        random_walk(&mut rng, &actions, length, first, exit_len.map(|l| l + 0.2));
    let total = stations.last().map_or(0.0, |s| s.s);

    // Clearance profile c(s).
    let c_route = uniform(&mut rng, prof.c_route);
    let c_start = uniform(&mut rng, prof.c_start);
    let c_back = if category.has(Feature::C) && rng.random::<bool>() {
        c_start
    } else {
        uniform(&mut rng, (0.1, 0.3))
    };
    let start_zone = 0.3;
    let exit = prof.c_exit.zip(exit_len).zip(run).map(|((range, len), (r0, _))| {
        let c = uniform(&mut rng, range);
        (r0 + 0.1, r0 + 0.1 + len, c)
    });
    // Piecewise constant with 0.1 m ramps between the pieces, so that no wall box has to
    // bridge a step.
    const RAMP: f32 = 0.1;
    let blend = |x: f32, a: f32, b: f32| a + (b - a) * x.clamp(0.0, 1.0);
    let clearance = |s: f32| {
        let base = blend((s - start_zone) / RAMP, c_start, c_route);
        match exit {
            Some((a, b, c)) if s > a - RAMP && s < b + RAMP => {
                let inside = ((s - (a - RAMP)) / RAMP).min(((b + RAMP) - s) / RAMP).clamp(0.0, 1.0);
                blend(inside, base, c)
            }
            _ => base,
        }
    };

    let start = stations[0].pose;
    let mut keep = KeepOut { rects: Vec::with_capacity(stations.len() + 1) };
    for st in &stations {
        let c = clearance(st.s);
        keep.push(st.pose, half + Vec2::new(LONG_GROWTH, c));
    }
    // Behind the start: free for c_back, and c_start to the sides.
    let behind = start.compose(&Pose::new(-0.5 * c_back, 0.0, 0.0));
    keep.push(behind, Vec2::new(half.x + 0.5 * c_back, half.y + c_start));

    let mut obstacles: Vec<Obstacle> = Vec::new();
    let pose_at = |s: f32| -> Pose {
        if s <= 0.0 {
            return start.compose(&Pose::new(s, 0.0, 0.0));
        }
        let i = stations.partition_point(|st| st.s < s).min(stations.len() - 1);
        stations[i].pose
    };

    // The back wall.
    let mut back = None;
    {
        let he = Vec2::new(uniform(&mut rng, (0.08, 0.2)), half.y + c_start + uniform(&mut rng, (0.08, 0.2)));
        let shape = Cuboid::new(he);
        let dir = -start.heading();
        if let Some(off) = slide(&keep, &shape, start.position() + dir * he.x, dir, start.theta) {
            let c = start.position() + dir * (he.x + off);
            obstacles.push(Obstacle::rect(c, he, start.theta));
            back = Some(WallBox { centre: c, he, angle: start.theta, out: dir });
        }
    }

    // Chair legs on one side near the start, for S.
    // The wall of that side stops at the stretch's ends, which sit a short gap (closed to
    // the robot) from the first and last leg.
    let mut legs = prof.sparse.then(|| {
        // On the outer side of the first turn, where nothing stands behind them: through a
        // gap the lidar sees the room.
        let turn = crate::geometry::wrap_angle(pose_at(first + 0.4).theta - pose_at(first - 0.05).theta);
        let side = if turn > 0.0 { -1.0 } else { 1.0 };
        let s0 = uniform(&mut rng, (-0.1, 0.1));
        (side, s0, (s0 + uniform(&mut rng, (0.6, 1.0))).min(first - 0.1))
    });
    if let Some((side, s0, s1)) = legs.as_mut() {
        // At least three legs (two false gaps), about 0.2 m apart.
        let from = *s0 + 0.08;
        let span = (*s1 - from).max(0.34);
        let n = ((span / 0.2).floor() as usize + 1).clamp(3, 7);
        let spacing = span / (n - 1) as f32;
        let mut last = *s0;
        for i in 0..n {
            let s = from + spacing * i as f32;
            let r = uniform(&mut rng, (0.015, 0.025));
            let p = pose_at(s);
            let normal = Vec2::new(-p.theta.sin(), p.theta.cos()) * *side;
            if let Some(off) = slide(&keep, &Ball::new(r), p.position(), normal, 0.0) {
                obstacles.push(Obstacle::disc(p.position() + normal * off, r));
                last = s + r;
            }
        }
        *s1 = last + 0.08;
    }

    // Walls along both sides: a chain of boxes whose inner faces join the boundary points
    // p(s) + n(s) (w/2 + c(s)) at successive stations, each a little longer than its chord,
    // so that the wall has no gap; each is slid outwards where the chord cuts the keep-out.
    for side in [1.0f32, -1.0] {
        let boundary = |s: f32| {
            let p = pose_at(s);
            let n = Vec2::new(-p.theta.sin(), p.theta.cos()) * side;
            (p.position() + n * (half.y + clearance(s.max(0.0))), n)
        };
        let mut s = -(half.x + c_back);
        let (mut qa, _) = boundary(s);
        let mut chain: Vec<Option<WallBox>> = vec![back];
        while s < total - OPEN_END {
            let fine = s < start_zone + 0.2 || exit.is_some_and(|(a, b, _)| s >= a - 0.3 && s <= b + 0.3);
            let step = if fine { uniform(&mut rng, (0.08, 0.14)) } else { uniform(&mut rng, (0.15, 0.32)) };
            let mut next = (s + step).min(total - OPEN_END);
            if let Some((ls, a, b)) = legs
                && ls == side
            {
                if s < a && next > a {
                    next = a; // the wall ends where the legs begin
                } else if s >= a && s < b {
                    // The legs' stretch: no wall; the next box starts at its end.
                    s = b;
                    qa = boundary(b).0;
                    chain.push(None);
                    continue;
                }
            }
            let (qb, n) = boundary(next);
            let chord = qb - qa;
            let len = chord.length();
            if len > 1e-3 {
                let dir = chord / len;
                // Slide sideways from the route (the chord's own normal can point along the
                // route where the clearance steps).
                let out = n;
                let he = Vec2::new(0.5 * len + 0.06, uniform(&mut rng, (0.05, 0.12)));
                let angle = dir.y.atan2(dir.x);
                let shape = Cuboid::new(he);
                let base = 0.5 * (qa + qb) + out * he.y;
                if let Some(off) = slide(&keep, &shape, base, out, angle) {
                    obstacles.push(Obstacle::rect(base + out * off, he, angle));
                    chain.push(Some(WallBox { centre: base + out * off, he, angle, out }));
                } else {
                    chain.push(None);
                }
            }
            qa = qb;
            s = next;
            if next >= total - OPEN_END {
                break;
            }
        }
        // Where two neighbours of the chain do not touch (the outer side of a turn, a step
        // of the clearance), a connector from one centre to the other closes the wall.
        for pair in chain.windows(2) {
            let (Some(a), Some(b)) = (&pair[0], &pair[1]) else { continue };
            let touching = intersection_test(
                &parry2d::math::Pose::new(a.centre, a.angle),
                &Cuboid::new(a.he),
                &parry2d::math::Pose::new(b.centre, b.angle),
                &Cuboid::new(b.he),
            )
            .is_ok_and(|i| i.intersecting);
            let d = b.centre - a.centre;
            if touching || d.length() < 1e-3 {
                continue;
            }
            let he = Vec2::new(0.5 * d.length(), 0.5 * a.he.y.min(b.he.y));
            let angle = d.y.atan2(d.x);
            let out = (a.out + b.out).normalize_or(b.out);
            let base = 0.5 * (a.centre + b.centre);
            let shape = Cuboid::new(he);
            if let Some(off) = slide(&keep, &shape, base, out, angle) {
                obstacles.push(Obstacle::rect(base + out * off, he, angle));
            }
        }
    }

    // Start (mirrored half the time: the robot must reverse out) and target.
    let mirrored = rng.random::<bool>();
    let (walk_actions, walk_poses, start_pose) = if mirrored {
        let flip = |a: u8| if a >= 2 { 2 + 4 * ((a - 2) / 4) + ((a - 2) % 4 + 2) % 4 } else { a };
        let flipped: Vec<Pose> =
            poses.iter().map(|p| Pose::new(p.x, p.y, crate::geometry::wrap_angle(p.theta + PI))).collect();
        let s = Pose::new(start.x, start.y, crate::geometry::wrap_angle(start.theta + PI));
        (seq.iter().map(|&a| flip(a)).collect::<Vec<u8>>(), flipped, s)
    } else {
        (seq.clone(), poses.clone(), start)
    };
    #[expect(clippy::expect_used, reason = "the walk starts with its first pose")]
    let target = *walk_poses.last().expect("the walk has at least one action");

    // The room.
    let mut lo = Vec2::splat(f32::INFINITY);
    let mut hi = Vec2::splat(f32::NEG_INFINITY);
    let r = half.length();
    for st in &stations {
        lo = lo.min(st.pose.position() - Vec2::splat(r));
        hi = hi.max(st.pose.position() + Vec2::splat(r));
    }
    #[expect(clippy::expect_used, reason = "the generator builds valid obstacles only")]
    let world_so_far = World::new(obstacles.clone()).expect("generated obstacles are valid");
    let (mut lo, mut hi) = crate::clutter::grow_to_obstacles(&world_so_far, lo, hi);
    lo -= Vec2::splat(ROOM_MARGIN);
    hi += Vec2::splat(ROOM_MARGIN);
    obstacles.extend(crate::clutter::walls_around(lo, hi));

    // The bounds take in the room walls (0.1 m thick).
    lo -= Vec2::splat(0.1);
    hi += Vec2::splat(0.1);
    #[expect(clippy::expect_used, reason = "the generator builds valid obstacles only")]
    let world = World::new(obstacles.clone()).expect("generated obstacles are valid");
    let (labels, measures) = super::classify::classify(&world, (lo, hi), &start_pose, &target, robot, cfg);
    Scenario {
        format: super::FORMAT.into(),
        version: super::VERSION,
        name: format!("{}-{seed:016x}", category.as_str()),
        seed,
        category: Some(category),
        family: None,
        labels,
        measures,
        bounds: Bounds { min: lo.into(), max: hi.into() },
        start: start_pose,
        target,
        walk: Walk { actions: walk_actions, poses: walk_poses.iter().map(|p| [p.x, p.y, p.theta]).collect() },
        obstacles,
    }
}
