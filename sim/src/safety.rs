//! Commands that are safe for a real base to hold (docs/SERVING.md, "Safe to hold").
//!
//! A real base holds each velocity command until the next one, starts it late (the control
//! latency, the previous command running meanwhile) and ramps to it at its acceleration
//! limits; stopping takes time too. The precomputed [`crate::mask::MaskTable`] assumes the
//! ideal robot (each speed reached at once, a dead stop), so on such a base a command can
//! end inside what the scan shows even though its mask said it was clear.
//!
//! [`SafeCommands::sweep`] checks what the base will actually do. For each action `a` and
//! fraction `k / K` it drives, with [`crate::base`]'s integrator, from the robot's current
//! velocity:
//!
//! 1. the previous command for `latency` seconds (already sent, it cannot be taken back);
//! 2. the command `a · k / K` for one control interval (the next command comes after it);
//! 3. a zero command until the base is at rest, braking at `[robot] max_decel`,
//!
//! at `[robot] max_accel` / `max_decel` and with each of them unlimited (the four corners
//! of [`Limits::corners`]), and requires every pose of all four (every 50 ms at the
//! defaults) to keep the footprint, grown by `[mask] margin`, clear of every scan point. The largest such `k` is the action's mask value and
//! `a · k / K` its command.
//!
//! Why this holds on the base: the stop of step 3 is part of every command's check, so the
//! next decision always has a safe choice — the zero command, whose motion is that stop —
//! even when the next scan masks every action. By induction the base never leaves the space
//! the scans showed clear, for a base at the configured limits or at an unlimited corner;
//! one in between (accelerating at least `max_accel`, braking at least `max_decel`) drives
//! between them, which the margin covers (measured: docs/SERVING.md). What it does not cover, like the
//! table: obstacles thinner than the beam spacing, and what the scan cannot see.

use crate::actions::{Action, ActionSet};
use crate::base::{BaseState, Limits};
use crate::episode::EnvSpec;
use crate::geometry::Pose;
use crate::lidar::Scan;
use crate::mask::ActionMask;
use glam::Vec2;

/// The state a command is made safe from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Motion {
    /// The base's velocity at the scan (odometry's twist; the previous command when there
    /// is none).
    pub velocity: Action,
    /// The command the base is holding now, which runs for `latency` more seconds.
    pub previous: Action,
    /// Seconds from the scan until a new command takes effect.
    pub latency: f32,
}

impl Motion {
    /// At rest, nothing running, no latency.
    pub fn rest() -> Self {
        let zero = Action { w: 0.0, v: 0.0 };
        Self { velocity: zero, previous: zero, latency: 0.0 }
    }

    /// Non-finite or negative values read as 0: unknown input never makes a command
    /// less safe than the ideal base's.
    fn sanitised(&self) -> Self {
        let f = |x: f32| if x.is_finite() { x } else { 0.0 };
        let a = |a: Action| Action { w: f(a.w), v: f(a.v) };
        Self { velocity: a(self.velocity), previous: a(self.previous), latency: f(self.latency).max(0.0) }
    }
}

/// For every action, how much of it a held base may run, and the command that says so.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SafeCommands {
    /// `max_step[a] / K`: the fraction of action `a` that is safe; what the policy sees.
    pub mask: ActionMask,
    /// The command for each action: zero where the mask is 0.
    pub commands: Vec<Action>,
}

/// Integration steps between two checked poses (at [`crate::base::STEPS_PER_SECOND`], one
/// checked pose per 50 ms: the spacing of the table's K = 10 sub-steps of 0.5 s).
const CHECK_STRIDE: usize = 2;

