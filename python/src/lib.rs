//! `escape_gym._escape`: the simulator of `escape` (escape-sim) for Python, through PyO3.
//! The Gymnasium classes are in Python (`escape_gym/__init__.py`); this module is the Rust
//! half: one simulated robot ([`Sim`]) or many stepped together with the GIL released
//! ([`VecSim`]), the scenes they draw from, and a renderer. Arrays cross as little-endian
//! f32 bytes (`numpy.frombuffer`), one copy per call.
//!
//! The same config as the command line (the embedded default plus `--set`-style overrides),
//! the same scenes (training families, the out-of-distribution suite, the fixed sets, or
//! scenario files), the same observation, mask, reward and termination; seeded the same
//! way, so a seed gives the same episode here as twice in Rust.

use escape_config::Config;
use escape_sim::scenario::Scenario;
use escape_sim::scenario::families::{Family, SUITE_SALT, TRAIN_SALT, family_member};
use escape_sim::scenario::sets::{SetName, generate_member, mix};
use escape_sim::{Env, EnvSpec, Observation, Outcome, Pose, World};
use glam::Vec2;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

fn value_err(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// Where the scenes come from.
enum Source {
    /// A walk-first family's training pool or its suite scenes: (family, salt, count).
    Family(Family, u64, usize),
    /// A fixed set, one category's block: (set, first index, count).
    Set(SetName, usize, usize),
    /// Scenario files.
    Files(Vec<Arc<Scenario>>),
}

/// The scenes of one source, generated on first use and kept.
struct Scenes {
    source: Source,
    config: Arc<Config>,
    cache: HashMap<usize, Arc<Scenario>>,
}

impl Scenes {
    /// `spec`: `family:NAME` (the training pool of a family, as `escape train` draws it),
    /// `suite:NAME` (that family's scenes in the out-of-distribution suite), `test:CATEGORY`
    /// or `train:CATEGORY` (a block of a fixed set: simple, N, N+C, N+C+S, N+C+S+L), or a
    /// folder or file of scenario JSON.
    fn parse(spec: &str, config: Arc<Config>) -> PyResult<Self> {
        let families = |name: &str| {
            Family::parse(name).filter(|f| *f != Family::Corridor).ok_or_else(|| {
                let names: Vec<&str> = Family::TRAINING
                    .into_iter()
                    .chain(Family::HELD_OUT)
                    .filter(|f| *f != Family::Corridor)
                    .map(Family::as_str)
                    .collect();
                value_err(format!("scenes {spec:?}: no family {name:?} (one of {})", names.join(", ")))
            })
        };
        let source = if let Some(name) = spec.strip_prefix("family:") {
            let f = families(name)?;
            Source::Family(f, TRAIN_SALT, config.families.per_family.max(1))
        } else if let Some(name) = spec.strip_prefix("suite:") {
            Source::Family(families(name)?, SUITE_SALT, config.families.suite_per_family.max(1))
        } else if let Some((set, cat)) = spec.split_once(':').filter(|(s, _)| *s == "test" || *s == "train") {
            let set = if set == "test" { SetName::Test } else { SetName::Train };
            let category = escape_sim::scenario::Category::parse(cat).ok_or_else(|| {
                value_err(format!("scenes {spec:?}: no category {cat:?} (simple, N, N+C, N+C+S, N+C+S+L)"))
            })?;
            let count = set.count(&config.scenarios);
            let share = (count / 5).max(1);
            let i = escape_sim::scenario::Category::ALL.iter().position(|c| *c == category).unwrap_or(0);
            Source::Set(set, i * share, share)
        } else {
            let path = Path::new(spec);
            if !path.exists() {
                return Err(value_err(format!(
                    "scenes {spec:?}: not family:NAME, suite:NAME, test:CATEGORY, train:CATEGORY, nor a file or folder"
                )));
            }
            let footprint = escape_sim::Footprint::from_config(&config.robot);
            let list = if path.is_dir() {
                escape_sim::scenario::sets::load_dir(path, &footprint).map_err(value_err)?
            } else {
                vec![Scenario::load(path, &footprint).map_err(value_err)?]
            };
            if list.is_empty() {
                return Err(value_err(format!("scenes {spec:?}: no scenario files there")));
            }
            Source::Files(list.into_iter().map(Arc::new).collect())
        };
        Ok(Self { source, config, cache: HashMap::new() })
    }

    fn count(&self) -> usize {
        match &self.source {
            Source::Family(_, _, n) | Source::Set(_, _, n) => *n,
            Source::Files(v) => v.len(),
        }
    }

    /// Scene `i` (0 <= i < count); a family index whose every attempt failed takes the next.
    fn get(&mut self, i: usize) -> PyResult<Arc<Scenario>> {
        if let Source::Files(v) = &self.source {
            return Ok(Arc::clone(&v[i % v.len()]));
        }
        if let Some(s) = self.cache.get(&i) {
            return Ok(Arc::clone(s));
        }
        let c = &self.config;
        let s = match self.source {
            Source::Family(f, salt, n) => {
                let mut found = None;
                for k in 0..n {
                    let idx = (i + k) % n;
                    if let Some(s) =
                        family_member(f, c.families.seed, salt, idx, &c.robot, &c.actions, &c.scenarios)
                            .map_err(value_err)?
                    {
                        found = Some(s);
                        break;
                    }
                }
                found.ok_or_else(|| {
                    PyRuntimeError::new_err(format!("family {}: no scene could be generated", f.as_str()))
                })?
            }
            Source::Set(set, first, _) => {
                generate_member(set, first + i, &c.robot, &c.actions, &c.scenarios).scenario
            }
            Source::Files(_) => unreachable!("handled above"),
        };
        let s = Arc::new(s);
        self.cache.insert(i, Arc::clone(&s));
        Ok(s)
    }
}

/// One robot: its environment, its scenes and the RNG that picks them.
struct Core {
    env: Env,
    spec: Arc<EnvSpec>,
    scenes: Scenes,
    rng: ChaCha8Rng,
    scene: Option<Arc<Scenario>>,
    world: Option<Arc<World>>,
    index: usize,
    last: Option<Observation>,
    done: bool,
}

fn obs_into(o: &Observation, out: &mut Vec<f32>) {
    out.extend_from_slice(&o.lidar);
    out.extend_from_slice(&o.target);
    out.extend_from_slice(&o.mask);
}

fn outcome_str(o: Option<Outcome>) -> Option<&'static str> {
    o.map(|o| match o {
        Outcome::Success => "success",
        Outcome::Collision => "collision",
        Outcome::Stuck => "stuck",
        Outcome::Timeout => "timeout",
    })
}

