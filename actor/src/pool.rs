//! The environments of a training task, stepped together: one reset, one step with batched
//! inference and the A* guide, one place that keeps the episode bookkeeping. The distributed
//! actor, the in-process SAC trainer and PPO all step their environments through
//! [`EnvPool`], so that they cannot drift apart.

use anyhow::{Context, Result, bail};
use escape_config::Config;
use escape_policy::inference::Policy;
use escape_policy::{ObservationShape, PolicyConfig};
use escape_sim::planning::guide::{Guide, GuideConfig};
use escape_sim::scenario::sets::{SetName, generate_set};
use escape_sim::scenario::{Category, Scenario};
use escape_sim::{Env, EnvSpec, Observation, Outcome, Pose, World};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;
use std::sync::Arc;

/// Where an episode starts and ends: a training scenario with its start on the walk and its
/// target at the walk's end.
#[derive(Clone)]
pub struct Task {
    pub world: Arc<World>,
    pub start: Pose,
    pub target: Pose,
    pub bounds: (glam::Vec2, glam::Vec2),
    pub category: Option<Category>,
}

/// The training tasks, in groups (the corridors of the fixed set, then each scene family)
/// drawn by weight: an episode picks a group by its weight, then a task of it uniformly.
pub struct TaskPool {
    tasks: Vec<Task>,
    /// (name, weight, the group's range in `tasks`), groups with weight > 0 and tasks only.
    groups: Vec<(String, f64, std::ops::Range<usize>)>,
}

impl TaskPool {
    /// Adds a group (ignored when empty or of weight 0).
    pub fn push(&mut self, name: &str, weight: f64, tasks: Vec<Task>) {
        if tasks.is_empty() || weight <= 0.0 {
            return;
        }
        let from = self.tasks.len();
        self.tasks.extend(tasks);
        self.groups.push((name.into(), weight, from..self.tasks.len()));
    }

    pub fn empty() -> Self {
        Self { tasks: Vec::new(), groups: Vec::new() }
    }

    pub fn len(&self) -> usize {
        self.tasks.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tasks.is_empty()
    }

    /// A task: with one group, uniformly over it (one draw, as a plain list would);
    /// otherwise a group by weight, then a task of it.
    pub fn pick(&self, rng: &mut ChaCha8Rng) -> &Task {
        if self.groups.len() == 1 {
            let r = &self.groups[0].2;
            return &self.tasks[rng.random_range(r.clone())];
        }
        let total: f64 = self.groups.iter().map(|g| g.1).sum();
        let mut x = rng.random::<f64>() * total;
        for (_, w, r) in &self.groups {
            if x < *w {
                return &self.tasks[rng.random_range(r.clone())];
            }
            x -= w;
        }
        let r = &self.groups[self.groups.len() - 1].2;
        &self.tasks[rng.random_range(r.clone())]
    }

