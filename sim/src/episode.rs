//! Episodes: reset in a world with a start and a target, step with an action index, get the
//! observation, the reward by part and how the episode ended, in Gymnasium's terms
//! (`terminated` for success / collision / stuck, `truncated` for the time limit).

use crate::actions::{Action, ActionSet};
use crate::config::{ConfigError, SimConfig};
use crate::geometry::Pose;
use crate::lidar::{Lidar, Scan};
use crate::mask::{ActionMask, MaskTable};
use crate::observation::Observation;
use crate::reward::{Outcome, RewardParts, RewardTracker};
use crate::robot::Footprint;
use crate::world::World;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::sync::Arc;

/// Everything derived once from a [`SimConfig`]: footprint, actions, lidar and the
/// precomputed mask table. Share one between many environments.
#[derive(Debug)]
pub struct EnvSpec {
    pub config: SimConfig,
    pub footprint: Footprint,
    pub actions: ActionSet,
    pub lidar: Lidar,
    pub mask_table: MaskTable,
}

impl EnvSpec {
    /// Validates the config and precomputes the mask table (about a millisecond).
    pub fn new(config: SimConfig) -> Result<Arc<Self>, ConfigError> {
        config.validate()?;
        let footprint = Footprint::from_config(&config.robot);
        let actions = ActionSet::new(&config.robot, &config.actions);
        let lidar = Lidar::new(&config.lidar);
        let mask_table = MaskTable::new(&footprint, &actions, &lidar, config.mask.margin);
        Ok(Arc::new(Self { config, footprint, actions, lidar, mask_table }))
    }

    /// Length of a flattened observation: beams + 5 + actions.
    pub fn observation_len(&self) -> usize {
        self.lidar.beams() + crate::observation::TARGET_LEN + self.actions.len()
    }
}

/// What a caller did wrong; the environment itself never panics on input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    #[error("action index {index} is out of range (the action set has {count})")]
    InvalidAction { index: usize, count: usize },
    #[error("the episode has ended ({0:?}); call reset first")]
    EpisodeOver(Outcome),
    #[error("no episode is running; call reset first")]
    NotReset,
    #[error("the {which} pose is not finite: {pose:?}")]
    NonFinitePose { which: &'static str, pose: Pose },
    #[error("the start pose {0:?} collides with an obstacle")]
    StartInCollision(Pose),
    #[error("the command (angular {w}, linear {v}) is not finite")]
    NonFiniteCommand { w: f32, v: f32 },
}

/// The result of one step.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub observation: Observation,
    pub reward: RewardParts,
    /// How the episode ended, if it did.
    pub outcome: Option<Outcome>,
    /// The task ended (success, collision, stuck): no bootstrapping beyond.
    pub terminated: bool,
    /// The time limit cut the episode: bootstrap from the next observation.
    pub truncated: bool,
    /// Sub-steps actually driven (the mask may stop the action early).
    pub substeps: u8,
}

/// One simulated robot in one world.
pub struct Env {
    spec: Arc<EnvSpec>,
    rng: ChaCha8Rng,
    world: Option<Arc<World>>,
    pose: Pose,
    target: Pose,
    steps: u32,
    tracker: RewardTracker,
    /// The scan as the lidar reports it (noise, dropouts in the profile's convention).
    scan: Scan,
    /// What the network and the mask take from it ([`crate::sensing`]).
    perceived: crate::sensing::Perceived,
    scratch: Vec<f32>,
    /// The scans taken while standing still, averaged (`[mask] fuse`), and where the last
    /// scan was taken.
    fusion: crate::sensing::Fusion,
    fused: Scan,
    sensed_at: Option<Pose>,
    mask: ActionMask,
    ended: Option<Outcome>,
    /// The base's actual velocity (odometry's twist): the command on the ideal bases, the
    /// ramp's on `step_accel`'s.
    velocity: Action,
    /// Where the robot was during the last interval: (seconds from its start, pose), from
    /// its start pose to where it stopped (the scan is taken at the interval's end). A
    /// rotating lidar's beams are measured along it ([`Lidar::scan_along`]).
    trail: Vec<(f32, Pose)>,
    /// The command the base was ramping towards at the end of the last interval.
    commanded: Action,
}

/// Where the robot on `trail` was at time `t` (linear between its samples; before the first
/// at the first, after the last at the last, where it stopped).
fn pose_on(trail: &[(f32, Pose)], t: f32) -> Pose {
    let Some(&(t0, p0)) = trail.first() else { return Pose::default() };
    if t <= t0 {
        return p0;
    }
    for w in trail.windows(2) {
        let ((ta, a), (tb, b)) = (w[0], w[1]);
        if t <= tb {
            return a.lerp(&b, if tb > ta { (t - ta) / (tb - ta) } else { 1.0 });
        }
    }
    trail[trail.len() - 1].1
}