/// What one step returns, before it becomes Python objects.
struct StepOut {
    reward: f32,
    terminated: bool,
    truncated: bool,
    outcome: Option<&'static str>,
    substeps: u8,
}

impl Core {
    fn new(scenes: &str, seed: u64, config: Arc<Config>) -> PyResult<Self> {
        let spec = EnvSpec::new(config.sim()).map_err(value_err)?;
        let scenes = Scenes::parse(scenes, Arc::clone(&config))?;
        Ok(Self {
            env: Env::new(Arc::clone(&spec), seed),
            spec,
            scenes,
            rng: ChaCha8Rng::seed_from_u64(seed),
            scene: None,
            world: None,
            index: 0,
            last: None,
            done: true,
        })
    }

    /// A new episode: `seed` restarts both RNGs (the scene choice and the sensor noise);
    /// `index` picks the scene instead of the RNG.
    fn reset(&mut self, seed: Option<u64>, index: Option<usize>) -> PyResult<()> {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
            self.env = Env::new(Arc::clone(&self.spec), mix(s));
        }
        let n = self.scenes.count();
        let i = match index {
            Some(i) if i >= n => return Err(value_err(format!("scene index {i}: there are {n}"))),
            Some(i) => i,
            None => self.rng.random_range(0..n),
        };
        let s = self.scenes.get(i)?;
        self.set_scene(s, i)
    }

    fn set_scene(&mut self, s: Arc<Scenario>, index: usize) -> PyResult<()> {
        let world = Arc::new(s.world().map_err(value_err)?);
        let obs = self.env.reset(Arc::clone(&world), s.start, s.target).map_err(value_err)?;
        self.scene = Some(s);
        self.world = Some(world);
        self.index = index;
        self.last = Some(obs);
        self.done = false;
        Ok(())
    }

    fn step(&mut self, action: i64) -> PyResult<StepOut> {
        if self.done {
            return Err(PyRuntimeError::new_err("the episode has ended; call reset() first"));
        }
        let n = self.spec.actions.len();
        let a = usize::try_from(action)
            .ok()
            .filter(|a| *a < n)
            .ok_or_else(|| value_err(format!("action {action}: not in the action set (0..{n})")))?;
        let step = self.env.step(a).map_err(value_err)?;
        self.done = step.terminated || step.truncated;
        let out = StepOut {
            reward: step.reward.total(),
            terminated: step.terminated,
            truncated: step.truncated,
            outcome: outcome_str(step.outcome),
            substeps: step.substeps,
        };
        self.last = Some(step.observation);
        Ok(out)
    }

    fn obs(&self, out: &mut Vec<f32>) {
        if let Some(o) = &self.last {
            obs_into(o, out);
        }
    }

    /// The world from above, `size` x `size` pixels (RGB, row 0 at the top): obstacles dark,
    /// free space light, the robot's footprint blue with its heading, the target green.
    fn render(&self, size: usize) -> Vec<u8> {
        let mut px = vec![235u8; size * size * 3];
        let (Some(scene), Some(world)) = (&self.scene, &self.world) else { return px };
        let (lo, hi): (Vec2, Vec2) = (scene.bounds.min.into(), scene.bounds.max.into());
        let span = (hi - lo).max_element().max(1e-3);
        let res = span / size as f32;
        let robot = self.env.pose();
        let target = self.env.target();
        let fp = &self.spec.footprint;
        let inside = |pose: &Pose, p: Vec2| {
            let q = pose.inverse_transform_point(p);
            fp.contains(q, 0.0)
        };
        for row in 0..size {
            for col in 0..size {
                let p = lo + Vec2::new((col as f32 + 0.5) * res, (size - 1 - row) as f32 * res + 0.5 * res);
                let c: [u8; 3] = if inside(&robot, p) {
                    let q = robot.inverse_transform_point(p);
                    let h = fp.half_box();
                    if q.x > 0.5 * h.x && q.y.abs() < 0.25 * h.y { [250, 250, 250] } else { [40, 90, 220] }
                } else if inside(&target, p) {
                    [70, 190, 90]
                } else if world.point_distance(p) <= 0.5 * res {
                    [45, 45, 50]
                } else {
                    continue;
                };
                px[(row * size + col) * 3..][..3].copy_from_slice(&c);
            }
        }
        px
    }
}

