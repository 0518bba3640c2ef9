//! Running evaluation episodes, on several threads, reproducibly: each episode's result
//! depends only on the method, the scenario and the episode's seed.

use crate::episodes::EvalEpisode;
use crate::method::{EpisodeContext, Method};
use escape_sim::scenario::Scenario;
use escape_sim::{Env, EnvSpec, Outcome, Pose, RewardParts, SimConfig, World};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// How one episode went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    pub episode: usize,
    pub scenario: usize,
    /// The episode's group: its family or category ([`crate::episodes::group_of`]).
    pub category: String,
    /// None when the method's planner found no path (the robot never moved).
    pub outcome: Option<Outcome>,
    /// Some(found) for planners, None for methods without a planning stage.
    pub planned: Option<bool>,
    pub steps: u32,
    /// Distance driven by the robot centre, metres.
    pub path_length: f32,
    /// The part of `path_length` driven in reverse (the centre moving against the robot's
    /// heading), metres.
    #[serde(default)]
    pub reverse_length: f32,
    /// Sum of the rewards.
    pub total_reward: f32,
    /// Length of the episode's reference path, m ([`crate::efficiency`]); None when it has
    /// none (no collision-free path) or none was computed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference_length: Option<f32>,
    /// Control intervals the reference path needs at v_max.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference_steps: Option<u32>,
}

impl EpisodeResult {
    pub fn success(&self) -> bool {
        self.outcome == Some(Outcome::Success)
    }

    /// This episode's SPL term, `S · l / max(l, p)`; None without a reference path.
    pub fn spl(&self) -> Option<f64> {
        crate::efficiency::spl_term(self.success(), self.reference_length, self.path_length)
    }

    /// Steps taken per step of the reference path at v_max, for a success with a reference.
    pub fn time_ratio(&self) -> Option<f64> {
        if !self.success() {
            return None;
        }
        Some(self.steps as f64 / self.reference_steps?.max(1) as f64)
    }
}

/// One step of an episode, for logs and pictures.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    /// Pose after the step.
    pub pose: Pose,
    pub action: usize,
    pub reward: RewardParts,
    /// The scan and mask seen after the step.
    pub ranges: Vec<f32>,
    pub mask: Vec<f32>,
}

/// Everything about one episode that a log or a picture needs.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeTrace {
    pub result: EpisodeResult,
    pub scenario_name: String,
    pub start: Pose,
    pub target: Pose,
    /// Scan and mask at the start.
    pub ranges0: Vec<f32>,
    pub mask0: Vec<f32>,
    pub steps: Vec<StepRecord>,
    pub planned_path: Option<Vec<glam::Vec2>>,
}

/// How the simulated robot executes what a method answers.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Base {
    /// The simulator's own robot: an action index, stopped at its last safe sub-step when
    /// the method is masked (what training sees).
    #[default]
    Masked,
    /// A real base: the velocity command ([`Method::command`]) held until the next one,
    /// which arrives `latency` seconds into its interval; nothing enforces the mask and a
    /// collision ends the episode ([`escape_sim::Env::step_command`]). The masked methods'
    /// commands take their safe fraction from the scan with
    /// [`escape_sim::ActionSet::latency_margin`] of the previous command more margin, as
    /// `escape serve --hold-latency` does.
    Hold { latency: f32 },
    /// As `Hold`, but each command is the chosen action at full speed — what `escape serve`
    /// answered before its commands were made safe to hold: the "before" of docs/SERVING.md.
    HoldRaw { latency: f32 },
    /// As `Hold`, on a base that ramps to each command at `limits` from its actual
    /// velocity, which carries over between intervals ([`escape_sim::Env::step_accel`]);
    /// the masked methods see the mask swept for it from that velocity
    /// ([`escape_sim::SafeCommands`]), as `escape serve` computes it from odometry's twist.
    Accel { latency: f32, limits: escape_sim::base::Limits },
}

impl std::fmt::Display for Base {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Base::Masked => write!(f, "masked"),
            Base::Hold { latency } if *latency > 0.0 => write!(f, "hold (latency {:.0} ms)", latency * 1e3),
            Base::Hold { .. } => write!(f, "hold"),
            Base::HoldRaw { latency } => {
                write!(f, "hold-raw (full-speed commands, latency {:.0} ms)", latency * 1e3)
            }
            Base::Accel { latency, limits: l } => write!(
                f,
                "accel (up {:.2} m/s² {:.2} rad/s², down {:.2} m/s² {:.2} rad/s²; latency {:.0} ms)",
                l.accel_v,
                l.accel_w,
                l.decel_v,
                l.decel_w,
                latency * 1e3
            ),
        }
    }
}