impl Env {
    /// A new environment; `seed` drives sensor and target noise.
    pub fn new(spec: Arc<EnvSpec>, seed: u64) -> Self {
        Self {
            spec,
            rng: ChaCha8Rng::seed_from_u64(seed),
            world: None,
            pose: Pose::default(),
            target: Pose::default(),
            steps: 0,
            tracker: RewardTracker::new(0.0, 0.0),
            scan: Scan::default(),
            perceived: crate::sensing::Perceived::default(),
            scratch: Vec::new(),
            fusion: crate::sensing::Fusion::default(),
            fused: Scan::default(),
            sensed_at: None,
            mask: ActionMask::default(),
            ended: None,
            velocity: Action { w: 0.0, v: 0.0 },
            trail: Vec::new(),
            commanded: Action { w: 0.0, v: 0.0 },
        }
    }

    pub fn spec(&self) -> &Arc<EnvSpec> {
        &self.spec
    }

    /// Moves this environment onto another simulator of the same robot and action set
    /// (domain randomisation, [`crate::randomise`]: another lidar model, mount or field of
    /// view) for the episodes from the next [`Self::reset`] on; the noise stream goes on.
    pub fn set_spec(&mut self, spec: Arc<EnvSpec>) {
        self.spec = spec;
        self.fusion = crate::sensing::Fusion::default();
        self.fused = Scan::default();
        self.world = None;
    }

    /// Starts an episode at `start`, to reach `target`.
    pub fn reset(&mut self, world: Arc<World>, start: Pose, target: Pose) -> Result<Observation, SimError> {
        if !start.is_finite() {
            return Err(SimError::NonFinitePose { which: "start", pose: start });
        }
        if !target.is_finite() {
            return Err(SimError::NonFinitePose { which: "target", pose: target });
        }
        if world.collides(&self.spec.footprint, &start) {
            return Err(SimError::StartInCollision(start));
        }
        self.world = Some(world);
        self.pose = start;
        self.target = target;
        self.steps = 0;
        self.ended = None;
        self.velocity = Action { w: 0.0, v: 0.0 };
        self.sensed_at = None;
        self.trail.clear();
        self.trail.push((0.0, start));
        self.commanded = Action { w: 0.0, v: 0.0 };
        let d = start.position().distance(target.position());
        self.tracker = RewardTracker::new(d, self.spec.footprint.iou(&start, &target));
        self.sense();
        Ok(self.observation())
    }

    /// Drives action `index` for one control interval (or the part of it the mask allows,
    /// when `mask.enforce` is on).
    pub fn step(&mut self, index: usize) -> Result<Step, SimError> {
        if let Some(o) = self.ended {
            return Err(SimError::EpisodeOver(o));
        }
        let world = self.world.clone().ok_or(SimError::NotReset)?;
        let spec = Arc::clone(&self.spec);
        let action =
            spec.actions.get(index).ok_or(SimError::InvalidAction { index, count: spec.actions.len() })?;

        let enforce = spec.config.mask.enforce;
        let k = spec.actions.substeps();
        let mut poses = Vec::with_capacity(k);
        if !(enforce && self.mask.all_invalid()) {
            let allowed = if enforce { self.mask.max_step[index] as usize } else { k };
            let from = self.pose;
            poses.extend((1..=allowed).map(|k| spec.actions.substep_pose(&from, action, k)));
        }
        let dt = spec.actions.dt();
        let times: Vec<f32> = (1..=poses.len()).map(|i| dt * i as f32 / k as f32).collect();
        // An action run in full leaves the robot at its velocity; one stopped at its last
        // safe sub-step (or not run) leaves it at rest, as the odometry of `escape ros2 sim`
        // reports it.
        self.velocity =
            if poses.len() < spec.actions.substeps() { Action { w: 0.0, v: 0.0 } } else { action };
        self.commanded = self.velocity;
        // Stuck is the masked robot's dead end: no action may move it. Without the mask the
        // robot can always drive (and answers for its collisions), so it is never stuck.
        Ok(self.drive(&world, &poses, &times, enforce))
    }

    /// The world of a running episode that may take the commands `cmd` and `prev`: the
    /// checks [`Self::step_command`] and [`Self::step_accel`] share.
    fn world_for_command(&self, cmd: Action, prev: Action) -> Result<Arc<World>, SimError> {
        if let Some(o) = self.ended {
            return Err(SimError::EpisodeOver(o));
        }
        let world = self.world.clone().ok_or(SimError::NotReset)?;
        if !(cmd.w.is_finite() && cmd.v.is_finite() && prev.w.is_finite() && prev.v.is_finite()) {
            return Err(SimError::NonFiniteCommand { w: cmd.w, v: cmd.v });
        }
        Ok(world)
    }