    /// `room 300 x 0.15, ...`: what the pool holds and how it is drawn.
    pub fn describe(&self) -> String {
        let total: f64 = self.groups.iter().map(|g| g.1).sum();
        self.groups
            .iter()
            .map(|(n, w, r)| format!("{n} {} ({:.0}%)", r.len(), 100.0 * w / total))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// The last 200 episode endings (category, success, return), for the progress line and
/// the curve.
#[derive(Debug, Default)]
pub struct Outcomes(VecDeque<(Option<Category>, bool, f32)>);

impl Outcomes {
    const KEEP: usize = 200;

    pub fn record(&mut self, category: Option<Category>, outcome: Outcome, episode_return: f32) {
        self.0.push_back((category, outcome == Outcome::Success, episode_return));
        if self.0.len() > Self::KEEP {
            self.0.pop_front();
        }
    }

    pub fn len(&self) -> usize {
        self.0.len()
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    pub fn success_rate(&self) -> f64 {
        if self.0.is_empty() {
            0.0
        } else {
            self.0.iter().filter(|r| r.1).count() as f64 / self.0.len() as f64
        }
    }

    /// The mean return of the episodes held (None: none yet).
    pub fn mean_return(&self) -> Option<f64> {
        (!self.0.is_empty()).then(|| self.0.iter().map(|r| r.2 as f64).sum::<f64>() / self.0.len() as f64)
    }
}

/// A task from a training scenario: the start on the walk's first 0.1 m, the target at its end.
pub fn task_from(s: &Scenario) -> Result<Task> {
    Ok(Task {
        world: Arc::new(s.world()?),
        start: s.start,
        target: s.target,
        bounds: (s.bounds.min.into(), s.bounds.max.into()),
        category: s.category,
    })
}

/// The training scenarios of `config` in `categories`, in groups (name, weight, scenarios):
/// the corridors of the fixed training set (the `corridor` family), then each walk-first
/// family of `[families]` with a weight above 0, generated on `threads` threads.
fn training_scenarios(
    config: &Config,
    categories: &[String],
    threads: usize,
) -> Result<Vec<(String, f64, Vec<Scenario>)>> {
    use escape_sim::scenario::families::{Configs, Family, TRAIN_SALT, family_set};
    let cats: Vec<Category> = categories
        .iter()
        .map(|c| Category::parse(c).with_context(|| format!("unknown category {c:?}")))
        .collect::<Result<_>>()?;
    let fam = &config.families;
    let mut groups = Vec::new();
    for (f, w) in fam.weights() {
        // A family of weight 0, or the corridors with no category asked for, is not generated.
        if w == 0.0 || cats.is_empty() && f == Family::Corridor {
            continue;
        }
        let scenarios = if f == Family::Corridor {
            generate_set(SetName::Train, &config.robot, &config.actions, &config.scenarios, threads, &|_| {})
                .into_iter()
                .map(|g| g.scenario)
                .filter(|s| s.category.is_some_and(|c| cats.contains(&c)))
                .collect()
        } else {
            family_set(
                f,
                fam.seed,
                TRAIN_SALT,
                fam.per_family,
                Configs { robot: &config.robot, actions: &config.actions, scenarios: &config.scenarios },
                threads,
            )?
        };
        groups.push((f.as_str().to_string(), w, scenarios));
    }
    Ok(groups)
}

fn pool_of(groups: &[(String, f64, Vec<Scenario>)], categories: &[String]) -> Result<TaskPool> {
    let mut pool = TaskPool::empty();
    for (name, w, scenarios) in groups {
        pool.push(name, *w, scenarios.iter().map(task_from).collect::<Result<_>>()?);
    }
    if pool.is_empty() {
        bail!(
            "no training scenarios in the categories {} and the families of [families]",
            categories.join(",")
        );
    }
    Ok(pool)
}

/// The training tasks: the corridors of the fixed training set in `categories` (the
/// `corridor` family), and the walk-first families of `[families]` with a weight above 0,
/// generated on `threads` threads.
pub fn training_tasks(config: &Config, categories: &[String], threads: usize) -> Result<TaskPool> {
    pool_of(&training_scenarios(config, categories, threads)?, categories)
}

/// The scene cache's file for `config` and `categories`: `scenes-<key>.json`, the key a
/// hash of everything the scenes depend on (robot, actions, [scenarios], [families], the
/// categories, this build's version).
pub fn scene_cache_file(dir: &std::path::Path, config: &Config, categories: &[String]) -> std::path::PathBuf {
    let text = serde_json::to_string(&(
        SCENE_CACHE_FORMAT,
        env!("CARGO_PKG_VERSION"),
        &config.robot,
        &config.actions,
        &config.scenarios,
        &config.families,
        categories,
    ))
    .unwrap_or_default();
    let key =
        text.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3));
    dir.join(format!("scenes-{key:016x}.json"))
}

const SCENE_CACHE_FORMAT: u32 = 1;

/// [`training_tasks`], read from the scene cache in `cache` when it holds this config's
/// scenes, else generated and written there (atomically) for the next start. The scenes
/// are the same either way (JSON keeps every f32 exactly), so a seed gives the same
/// episodes. A cache file that does not read is said (WARN) and made again.
pub fn training_tasks_cached(
    config: &Config,
    categories: &[String],
    threads: usize,
    cache: Option<&std::path::Path>,
) -> Result<(TaskPool, bool)> {
    let Some(dir) = cache else { return Ok((training_tasks(config, categories, threads)?, false)) };
    let file = scene_cache_file(dir, config, categories);
    match std::fs::read(&file) {
        Ok(bytes) => match serde_json::from_slice::<(u32, Vec<(String, f64, Vec<Scenario>)>)>(&bytes) {
            // Each scene is checked again as its world is built (task_from).
            Ok((SCENE_CACHE_FORMAT, groups)) => return Ok((pool_of(&groups, categories)?, true)),
            Ok(_) => tracing::warn!(
                "scene cache {}: not this build's format; making the scenes again",
                file.display()
            ),
            Err(e) => tracing::warn!("scene cache {}: {e}; making the scenes again", file.display()),
        },
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => tracing::warn!("scene cache {}: {e}; making the scenes again", file.display()),
    }
    let groups = training_scenarios(config, categories, threads)?;
    let pool = pool_of(&groups, categories)?;
    let write = std::fs::create_dir_all(dir).and_then(|()| {
        escape_sim::files::write_atomic(&file, &serde_json::to_vec(&(SCENE_CACHE_FORMAT, &groups))?)
    });
    match write {
        Ok(()) => tracing::info!("scene cache: wrote {}", file.display()),
        Err(e) => tracing::warn!("scene cache {}: not written: {e}", file.display()),
    }
    Ok((pool, false))
}

/// Observations flattened row by row (lidar, target, mask), as the network takes them.
pub fn flatten<'a>(obs: impl IntoIterator<Item = &'a Observation>) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let (mut l, mut t, mut m) = (Vec::new(), Vec::new(), Vec::new());
    for o in obs {
        l.extend_from_slice(&o.lidar);
        t.extend_from_slice(&o.target);
        m.extend_from_slice(&o.mask);
    }
    (l, t, m)
}