impl SafeCommands {
    /// Whether the robot of `env` is stuck on these safe commands: nothing is safe, the
    /// base is at rest, `previous` (the command it holds) is zero, and every scan standing
    /// still gives is fused. Moving, the zero command brakes along a stop every earlier
    /// command was checked with; still, with fewer scans fused, it looks again. The one
    /// rule of `escape eval --base hold|accel` and of training on a ramping base.
    pub fn stuck(&self, env: &crate::episode::Env, previous: Action) -> bool {
        let zero = Action { w: 0.0, v: 0.0 };
        let config = &env.spec().config;
        let fused = env.fused_scans() >= config.mask.fuse || !crate::sensing::Fusion::applies(config);
        self.mask.all_invalid() && env.velocity() == zero && previous == zero && fused
    }

    /// The fraction of action `a` that is safe.
    pub fn fraction(&self, a: usize) -> f32 {
        if a < self.mask.max_step.len() { self.mask.fraction(a) } else { 0.0 }
    }

    /// The command for action `a` (zero outside the set) and its safe fraction.
    pub fn command(&self, a: usize) -> (Action, f32) {
        (self.commands.get(a).copied().unwrap_or(Action { w: 0.0, v: 0.0 }), self.fraction(a))
    }

    /// The safe commands from `scan` for a base in `motion`: swept along the base's ramp
    /// when `[mask] dynamic` (the default), else the ideal base's table with the latency
    /// margin ([`ActionSet::latency_margin`], [`ActionSet::hold_command`]).
    pub fn of(spec: &EnvSpec, scan: &Scan, motion: &Motion) -> Self {
        if spec.config.mask.dynamic {
            return Self::sweep(spec, scan, motion);
        }
        // The ideal base: each action's fraction from the table, with the room the previous
        // command covers in the latency as more margin (one margin mask for all actions),
        // the command slowed to end at its last safe sub-step when held for the interval
        // plus the latency ([`ActionSet::hold_command`]).
        let m = motion.sanitised();
        let mask = spec.mask_table.mask(scan);
        let extra = ActionSet::latency_margin(&spec.config.robot, m.previous, m.latency);
        let margined = if mask.all_invalid() {
            ActionMask { max_step: vec![0; mask.max_step.len()], substeps: mask.substeps }
        } else if extra > 0.0 {
            spec.mask_table.mask_with_margin(scan, extra)
        } else {
            mask
        };
        let commands = spec
            .actions
            .actions()
            .iter()
            .enumerate()
            .map(|(a, &action)| spec.actions.hold_command(action, margined.fraction(a), m.latency))
            .collect();
        Self { mask: margined, commands }
    }

    /// The swept check of the module's documentation.
    pub fn sweep(spec: &EnvSpec, scan: &Scan, motion: &Motion) -> Self {
        let m = motion.sanitised();
        let k_max = spec.actions.substeps();
        let limits = Limits::from_config(&spec.config.robot);
        let sweeper = Sweeper::new(spec, scan, &m, &limits);
        let variants = limits.swept();
        // The latency part is the same for every action.
        let mut after_latency = [BaseState::at_rest(Pose::default()); crate::base::SWEPT_BASES];
        let mut poses = Vec::with_capacity(64);
        let mut latency_clear = true;
        for (state, l) in after_latency.iter_mut().zip(&variants) {
            state.velocity = m.velocity;
            poses.clear();
            poses.push(state.pose);
            drive_checked(state, l, m.previous, m.latency, &mut poses);
            latency_clear &= sweeper.clear(&poses);
        }
        let mut max_step = vec![0u8; spec.actions.len()];
        let mut commands = vec![Action { w: 0.0, v: 0.0 }; spec.actions.len()];
        if latency_clear {
            let dt = spec.actions.dt();
            for (a, action) in spec.actions.actions().iter().enumerate() {
                let scaled = |k: usize| {
                    let s = k as f32 / k_max as f32;
                    Action { w: action.w * s, v: action.v * s }
                };
                let mut clears = |k: usize| {
                    let cmd = scaled(k);
                    variants.iter().zip(&after_latency).all(|(l, start)| {
                        let mut s = *start;
                        poses.clear();
                        drive_checked(&mut s, l, cmd, dt, &mut poses);
                        let stop = l.stopping_time(s.velocity);
                        drive_checked(&mut s, l, Action { w: 0.0, v: 0.0 }, stop, &mut poses);
                        sweeper.clear(&poses)
                    })
                };
                // Slower is (nearly always) safer: full speed first, then the slowest, then
                // bisect; whatever k is chosen was itself checked.
                let k = if clears(k_max) {
                    k_max
                } else if !clears(1) {
                    0
                } else {
                    let (mut lo, mut hi) = (1, k_max);
                    while hi - lo > 1 {
                        let mid = (lo + hi) / 2;
                        if clears(mid) { lo = mid } else { hi = mid }
                    }
                    lo
                };
                max_step[a] = k as u8;
                if k > 0 {
                    commands[a] = scaled(k);
                }
            }
        }
        Self { mask: ActionMask { max_step, substeps: k_max as u8 }, commands }
    }
}