/// `--base` of `escape eval` and `escape ros2 sim`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum BaseArg {
    Masked,
    Hold,
    HoldRaw,
    Accel,
}

impl BaseArg {
    /// The base; `limits` are the accel base's (unused by the others).
    pub fn base(self, latency: f32, limits: escape_sim::base::Limits) -> Base {
        match self {
            BaseArg::Masked => Base::Masked,
            BaseArg::Hold => Base::Hold { latency },
            BaseArg::HoldRaw => Base::HoldRaw { latency },
            BaseArg::Accel => Base::Accel { latency, limits },
        }
    }
}

/// `--base-accel` that is not two positive numbers ([`accel_limits`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("--base-accel {given:?}: expected two numbers > 0, linear (m/s²) and angular (rad/s²), e.g. 2.5,3.2")]
pub struct BaseAccelError {
    pub given: String,
}

/// `--base-accel V,W` of `escape eval` and `escape ros2 sim`: the accel base's limits,
/// m/s² and rad/s², the same up and down (TurtleBot3's Nav2 values are `2.5,3.2`). None:
/// `[robot] max_accel` / `max_decel`, the limits the mask assumes.
pub fn accel_limits(
    arg: Option<&str>,
    robot: &escape_sim::config::RobotConfig,
) -> Result<escape_sim::base::Limits, BaseAccelError> {
    let Some(text) = arg else { return Ok(escape_sim::base::Limits::from_config(robot)) };
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    let parsed: Vec<f32> = parts.iter().filter_map(|p| p.parse::<f32>().ok()).collect();
    match parsed[..] {
        [v, w] if parts.len() == 2 && v.is_finite() && w.is_finite() && v > 0.0 && w > 0.0 => {
            Ok(escape_sim::base::Limits { accel_v: v, accel_w: w, decel_v: v, decel_w: w })
        }
        _ => Err(BaseAccelError { given: text.to_string() }),
    }
}

/// The simulator twice: masked execution and whole-interval execution, and the base model.
pub struct Specs {
    pub masked: Arc<EnvSpec>,
    pub unmasked: Arc<EnvSpec>,
    pub base: Base,
}

impl Specs {
    pub fn new(config: &SimConfig) -> Result<Self, escape_sim::ConfigError> {
        let mut m = config.clone();
        m.mask.enforce = true;
        let mut u = config.clone();
        u.mask.enforce = false;
        Ok(Self { masked: EnvSpec::new(m)?, unmasked: EnvSpec::new(u)?, base: Base::Masked })
    }

    /// The same simulator with another base model.
    pub fn with_base(mut self, base: Base) -> Self {
        self.base = base;
        self
    }
}