    /// Drives a velocity command as a real base does (`--base hold`): the base holds each
    /// command until the next one arrives, and a command computed from this interval's scan
    /// arrives `latency` seconds into it, so the robot runs `prev` for `latency` seconds and
    /// then `cmd` for the rest of the interval; nothing enforces the mask. Collision is
    /// checked at the interval's K sub-steps and at the switch. With `mask.enforce` on (the
    /// masked methods) and `mask.dynamic` off the episode ends as stuck when the table's
    /// mask allows nothing (the command is then zero, as `escape serve` answers); with
    /// `mask.dynamic` on the caller judges stuck from the safe commands.
    pub fn step_command(&mut self, cmd: Action, prev: Action, latency: f32) -> Result<Step, SimError> {
        let world = self.world_for_command(cmd, prev)?;
        let dt = self.spec.actions.dt();
        let k = self.spec.actions.substeps();
        let latency = latency.clamp(0.0, dt);
        let from = self.pose;
        let switched = crate::robot::arc(&from, prev.w, prev.v, latency);
        let mut times: Vec<f32> = (1..=k).map(|i| dt * i as f32 / k as f32).collect();
        if latency > 0.0 {
            times.push(latency);
            times.sort_by(f32::total_cmp);
        }
        let poses: Vec<Pose> = times
            .iter()
            .map(|&t| {
                if t <= latency {
                    crate::robot::arc(&from, prev.w, prev.v, t)
                } else {
                    crate::robot::arc(&switched, cmd.w, cmd.v, t - latency)
                }
            })
            .collect();
        // With `[mask] dynamic` the caller judges stuck from the safe commands
        // ([`crate::safety`]), not from the ideal base's table.
        let stuck_counts = self.spec.config.mask.enforce && !self.spec.config.mask.dynamic;
        self.velocity = cmd;
        self.commanded = cmd;
        Ok(self.drive(&world, &poses, &times, stuck_counts))
    }

    /// Drives a velocity command on a base that ramps to it (`--base accel`): as
    /// [`Self::step_command`] — `prev` for `latency` seconds, then `cmd` — but each axis
    /// moves towards its command at `limits` ([`crate::base`]) from the base's current
    /// [`Self::velocity`], which carries over to the next step. Collision is checked at
    /// every integration step (25 ms), twice as often as the mask's sweep checks; nothing
    /// enforces the mask. Stuck is the caller's to judge, as with `[mask] dynamic`.
    pub fn step_accel(
        &mut self,
        cmd: Action,
        prev: Action,
        latency: f32,
        limits: &crate::base::Limits,
    ) -> Result<Step, SimError> {
        let world = self.world_for_command(cmd, prev)?;
        let dt = self.spec.actions.dt();
        let latency = latency.clamp(0.0, dt);
        let mut state = crate::base::BaseState { pose: self.pose, velocity: self.velocity };
        let mut poses = Vec::with_capacity(32);
        state.drive(limits, prev, latency, &mut |s| poses.push(s.pose));
        let before = poses.len();
        state.drive(limits, cmd, dt - latency, &mut |s| poses.push(s.pose));
        // The base integrates each part in equal steps.
        let after = poses.len() - before;
        let times: Vec<f32> = (1..=before)
            .map(|i| latency * i as f32 / before as f32)
            .chain((1..=after).map(|i| latency + (dt - latency) * i as f32 / after as f32))
            .collect();
        self.velocity = state.velocity;
        self.commanded = cmd;
        let stuck_counts = self.spec.config.mask.enforce && !self.spec.config.mask.dynamic;
        Ok(self.drive(&world, &poses, &times, stuck_counts))
    }

    /// How many scans the mask's ranges average now (`[mask] fuse`; 1 while moving).
    pub fn fused_scans(&self) -> usize {
        if crate::sensing::Fusion::applies(&self.spec.config) { self.fusion.scans().max(1) } else { 1 }
    }

    /// The base's actual velocity now (what odometry's twist reports).
    pub fn velocity(&self) -> Action {
        self.velocity
    }