/// Drives `command` for `duration`, appending every [`CHECK_STRIDE`]-th pose and the last.
fn drive_checked(
    state: &mut BaseState,
    limits: &Limits,
    command: Action,
    duration: f32,
    poses: &mut Vec<Pose>,
) {
    if duration.is_nan() || duration <= 0.0 {
        return;
    }
    let n = (duration * crate::base::STEPS_PER_SECOND).ceil().max(1.0) as usize;
    let mut i = 0;
    state.drive_steps(limits, command, duration, n, &mut |s| {
        i += 1;
        if i % CHECK_STRIDE == 0 || i == n {
            poses.push(s.pose);
        }
    });
}

/// The scan's points near the robot, and the footprint test against them.
struct Sweeper<'a> {
    points: Vec<Vec2>,
    /// The footprint, grown by `margin` where it is tested.
    body: &'a crate::robot::Footprint,
    margin: f32,
    radius2: f32,
}

impl<'a> Sweeper<'a> {
    fn new(spec: &'a EnvSpec, scan: &Scan, motion: &Motion, limits: &Limits) -> Self {
        let margin = spec.config.mask.margin;
        let body = &spec.footprint;
        // The grown footprint's farthest point: its corners grow by the margin on each axis.
        let radius = body.circumscribed_radius() + margin * std::f32::consts::SQRT_2;
        let r = &spec.config.robot;
        // How far any checked pose can get from the scan's origin: the latency, one interval
        // and the stop at the fastest of the current speed and v_max.
        let v = motion.velocity.v.abs().max(motion.previous.v.abs()).max(r.v_max);
        let travel = v * (motion.latency + spec.actions.dt()) + v * v / (2.0 * limits.decel_v);
        let reach = radius + travel + 0.01;
        let max = spec.config.lidar.range_max;
        let points = scan
            .ranges
            .iter()
            .enumerate()
            .filter(|&(j, &d)| !(d >= max || d > reach) && j < spec.lidar.beams())
            // A NaN reads as 0: a point at the lidar, inside the footprint, which masks
            // everything (the readers of [`crate::laserscan`] never pass one).
            .map(|(j, &d)| spec.lidar.beam_direction(j) * d.max(0.0))
            .collect();
        Self { points, body, margin, radius2: radius * radius }
    }