fn config_of(overrides: Vec<String>) -> PyResult<Arc<Config>> {
    Config::load(None, &overrides).map(Arc::new).map_err(|e| value_err(format!("{e:#}")))
}

fn f32_bytes<'py>(py: Python<'py>, v: &[f32]) -> Bound<'py, PyBytes> {
    let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    PyBytes::new(py, &bytes)
}

/// One simulated robot.
#[pyclass(module = "escape_gym._escape", unsendable)]
struct Sim {
    core: Core,
    buf: Vec<f32>,
}

#[pymethods]
impl Sim {
    /// `scenes`: family:NAME, suite:NAME, test:CATEGORY, train:CATEGORY or a path;
    /// `overrides`: config settings as `escape --set` takes them ("lidar.noise_sigma=0.01").
    #[new]
    #[pyo3(signature = (scenes, seed=0, overrides=Vec::new()))]
    fn new(scenes: &str, seed: u64, overrides: Vec<String>) -> PyResult<Self> {
        Ok(Self { core: Core::new(scenes, seed, config_of(overrides)?)?, buf: Vec::new() })
    }

    /// Starts an episode; returns the observation (f32 bytes) and the scene's name and index.
    #[pyo3(signature = (seed=None, index=None))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seed: Option<u64>,
        index: Option<usize>,
    ) -> PyResult<(Bound<'py, PyBytes>, Bound<'py, PyDict>)> {
        self.core.reset(seed, index)?;
        self.buf.clear();
        self.core.obs(&mut self.buf);
        let info = PyDict::new(py);
        info.set_item("scene", self.core.scene.as_ref().map(|s| s.name.clone()))?;
        info.set_item("scene_index", self.core.index)?;
        Ok((f32_bytes(py, &self.buf), info))
    }

    /// One control interval: (observation, reward, terminated, truncated, outcome, substeps).
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: i64,
    ) -> PyResult<(Bound<'py, PyBytes>, f32, bool, bool, Option<&'static str>, u8)> {
        let s = self.core.step(action)?;
        self.buf.clear();
        self.core.obs(&mut self.buf);
        Ok((f32_bytes(py, &self.buf), s.reward, s.terminated, s.truncated, s.outcome, s.substeps))
    }

    /// Drives the episode of `scenario` (a scenario's JSON, as `escape scenarios` writes).
    fn reset_to_scenario<'py>(&mut self, py: Python<'py>, json: &str) -> PyResult<Bound<'py, PyBytes>> {
        let fp = escape_sim::Footprint::from_config(&self.core.scenes.config.robot);
        let s = Scenario::from_json(json, "<python>", &fp).map_err(value_err)?;
        self.core.set_scene(Arc::new(s), usize::MAX)?;
        self.buf.clear();
        self.core.obs(&mut self.buf);
        Ok(f32_bytes(py, &self.buf))
    }

    /// The current scene as JSON (a scenario file).
    fn scenario_json(&self) -> Option<String> {
        self.core.scene.as_ref().map(|s| s.to_json())
    }

    /// RGB bytes, size x size x 3.
    #[pyo3(signature = (size=256))]
    fn render<'py>(&self, py: Python<'py>, size: usize) -> PyResult<Bound<'py, PyBytes>> {
        if !(16..=4096).contains(&size) {
            return Err(value_err(format!("render size {size}: must be within 16..=4096")));
        }
        Ok(PyBytes::new(py, &self.core.render(size)))
    }

    /// Robot pose and target pose in the world frame: ((x, y, theta), (x, y, theta)).
    fn poses(&self) -> ((f32, f32, f32), (f32, f32, f32)) {
        let (p, t) = (self.core.env.pose(), self.core.env.target());
        ((p.x, p.y, p.theta), (t.x, t.y, t.theta))
    }

    #[getter]
    fn beams(&self) -> usize {
        self.core.spec.lidar.beams()
    }

    #[getter]
    fn actions(&self) -> usize {
        self.core.spec.actions.len()
    }

    #[getter]
    fn observation_len(&self) -> usize {
        self.core.spec.observation_len()
    }

    #[getter]
    fn scene_count(&self) -> usize {
        self.core.scenes.count()
    }

    #[getter]
    fn max_steps(&self) -> u32 {
        self.core.spec.config.episode.max_steps
    }

    /// The action table: (angular_z rad/s, linear_x m/s) per action, and the interval (s).
    fn action_table(&self) -> (Vec<(f32, f32)>, f32) {
        let a = &self.core.spec.actions;
        (a.actions().iter().map(|x| (x.w, x.v)).collect(), a.dt())
    }
}