/// One environment with its episode state.
struct Slot {
    env: Env,
    /// The observation to act on; empty when the episode has ended (reset before the next step).
    obs: Observation,
    /// The ramping base of this episode, if it drew one (`[randomise] accel`).
    ramp: Option<Ramping>,
    guide: Option<Guide>,
    category: Option<Category>,
    /// The rewards of the episode so far.
    ret: f32,
}

/// An episode on a base that ramps at its limits and holds each command for the interval:
/// the policy acts on the safe commands' mask (`escape serve`'s), and the base gets the
/// action's safe command, as on a robot.
struct Ramping {
    base: escape_sim::randomise::DrawnBase,
    /// The command the base holds (it runs `latency` into the next interval).
    previous: escape_sim::Action,
    /// The safe commands of the state the observation describes.
    safe: escape_sim::SafeCommands,
}

impl Ramping {
    fn new(env: &Env, base: escape_sim::randomise::DrawnBase) -> Self {
        let previous = escape_sim::Action { w: 0.0, v: 0.0 };
        Self { base, previous, safe: Self::safe(env, previous, base.latency) }
    }

    fn safe(env: &Env, previous: escape_sim::Action, latency: f32) -> escape_sim::SafeCommands {
        let motion = escape_sim::Motion { velocity: env.velocity(), previous, latency };
        escape_sim::SafeCommands::of(env.spec(), env.mask_ranges(), &motion)
    }

    /// The safe commands of the state `env` is in now, and whether the robot is stuck
    /// there ([`escape_sim::SafeCommands::stuck`], as `escape eval --base accel` judges it).
    fn sense(&mut self, env: &Env) -> bool {
        self.safe = Self::safe(env, self.previous, self.base.latency);
        self.safe.stuck(env, self.previous)
    }
}

/// One environment step, as the learners want it.
#[derive(Debug, Clone)]
pub struct Stepped {
    /// The observation acted on.
    pub obs: Observation,
    pub action: usize,
    /// pi(action | obs) of the policy for the action taken (PPO's log-probability).
    pub prob: f32,
    pub reward: f32,
    pub terminated: bool,
    pub truncated: bool,
    /// The next observation (the last one of the episode when it ended).
    pub next: Observation,
    /// The A* guide chose the action.
    pub guided: bool,
    /// How the episode ended, if it did at this step.
    pub outcome: Option<Outcome>,
    /// The training category of the episode's scenario (corridors only).
    pub category: Option<Category>,
    /// The sum of the episode's rewards, at its last step (else 0).
    pub episode_return: f32,
}

/// `envs` environments on the simulator of a config, executing actions as the network
/// masks them; seeded, so the same seed and the same actions give the same episodes.
pub struct EnvPool {
    spec: Arc<EnvSpec>,
    /// The simulators episodes draw from (`[randomise]`; the one `spec` when off).
    variants: escape_sim::randomise::Variants,
    shape: ObservationShape,
    slots: Vec<Slot>,
    guide: GuideConfig,
    pub env_steps: u64,
    pub episodes: u64,
    pub guided_steps: u64,
    /// The last episode endings.
    pub recent: Outcomes,
}