    /// Whether the footprint at every pose keeps clear of every point.
    fn clear(&self, poses: &[Pose]) -> bool {
        if self.points.is_empty() {
            return true;
        }
        poses.iter().all(|p| {
            let (s, c) = p.theta.sin_cos();
            let o = p.position();
            self.points.iter().all(|q| {
                let d = *q - o;
                if d.length_squared() > self.radius2 {
                    return true;
                }
                let x = c * d.x + s * d.y;
                let y = -s * d.x + c * d.y;
                !self.body.contains(Vec2::new(x, y), self.margin)
            })
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;
    use crate::world::{Obstacle, World};

    fn spec() -> std::sync::Arc<EnvSpec> {
        EnvSpec::new(SimConfig::default()).unwrap()
    }

    fn wall_ahead(spec: &EnvSpec, at: f32) -> Scan {
        let world =
            World::new(vec![Obstacle::rect(Vec2::new(at + 0.05, 0.0), Vec2::new(0.05, 3.0), 0.0)]).unwrap();
        let mut scan = Scan::default();
        spec.lidar.scan_exact(&world, &Pose::default(), &mut scan);
        scan
    }

    #[test]
    fn in_open_space_every_action_runs_in_full() {
        let spec = spec();
        let open = Scan { ranges: vec![8.0; 500] };
        let s = SafeCommands::sweep(&spec, &open, &Motion::rest());
        assert!(s.mask.max_step.iter().all(|&k| k == 10));
        for a in 0..spec.actions.len() {
            assert_eq!(s.command(a).0, spec.actions.get(a).unwrap());
        }
    }

    #[test]
    fn at_rest_the_sweep_is_close_to_the_table_and_never_more_permissive_by_much() {
        let spec = spec();
        let scan = wall_ahead(&spec, 0.30);
        let table = spec.mask_table.mask(&scan);
        let s = SafeCommands::sweep(&spec, &scan, &Motion::rest());
        let fwd = 2 + 4 * 9;
        assert!(s.mask.max_step[fwd] > 0, "{:?}", s.mask.max_step);
        for a in 0..spec.actions.len() {
            let (t, d) = (table.max_step[a] as i32, s.mask.max_step[a] as i32);
            assert!((t - d).abs() <= 2, "action {a}: table {t}, sweep {d}");
        }
    }

    #[test]
    fn moving_fast_at_a_wall_masks_more_than_at_rest_and_the_stop_is_inside_the_check() {
        let spec = spec();
        let scan = wall_ahead(&spec, 0.40);
        let fwd = 2 + 4 * 9;
        let at_rest = SafeCommands::sweep(&spec, &scan, &Motion::rest());
        let full = spec.actions.get(fwd).unwrap();
        let moving = Motion { velocity: full, previous: full, latency: 0.1 };
        let s = SafeCommands::sweep(&spec, &scan, &moving);
        assert!(s.mask.max_step[fwd] < at_rest.mask.max_step[fwd], "{:?}", s.mask.max_step);
        // Whatever is allowed, driven on the base with its stop, stays clear of the wall.
        let limits = Limits::from_config(&spec.config.robot);
        let wall_x = 0.40 - spec.config.mask.margin;
        for a in 0..spec.actions.len() {
            let (cmd, f) = s.command(a);
            if f <= 0.0 {
                continue;
            }
            let mut st = BaseState { pose: Pose::default(), velocity: full };
            let mut worst = f32::MIN;
            let mut track = |b: &BaseState| {
                for c in spec.footprint.corners(&b.pose) {
                    worst = worst.max(c.x);
                }
            };
            st.drive(&limits, full, 0.1, &mut track);
            st.drive(&limits, cmd, spec.actions.dt(), &mut track);
            let t = limits.stopping_time(st.velocity);
            st.drive(&limits, Action { w: 0.0, v: 0.0 }, t, &mut track);
            assert!(worst < wall_x + 1e-3, "action {a} f {f}: a corner reaches x = {worst}");
        }
    }

    /// Chair legs around the robot, random states: every command the sweep allows, driven
    /// on bases from the configured limits to 8x them (and TurtleBot3's), with the stop
    /// after it, never touches a leg — the guarantee, checked against the world itself
    /// (parry), not against the scan points the sweep uses.
    #[test]
    fn allowed_commands_stay_clear_on_every_base_at_least_as_quick_as_configured() {
        allowed_commands_stay_clear(spec());
    }

    /// The same guarantee for a round robot (Nav2's robot_radius) and a D-shaped polygon
    /// (Nav2's footprint) whose rotation centre is behind its middle.
    #[test]
    fn the_guarantee_holds_for_round_and_polygon_footprints() {
        let mut round = SimConfig::default();
        round.robot.robot_radius = Some(0.17);
        allowed_commands_stay_clear(EnvSpec::new(round).unwrap());
        let mut d_shape = SimConfig::default();
        let mut points = vec![[-0.12, -0.17], [0.05, -0.17]];
        for i in 1..8 {
            let a = -std::f32::consts::FRAC_PI_2 + std::f32::consts::PI * i as f32 / 8.0;
            points.push([0.05 + 0.17 * a.cos(), 0.17 * a.sin()]);
        }
        points.push([0.05, 0.17]);
        points.push([-0.12, 0.17]);
        d_shape.robot.footprint = Some(points);
        let spec = EnvSpec::new(d_shape).unwrap();
        assert_eq!(spec.footprint.kind(), "polygon");
        allowed_commands_stay_clear(spec);
    }

    fn allowed_commands_stay_clear(spec: std::sync::Arc<EnvSpec>) {
        use rand::{Rng, SeedableRng};
        let cfg = Limits::from_config(&spec.config.robot);
        let bases = [
            cfg,
            Limits { accel_v: 2.5, accel_w: 3.2, decel_v: 2.5, decel_w: 3.2 },
            Limits { accel_v: 1.3, accel_w: 2.6, decel_v: 1.3, decel_w: 2.6 },
            Limits { accel_v: 8.0, accel_w: 16.0, decel_v: 8.0, decel_w: 16.0 },
        ];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (mut allowed, mut checked_worlds) = (0usize, 0usize);
        while checked_worlds < 60 {
            // Legs 2 cm across, 0.2 to 0.5 m from the centre.
            let legs: Vec<Obstacle> = (0..6)
                .map(|_| {
                    let a: f32 = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
                    let d: f32 = rng.random_range(0.2..0.5);
                    Obstacle::disc(Vec2::new(d * a.cos(), d * a.sin()), 0.01)
                })
                .collect();
            let world = World::new(legs).unwrap();
            if world.collides(&spec.footprint, &Pose::default()) {
                continue;
            }
            checked_worlds += 1;
            let mut scan = Scan::default();
            spec.lidar.scan_exact(&world, &Pose::default(), &mut scan);
            let prev = spec.actions.get(rng.random_range(0..spec.actions.len())).unwrap();
            let s: f32 = rng.random_range(0.0..1.0);
            let motion =
                Motion { velocity: Action { w: prev.w * s, v: prev.v * s }, previous: prev, latency: 0.1 };
            let safe = SafeCommands::sweep(&spec, &scan, &motion);
            for a in 0..spec.actions.len() {
                let (cmd, f) = safe.command(a);
                if f <= 0.0 {
                    continue;
                }
                allowed += 1;
                for base in &bases {
                    let mut st = BaseState { pose: Pose::default(), velocity: motion.velocity };
                    let mut hit = false;
                    let mut check = |b: &BaseState| hit |= world.collides(&spec.footprint, &b.pose);
                    st.drive(base, prev, 0.1, &mut check);
                    st.drive(base, cmd, spec.actions.dt(), &mut check);
                    let t = base.stopping_time(st.velocity);
                    st.drive(base, Action { w: 0.0, v: 0.0 }, t, &mut check);
                    assert!(!hit, "world {checked_worlds}, action {a} at {f}, base {base:?}: a collision");
                }
            }
        }
        assert!(allowed > 500, "too few commands were allowed to test anything: {allowed}");
    }

    #[test]
    fn the_ideal_table_path_is_kept_when_dynamic_is_off() {
        let mut c = SimConfig::default();
        c.mask.dynamic = false;
        let spec = EnvSpec::new(c).unwrap();
        let scan = wall_ahead(&spec, 0.30);
        let s = SafeCommands::of(&spec, &scan, &Motion::rest());
        assert_eq!(s.mask, spec.mask_table.mask(&scan));
    }
}