/// Steps `cores` with `actions` (a finished episode is reset instead: reward 0), returning
/// each robot's observation and step.
fn step_chunk(cores: &mut [Core], actions: &[i64]) -> PyResult<Vec<(Vec<f32>, StepOut)>> {
    let mut out = Vec::with_capacity(cores.len());
    for (c, &a) in cores.iter_mut().zip(actions) {
        let s = if c.done {
            c.reset(None, None)?;
            StepOut { reward: 0.0, terminated: false, truncated: false, outcome: None, substeps: 0 }
        } else {
            c.step(a)?
        };
        let mut o = Vec::new();
        c.obs(&mut o);
        out.push((o, s));
    }
    Ok(out)
}

/// `n` robots stepped together (the GIL released while they step), each with its own scene
/// RNG seeded from (seed, its index). An episode that ends is reset on the next `step`
/// (Gymnasium's next-step autoreset): that step's action is ignored, its reward is 0.
#[pyclass(module = "escape_gym._escape", unsendable)]
struct VecSim {
    cores: Vec<Core>,
    /// Threads a step uses (the robots split between them).
    threads: usize,
}

#[pymethods]
impl VecSim {
    /// `threads`: how many threads a step uses (1, the default: the calling one; 0: one per
    /// core). Each step spawns them (scoped), which pays off only when a step is long: many
    /// robots per call.
    #[new]
    #[pyo3(signature = (n, scenes, seed=0, overrides=Vec::new(), threads=1))]
    fn new(n: usize, scenes: &str, seed: u64, overrides: Vec<String>, threads: usize) -> PyResult<Self> {
        if n == 0 {
            return Err(value_err("n: at least one environment"));
        }
        let threads =
            if threads == 0 { std::thread::available_parallelism().map_or(1, |t| t.get()) } else { threads };
        let config = config_of(overrides)?;
        let cores = (0..n)
            .map(|i| Core::new(scenes, mix(seed ^ (i as u64) << 32), Arc::clone(&config)))
            .collect::<PyResult<_>>()?;
        Ok(Self { cores, threads: threads.min(n) })
    }