impl EnvPool {
    /// `envs` (at least one) environments of `config`'s simulator for the network `policy`
    /// (its masking decides whether the mask is enforced), seeded from `seed`.
    pub fn new(config: &Config, policy: &PolicyConfig, envs: usize, seed: u64) -> Result<Self> {
        let mut sim = config.sim();
        sim.mask.enforce = policy.masking;
        let variants = escape_sim::randomise::Variants::new(&sim, &config.randomise)?;
        let spec = EnvSpec::new(sim)?;
        let shape = ObservationShape {
            beams: spec.lidar.beams(),
            target: escape_sim::observation::TARGET_LEN,
            actions: spec.actions.len(),
        };
        let slots = (0..envs.max(1))
            .map(|i| Slot {
                env: Env::new(Arc::clone(&spec), seed.wrapping_mul(1000) + i as u64),
                obs: Observation::default(),
                ramp: None,
                guide: None,
                category: None,
                ret: 0.0,
            })
            .collect();
        Ok(Self {
            spec,
            variants,
            shape,
            slots,
            guide: config.guide.clone(),
            env_steps: 0,
            episodes: 0,
            guided_steps: 0,
            recent: Outcomes::default(),
        })
    }

    pub fn shape(&self) -> ObservationShape {
        self.shape
    }

    pub fn spec(&self) -> &Arc<EnvSpec> {
        &self.spec
    }

    pub fn len(&self) -> usize {
        self.slots.len()
    }

    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    /// Starts a new episode in every environment whose episode ended, on the task
    /// `next_task` draws; with `guide` Some(p), it is guided by A* with probability p (one
    /// draw per episode; None: no guide, no draw).
    pub fn reset_finished(
        &mut self,
        rng: &mut ChaCha8Rng,
        next_task: &mut dyn FnMut(&mut ChaCha8Rng) -> Task,
        guide: Option<f64>,
    ) -> Result<()> {
        for s in self.slots.iter_mut() {
            if !s.obs.lidar.is_empty() {
                continue;
            }
            let task = next_task(rng);
            let guided = guide.is_some_and(|p| rng.random::<f64>() < p);
            let mut base = None;
            if !self.variants.is_off() {
                let draw = self.variants.draw(rng);
                s.env.set_spec(draw.spec);
                base = draw.base;
            }
            s.obs = s
                .env
                .reset(Arc::clone(&task.world), task.start, task.target)
                .map_err(|e| anyhow::anyhow!("a training task starts in collision: {e}"))?;
            s.ramp = base.map(|b| Ramping::new(&s.env, b));
            if let Some(r) = &s.ramp {
                s.obs.mask = r.safe.mask.fractions().collect();
            }
            s.category = task.category;
            s.ret = 0.0;
            s.guide =
                guided.then(|| Guide::plan(&task.world, task.bounds, &task.start, &task.target, &self.guide));
        }
        Ok(())
    }