    /// Moves through `poses` (the interval's sub-step poses) until the first that collides,
    /// then senses, scores and ends the step. `stuck_counts`: a mask that allows nothing
    /// ends the episode as stuck.
    fn drive(&mut self, world: &World, poses: &[Pose], times: &[f32], stuck_counts: bool) -> Step {
        let spec = Arc::clone(&self.spec);
        let mut collided = false;
        let mut driven = 0u8;
        let stuck_before = stuck_counts && self.mask.all_invalid();
        self.trail.clear();
        self.trail.push((0.0, self.pose));
        for (p, &t) in poses.iter().zip(times) {
            self.pose = *p;
            self.trail.push((t, *p));
            driven = driven.saturating_add(1);
            if world.collides(&spec.footprint, p) {
                collided = true;
                break;
            }
        }
        self.steps += 1;
        self.sense();

        let distance = self.pose.position().distance(self.target.position());
        let iou = spec.footprint.iou(&self.pose, &self.target);
        let outcome = if collided {
            Some(Outcome::Collision)
        } else if iou >= spec.config.reward.success_iou {
            Some(Outcome::Success)
        } else if stuck_before || (stuck_counts && self.mask.all_invalid()) {
            Some(Outcome::Stuck)
        } else if self.steps >= spec.config.episode.max_steps {
            Some(Outcome::Timeout)
        } else {
            None
        };
        let reversed = crate::reward::reversed_metres(self.trail[0].1, &poses[..driven as usize]);
        let reward =
            self.tracker.step_driven(&spec.config.reward, self.steps, (distance, iou), outcome, reversed);
        self.ended = outcome;
        Step {
            observation: self.observation(),
            reward,
            outcome,
            terminated: outcome.is_some_and(Outcome::terminated),
            truncated: outcome == Some(Outcome::Timeout),
            substeps: driven,
        }
    }

    fn sense(&mut self) {
        // Before the first reset there is no world and nothing to sense.
        let Some(world) = self.world.as_ref() else {
            return;
        };
        // A fresh episode's trail is its start pose alone: the same wherever it is read.
        let (trail, end) = (&self.trail, self.spec.actions.dt());
        self.spec.lidar.scan_along(world, &|tau| pose_on(trail, end - tau), &mut self.rng, &mut self.scan);
        let config = &self.spec.config;
        let fused = if crate::sensing::Fusion::applies(config) {
            let still = self.sensed_at == Some(self.pose) && self.velocity == Action { w: 0.0, v: 0.0 };
            let l = &config.lidar;
            self.fusion.add(
                &self.scan.ranges,
                l.range_min,
                l.range_max,
                still,
                config.mask.fuse,
                &mut self.fused.ranges,
            );
            self.fusion.scans()
        } else {
            1
        };
        self.sensed_at = Some(self.pose);
        let raw = if fused > 1 { &self.fused } else { &self.scan };
        crate::sensing::perceive(
            config,
            &self.spec.footprint,
            raw,
            fused,
            (self.velocity, self.commanded),
            &mut self.perceived,
            &mut self.scratch,
        );
        self.spec.mask_table.evaluate(&self.perceived.mask, &mut self.mask);
    }

    /// The current observation (with fresh target noise if configured).
    pub fn observation(&mut self) -> Observation {
        let cfg = &self.spec.config;
        let mut target = self.target;
        let o = &cfg.observation;
        // (The config's validation keeps the sigmas finite and >= 0, so `Normal::new` holds.)
        if o.target_noise_xy > 0.0
            && let Ok(n) = Normal::new(0.0, o.target_noise_xy)
        {
            target.x += n.sample(&mut self.rng);
            target.y += n.sample(&mut self.rng);
        }
        if o.target_noise_theta > 0.0
            && let Ok(n) = Normal::new(0.0, o.target_noise_theta)
        {
            target.theta += n.sample(&mut self.rng);
        }
        Observation::assemble(
            self.perceived.network.clone(),
            &self.pose,
            &target,
            o.distance_scale,
            &self.mask,
        )
    }

    pub fn pose(&self) -> Pose {
        self.pose
    }

    pub fn target(&self) -> Pose {
        self.target
    }

    /// The current scan as the lidar reports it, metres (a dropout in the profile's
    /// convention: range_max, 0, NaN or +inf).
    pub fn scan(&self) -> &Scan {
        &self.scan
    }

    /// The ranges the mask reads, metres: the scan read conservatively and filtered
    /// ([`crate::sensing`]); the scan itself for an ideal lidar.
    pub fn mask_ranges(&self) -> &Scan {
        &self.perceived.mask
    }

    pub fn mask(&self) -> &ActionMask {
        &self.mask
    }

    /// Steps taken in this episode.
    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// How the episode ended, if it has.
    pub fn outcome(&self) -> Option<Outcome> {
        self.ended
    }

    pub fn world(&self) -> Option<&Arc<World>> {
        self.world.as_ref()
    }
}