    /// Resets every environment (with `seed`: environment i from seed + i); returns the
    /// observations [n x observation_len] as f32 bytes.
    #[pyo3(signature = (seed=None))]
    fn reset<'py>(&mut self, py: Python<'py>, seed: Option<u64>) -> PyResult<Bound<'py, PyBytes>> {
        let mut out = Vec::new();
        for (i, c) in self.cores.iter_mut().enumerate() {
            c.reset(seed.map(|s| s.wrapping_add(i as u64)), None)?;
            c.obs(&mut out);
        }
        Ok(f32_bytes(py, &out))
    }

    /// One interval of every environment: (observations, rewards, terminated, truncated,
    /// outcomes); rewards as f32 bytes, the flags as lists.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: Vec<i64>,
    ) -> PyResult<(Bound<'py, PyBytes>, Bound<'py, PyBytes>, Vec<bool>, Vec<bool>, Vec<Option<&'static str>>)>
    {
        if actions.len() != self.cores.len() {
            return Err(value_err(format!(
                "{} actions for {} environments",
                actions.len(),
                self.cores.len()
            )));
        }
        let cores = &mut self.cores;
        let threads = self.threads;
        let result = py.detach(move || -> PyResult<_> {
            // The robots are independent: chunks of them step on their own threads (the
            // result does not depend on how they are split).
            let n = cores.len();
            let chunk = n.div_ceil(threads.clamp(1, n));
            let parts: Vec<PyResult<Vec<(Vec<f32>, StepOut)>>> = if chunk >= n {
                vec![step_chunk(cores, &actions)]
            } else {
                std::thread::scope(|scope| {
                    let handles: Vec<_> = cores
                        .chunks_mut(chunk)
                        .zip(actions.chunks(chunk))
                        .map(|(cs, acts)| scope.spawn(move || step_chunk(cs, acts)))
                        .collect();
                    handles
                        .into_iter()
                        .map(|h| {
                            h.join().unwrap_or_else(|_| {
                                Err(PyRuntimeError::new_err("a simulator thread panicked"))
                            })
                        })
                        .collect()
                })
            };
            let (mut obs, mut rew) = (Vec::new(), Vec::with_capacity(n));
            let (mut term, mut trunc, mut outc) =
                (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
            for part in parts {
                for (o, s) in part? {
                    obs.extend_from_slice(&o);
                    rew.push(s.reward);
                    term.push(s.terminated);
                    trunc.push(s.truncated);
                    outc.push(s.outcome);
                }
            }
            Ok((obs, rew, term, trunc, outc))
        })?;
        let (obs, rew, term, trunc, outc) = result;
        Ok((f32_bytes(py, &obs), f32_bytes(py, &rew), term, trunc, outc))
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.cores.len()
    }
}

#[pymodule]
fn _escape(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Sim>()?;
    m.add_class::<VecSim>()?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