    /// The observations the next step acts on, flattened row by row (lidar, target, mask).
    pub fn observations(&self) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        flatten(self.slots.iter().map(|s| &s.obs))
    }

    /// Steps every environment once: the network's actions from one batched inference
    /// (sampled with `rng`), the guide's where an episode is guided. Call
    /// [`EnvPool::reset_finished`] first.
    pub fn step(&mut self, policy: &Policy, rng: &mut ChaCha8Rng) -> Result<Vec<Stepped>> {
        if self.slots.iter().any(|s| s.obs.lidar.is_empty()) {
            bail!("an environment has no episode running: reset_finished first");
        }
        let (l, t, m) = self.observations();
        let decisions = policy.act_batch(&l, &t, &m, self.slots.len(), Some(rng))?;
        let mut out = Vec::with_capacity(self.slots.len());
        for (s, d) in self.slots.iter_mut().zip(decisions) {
            let pose = s.env.pose();
            let guided = s.guide.as_mut().and_then(|g| g.act(&pose, &self.spec.actions, &s.obs.mask));
            let action = guided.unwrap_or(d.action);
            let step = match s.ramp.as_mut() {
                None => s.env.step(action).map_err(|e| anyhow::anyhow!("{e}"))?,
                Some(r) => {
                    let cmd = r.safe.command(action).0;
                    let (previous, b) = (r.previous, r.base);
                    r.previous = cmd;
                    let mut step = s
                        .env
                        .step_accel(cmd, previous, b.latency, &b.limits)
                        .map_err(|e| anyhow::anyhow!("{e}"))?;
                    if step.outcome.is_none() {
                        let stuck = r.sense(&s.env);
                        step.observation.mask = r.safe.mask.fractions().collect();
                        if stuck {
                            // Nothing may move the robot: the episode ends as stuck here.
                            let reward = &s.env.spec().config.reward;
                            step.reward.terminal = reward.reward_scale * reward.stuck;
                            step.outcome = Some(Outcome::Stuck);
                            step.terminated = true;
                        }
                    }
                    step
                }
            };
            if step.outcome.is_some() {
                s.ramp = None;
            }
            self.env_steps += 1;
            self.guided_steps += guided.is_some() as u64;
            let obs = std::mem::take(&mut s.obs);
            s.ret += step.reward.total();
            if let Some(o) = step.outcome {
                self.episodes += 1;
                self.recent.record(s.category, o, s.ret);
            } else {
                s.obs = step.observation.clone();
            }
            out.push(Stepped {
                obs,
                action,
                prob: d.probs[action],
                reward: step.reward.total(),
                terminated: step.terminated,
                truncated: step.truncated,
                next: step.observation,
                guided: guided.is_some(),
                outcome: step.outcome,
                category: s.category,
                episode_return: if step.outcome.is_some() { s.ret } else { 0.0 },
            });
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> Config {
        let mut c = Config::default();
        c.scenarios.train = 12;
        c.families.per_family = 2;
        c
    }

    fn summary(p: &TaskPool) -> Vec<String> {
        p.tasks
            .iter()
            .map(|t| format!("{:?} {:?} {:?} {:?}", t.start, t.target, t.bounds, t.category))
            .collect()
    }

    /// The scenes read back from the cache are the scenes made (the same episodes for a
    /// seed); a damaged cache file is made again, not trusted.
    #[test]
    fn the_scene_cache_gives_back_the_same_scenes() {
        let dir = tempfile::tempdir().unwrap();
        let (config, cats) = (small(), vec!["simple".to_string(), "N".to_string()]);
        let made = training_tasks(&config, &cats, 2).unwrap();
        let (first, cached) = training_tasks_cached(&config, &cats, 2, Some(dir.path())).unwrap();
        assert!(!cached);
        let file = scene_cache_file(dir.path(), &config, &cats);
        assert!(file.exists());
        let (again, cached) = training_tasks_cached(&config, &cats, 2, Some(dir.path())).unwrap();
        assert!(cached);
        assert_eq!(summary(&again), summary(&made));
        assert_eq!(summary(&first), summary(&made));
        assert_eq!(again.describe(), made.describe());
        // Another config has another file.
        let mut other = small();
        other.families.per_family = 3;
        assert_ne!(scene_cache_file(dir.path(), &other, &cats), file);
        // A damaged file: made again (and rewritten).
        std::fs::write(&file, b"{not json").unwrap();
        let (fresh, cached) = training_tasks_cached(&config, &cats, 2, Some(dir.path())).unwrap();
        assert!(!cached);
        assert_eq!(summary(&fresh), summary(&made));
        assert!(training_tasks_cached(&config, &cats, 2, Some(dir.path())).unwrap().1);
    }

    /// `[randomise]`: episodes on a ramping base act on the safe commands' mask (the
    /// observation's mask is theirs, never the table's), the robot never collides there,
    /// and the same seed steps the same episodes.
    #[test]
    fn ramping_episodes_act_on_the_safe_commands_and_repeat() {
        use rand::SeedableRng;
        let mut config = small();
        config.randomise.accel = 1.0;
        config.randomise.latency = [0.05, 0.1];
        config.randomise.profiles =
            vec![escape_sim::config::LidarProfile::Ideal, escape_sim::config::LidarProfile::Lds02];
        let cats = vec!["simple".to_string()];
        let tasks = training_tasks(&config, &cats, 2).unwrap();
        let shape = ObservationShape { beams: 500, target: 5, actions: 42 };
        // The shipped policy (its network is the default one).
        let weights =
            std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../checkpoints/ppo-swa/actor.weights"))
                .expect("the shipped checkpoint");
        let (policy, _) = Policy::from_weights(&weights, config.policy.clone(), shape).unwrap();
        let run = || {
            let mut pool = EnvPool::new(&config, &config.policy, 4, 9).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(3);
            let mut next = |rng: &mut ChaCha8Rng| tasks.pick(rng).clone();
            let mut rewards = Vec::new();
            let mut outcomes = Vec::new();
            for _ in 0..60 {
                pool.reset_finished(&mut rng, &mut next, None).unwrap();
                for s in &pool.slots {
                    let r = s.ramp.as_ref().expect("every episode ramps at accel = 1");
                    let safe: Vec<f32> = r.safe.mask.fractions().collect();
                    assert_eq!(s.obs.mask, safe, "the observation's mask is the safe commands'");
                }
                for st in pool.step(&policy, &mut rng).unwrap() {
                    rewards.push(st.reward);
                    outcomes.extend(st.outcome);
                }
            }
            (rewards, outcomes)
        };
        let (a, outcomes) = run();
        assert!(!outcomes.contains(&Outcome::Collision), "{outcomes:?}");
        assert_eq!(a, run().0, "the same seed steps the same episodes");
    }
}