/// Runs one episode; with `trace`, records every step.
pub fn run_episode(
    method: &mut dyn Method,
    specs: &Specs,
    scenario: &Scenario,
    world: &Arc<World>,
    episode: &EvalEpisode,
    trace: bool,
) -> (EpisodeResult, Option<EpisodeTrace>) {
    let spec = if method.enforce_mask() { &specs.masked } else { &specs.unmasked };
    let bounds = (scenario.bounds.min.into(), scenario.bounds.max.into());
    let ctx =
        EpisodeContext { world, bounds, start: episode.start, target: episode.target, seed: episode.seed };
    let planned = method.begin(&ctx);
    let mut env = Env::new(Arc::clone(spec), episode.seed);
    let mut result = EpisodeResult {
        episode: episode.index,
        scenario: episode.scenario,
        category: episode.category.clone(),
        outcome: None,
        planned,
        steps: 0,
        path_length: 0.0,
        reverse_length: 0.0,
        total_reward: 0.0,
        reference_length: None,
        reference_steps: None,
    };
    let mut obs = match env.reset(Arc::clone(world), episode.start, episode.target) {
        Ok(o) => o,
        Err(_) => {
            // An episode whose start collides cannot be driven; it counts as a collision.
            result.outcome = Some(Outcome::Collision);
            return (result, None);
        }
    };
    let mut tr = trace.then(|| EpisodeTrace {
        result: result.clone(),
        scenario_name: scenario.name.clone(),
        start: episode.start,
        target: episode.target,
        ranges0: env.scan().ranges.clone(),
        mask0: obs.mask.clone(),
        steps: Vec::new(),
        planned_path: method.planned_path().map(|p| p.points.clone()),
    });
    if planned == Some(false) {
        if let Some(t) = tr.as_mut() {
            t.result = result.clone();
        }
        return (result, tr);
    }
    let mut last = env.pose();
    let zero = escape_sim::Action { w: 0.0, v: 0.0 };
    let mut prev = zero;
    let dynamic = env.spec().config.mask.dynamic;
    loop {
        // A held base's masked method sees, and is held to, the safe commands of its state.
        let latency = match specs.base {
            Base::Hold { latency } | Base::Accel { latency, .. } => Some(latency),
            Base::Masked | Base::HoldRaw { .. } => None,
        };
        let safe = latency.filter(|_| method.enforce_mask()).map(|latency| {
            let motion = escape_sim::Motion { velocity: env.velocity(), previous: prev, latency };
            escape_sim::SafeCommands::of(env.spec(), env.mask_ranges(), &motion)
        });
        if let Some(s) = safe.as_ref().filter(|_| dynamic) {
            // Nothing may move a robot at rest, even on the mean of the scans it took standing
            // still: the dead end. Moving, the zero command brakes along a stop every earlier
            // command was checked with; still, with fewer scans fused, it looks again.
            if s.stuck(&env, prev) {
                result.outcome = Some(Outcome::Stuck);
                break;
            }
            obs.mask = s.mask.fractions().collect();
        }
        let action = method.act(&env, &obs);
        let stepped = match specs.base {
            Base::Masked => env.step(action),
            _ if action >= env.spec().actions.len() => {
                Err(escape_sim::SimError::InvalidAction { index: action, count: env.spec().actions.len() })
            }
            Base::HoldRaw { latency } => {
                let cmd = if env.mask().all_invalid() {
                    zero
                } else {
                    env.spec().actions.get(action).unwrap_or(zero)
                };
                let r = env.step_command(cmd, prev, latency);
                prev = cmd;
                r
            }
            Base::Hold { latency } | Base::Accel { latency, .. } => {
                let cmd = match &safe {
                    Some(s) => method.command(&env, action, s),
                    None => env.spec().actions.get(action).unwrap_or(zero),
                };
                let r = match specs.base {
                    Base::Accel { limits, .. } => env.step_accel(cmd, prev, latency, &limits),
                    _ => env.step_command(cmd, prev, latency),
                };
                prev = cmd;
                r
            }
        };
        let step = match stepped {
            Ok(s) => s,
            Err(_) => {
                // A method that names no valid action has failed the episode.
                result.outcome = Some(Outcome::Stuck);
                break;
            }
        };
        result.steps += 1;
        let (moved, heading) = (env.pose().position() - last.position(), last.lerp(&env.pose(), 0.5).theta);
        result.path_length += moved.length();
        if moved.dot(glam::Vec2::from_angle(heading)) < 0.0 {
            result.reverse_length += moved.length();
        }
        result.total_reward += step.reward.total();
        last = env.pose();
        if let Some(t) = tr.as_mut() {
            t.steps.push(StepRecord {
                pose: env.pose(),
                action,
                reward: step.reward,
                ranges: env.scan().ranges.clone(),
                mask: step.observation.mask.clone(),
            });
        }
        obs = step.observation;
        if step.outcome.is_some() {
            result.outcome = step.outcome;
            break;
        }
    }
    if let Some(t) = tr.as_mut() {
        t.result = result.clone();
    }
    (result, tr)
}

/// What an evaluation runs over: the simulator, the test set with its worlds, the episodes.
pub struct Workload<'a> {
    pub specs: &'a Specs,
    pub test: &'a [Scenario],
    /// `test[i]`'s world.
    pub worlds: &'a [Arc<World>],
    pub episodes: &'a [EvalEpisode],
}

/// The thread count a `--threads` flag means: every core for 0, else the number given.
pub fn threads_or_all(threads: usize) -> usize {
    if threads == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { threads }
}

/// Runs every episode with a fresh method from `make` per thread; `on_done` sees each
/// result (and its trace when `traced(index)`) as it finishes. Results are in episode order.
pub fn evaluate(
    make: &(dyn Fn() -> Box<dyn Method> + Sync),
    work: &Workload<'_>,
    threads: usize,
    traced: &(dyn Fn(usize) -> bool + Sync),
    on_done: &(dyn Fn(&EpisodeResult, Option<EpisodeTrace>) + Sync),
) -> Vec<EpisodeResult> {
    let Workload { specs, test, worlds, episodes } = *work;
    escape_sim::parallel::ordered_map(episodes.len(), threads, make, |method, i| {
        let ep = &episodes[i];
        let (r, t) =
            run_episode(method.as_mut(), specs, &test[ep.scenario], &worlds[ep.scenario], ep, traced(i));
        on_done(&r, t);
        r
    })
}
