//! Trained policies as evaluation methods: [`PolicyMethod`] (greedy or sampled), the
//! weights file with the network config beside it ([`load_policy`]), and the evaluation of
//! one set of weights that training ([`eval_set`]) and `escape eval --follow`
//! ([`eval_weights`]) run, on one shared runner ([`run_weights`]).

use crate::episodes::episodes;
use crate::method::Method;
use crate::run::{Base, EpisodeResult, EpisodeTrace, Specs, Workload, evaluate};
use anyhow::{Context, Result};
use escape_config::Config;
use escape_sim::{ActionSet, Footprint};
use std::sync::{Arc, Mutex};

/// A trained actor as an evaluation method, on the observation alone: greedy, or (with
/// `sample`) drawing from its distribution with an RNG seeded by the episode.
pub struct PolicyMethod {
    name: String,
    policy: Arc<escape_policy::inference::Policy>,
    /// Sampling temperature; None: greedy.
    sample: Option<f32>,
    rng: rand_chacha::ChaCha8Rng,
}

impl PolicyMethod {
    pub fn new(name: String, policy: Arc<escape_policy::inference::Policy>, sample: Option<f32>) -> Self {
        Self { name, policy, sample, rng: rand::SeedableRng::seed_from_u64(0) }
    }
}

impl Method for PolicyMethod {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn begin(&mut self, ctx: &crate::method::EpisodeContext<'_>) -> Option<bool> {
        use rand::SeedableRng;
        self.rng = rand_chacha::ChaCha8Rng::seed_from_u64(ctx.seed ^ 0x5a3d_1e2f);
        None
    }

    fn act(&mut self, _env: &escape_sim::Env, o: &escape_sim::Observation) -> usize {
        let t = self.sample.unwrap_or(1.0);
        let rng = self.sample.is_some().then_some(&mut self.rng);
        self.policy
            .act_batch_tempered(&o.lidar, &o.target, &o.mask, 1, rng, t)
            .map(|d| d[0].action)
            .unwrap_or(0)
    }

    fn enforce_mask(&self) -> bool {
        self.policy.config.masking
    }
}

/// The actor weights at `path` as a policy, its network config from the run's `config.toml`
/// beside the weights when there is one (see [`escape_config::policy_beside`]), so that runs
/// of different methods are evaluated in one table; otherwise from the config in effect.
pub fn load_policy(path: &std::path::Path, config: &Config) -> Result<escape_policy::inference::Policy> {
    let sidecar = escape_config::policy_beside(path, config)?;
    let shape = escape_config::shape_of(config);
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let policy_config = sidecar.as_ref().map_or_else(|| config.policy.clone(), |(p, _)| p.clone());
    let (policy, _version) = escape_policy::inference::Policy::from_weights(&bytes, policy_config, shape)
        .with_context(|| match &sidecar {
            Some((_, file)) => format!("{} (network config from {})", path.display(), file.display()),
            None => format!(
                "{} (network config from the config in effect; no config.toml beside it)",
                path.display()
            ),
        })?;
    Ok(policy)
}

/// What a quick evaluation of one set of weights gives.
#[derive(Debug, Clone, PartialEq)]
pub struct QuickEval {
    pub version: u64,
    /// Greedy success per category, in Table I's order.
    pub rates: Vec<f64>,
    /// Greedy SPL over every episode with a reference path ([`crate::efficiency`]).
    pub spl: Option<f64>,
}

impl QuickEval {
    /// The mean of the per-category rates (the categories have equal episode counts).
    pub fn total(&self) -> f64 {
        self.rates.iter().sum::<f64>() / self.rates.len().max(1) as f64
    }
}

/// Greedy success per category (Table I's order) and SPL of actor weights `bytes`, and
/// their version.
/// With `mcap`, the first episode of each category is logged to `<mcap>/v<version>.mcap`
/// (Foxglove), so that a follower leaves a log per evaluated version.
pub fn eval_weights(
    config: &Config,
    policy: &escape_policy::PolicyConfig,
    bytes: &[u8],
    per_category: usize,
    threads: usize,
    mcap: Option<&std::path::Path>,
) -> Result<QuickEval> {
    let traces: Mutex<Vec<EpisodeTrace>> = Mutex::new(Vec::new());
    let traced = |i: usize| mcap.is_some() && i.is_multiple_of(per_category.max(1));
    let keep = |_: &EpisodeResult, t: Option<EpisodeTrace>| {
        if let Some(t) = t {
            traces.lock().unwrap_or_else(|p| p.into_inner()).push(t);
        }
    };
    let (version, test, results) =
        run_weights(config, policy, bytes, None, per_category, None, Base::Masked, threads, &traced, &keep)?;
    if let Some(dir) = mcap {
        let mut traces = traces.into_inner().unwrap_or_else(|p| p.into_inner());
        traces.sort_by_key(|t| t.result.episode);
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join(format!("v{version}.mcap"));
        let footprint = Footprint::from_config(&config.robot);
        crate::mcap_log::write_episodes(&path, &test, &traces, &footprint, &config.sim())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let rates = escape_sim::scenario::Category::ALL
        .iter()
        .map(|c| success_rate(results.iter().filter(|r| test[r.scenario].category == Some(*c))))
        .collect();
    let spl = crate::report::summarize("policy", &results).spl;
    Ok(QuickEval { version, rates, spl })
}

/// A table column of a trained policy: its name, the policy, its temperature (None = greedy).
pub type Column = (String, Arc<escape_policy::inference::Policy>, Option<f32>);

/// The columns of trained policies in a table: for each weights file (named by its run's
/// folder), `policy:RUN` when `greedy`, and `sampled:RUN` / `sampled@T:RUN` for each
/// temperature of `sampled`; each with the policy and its temperature (None = greedy).
pub fn columns(
    config: &Config,
    checkpoints: &[std::path::PathBuf],
    greedy: bool,
    sampled: Option<&[f32]>,
) -> Result<Vec<Column>> {
    let mut out = Vec::new();
    for p in checkpoints {
        let run = p
            .parent()
            .and_then(|d| d.file_name())
            .map_or_else(|| p.display().to_string(), |d| d.to_string_lossy().into_owned());
        let policy = Arc::new(load_policy(p, config)?);
        let mut modes: Vec<Option<f32>> = Vec::new();
        if greedy {
            modes.push(None);
        }
        for &t in sampled.unwrap_or(&[]) {
            if !(t.is_finite() && t > 0.0) {
                anyhow::bail!("--temperature {t}: each temperature must be finite and above 0");
            }
            modes.push(Some(t));
        }
        for t in modes {
            let name = match t {
                None => format!("policy:{run}"),
                Some(1.0) => format!("sampled:{run}"),
                Some(t) => format!("sampled@{t}:{run}"),
            };
            out.push((name, Arc::clone(&policy), t));
        }
    }
    Ok(out)
}

/// What an evaluation of one set of weights on a scenario set gives.
#[derive(Debug, Clone, PartialEq)]
pub struct SetEval {
    pub version: u64,
    /// Success per group of the set ([`crate::episodes::groups`]: a family, a category).
    pub groups: Vec<(String, f64)>,
    /// Success over every episode.
    pub success: f64,
    /// SPL over every episode with a reference path ([`crate::efficiency`]).
    pub spl: Option<f64>,
    pub episodes: usize,
}

/// The promotion gate's score of actor weights `bytes` on its episodes ([`crate::gate`]),
/// with the set's fingerprint.
pub fn gate_score(
    config: &Config,
    policy: &escape_policy::PolicyConfig,
    bytes: &[u8],
    set: &crate::gate::Episodes,
    threads: usize,
) -> Result<(crate::gate::Score, String)> {
    let (version, test, results) = run_weights(
        config,
        policy,
        bytes,
        Some(&set.scenes),
        set.per_group,
        Some(set.temperature),
        set.base,
        threads,
        &|_| false,
        &|_, _| {},
    )?;
    let collisions =
        results.iter().filter(|r| r.outcome == Some(escape_sim::reward::Outcome::Collision)).count();
    let score = crate::gate::Score {
        version,
        success: success_rate(results.iter()),
        spl: crate::report::summarize("policy", &results).spl,
        collisions,
        episodes: results.len(),
    };
    let name = format!(
        "{}, sampled at T={}, lidar profile {}, on {}",
        crate::gate::fingerprint(&test, set.per_group, config.eval.seed),
        set.temperature,
        config.lidar.profile.as_str(),
        set.base
    );
    Ok((score, name))
}

/// Actor weights `bytes` on `per_group` episodes per group of the scenario files under
/// `dir` (the test set when None), greedy or sampled at `sample`, on `threads` threads —
/// what `escape train --eval-scenarios` runs periodically, and the same numbers
/// `escape eval --scenarios DIR --per-category N` gives for these weights.
pub fn eval_set(
    config: &Config,
    policy: &escape_policy::PolicyConfig,
    bytes: &[u8],
    dir: Option<&std::path::Path>,
    per_group: usize,
    sample: Option<f32>,
    threads: usize,
) -> Result<SetEval> {
    let (version, test, results) = run_weights(
        config,
        policy,
        bytes,
        dir,
        per_group,
        sample,
        Base::Masked,
        threads,
        &|_| false,
        &|_, _| {},
    )?;
    let groups = crate::episodes::groups(&test)
        .into_iter()
        .map(|g| {
            let rate =
                success_rate(results.iter().filter(|r| crate::episodes::group_of(&test[r.scenario]) == g));
            (g, rate)
        })
        .collect();
    let success = success_rate(results.iter());
    let spl = crate::report::summarize("policy", &results).spl;
    Ok(SetEval { version, groups, success, spl, episodes: results.len() })
}

/// The share of `results` that succeeded (0 for none).
fn success_rate<'a>(results: impl Iterator<Item = &'a EpisodeResult>) -> f64 {
    let (mut n, mut ok) = (0usize, 0usize);
    for r in results {
        n += 1;
        ok += r.success() as usize;
    }
    ok as f64 / n.max(1) as f64
}

/// The one runner of an evaluation of actor weights `bytes`: `per_group` episodes per group
/// of the scenario files under `dir` (the test set when None), greedy or sampled at
/// `sample`, on `base`, on `threads` threads (the results do not depend on them), each result with
/// its reference path attached for SPL; `traced` and `keep` as in [`evaluate`]. The
/// weights' version, the scenario set and the results in episode order.
#[allow(clippy::too_many_arguments)]
fn run_weights(
    config: &Config,
    policy: &escape_policy::PolicyConfig,
    bytes: &[u8],
    dir: Option<&std::path::Path>,
    per_group: usize,
    sample: Option<f32>,
    base: Base,
    threads: usize,
    traced: &(dyn Fn(usize) -> bool + Sync),
    keep: &(dyn Fn(&EpisodeResult, Option<EpisodeTrace>) + Sync),
) -> Result<(u64, Vec<escape_sim::scenario::Scenario>, Vec<EpisodeResult>)> {
    let actions = ActionSet::new(&config.robot, &config.actions);
    let footprint = Footprint::from_config(&config.robot);
    let shape = escape_config::shape_of(config);
    let (p, version) = escape_policy::inference::Policy::from_weights(bytes, policy.clone(), shape)?;
    let p = Arc::new(p);
    let (test, worlds) = crate::episodes::test_set(config, dir, threads)?;
    let eps = episodes(&test, per_group, config.eval.seed, &actions, &footprint);
    let specs = Specs::new(&config.sim())?.with_base(base);
    let make = || -> Box<dyn Method> { Box::new(PolicyMethod::new("policy".into(), Arc::clone(&p), sample)) };
    let work = Workload { specs: &specs, test: &test, worlds: &worlds, episodes: &eps };
    let mut results = evaluate(&make, &work, threads, traced, keep);
    let step_length = config.robot.v_max * config.actions.dt;
    let refs = crate::efficiency::references(&test, &worlds, &eps, &footprint, step_length, threads);
    crate::efficiency::attach(&mut results, &refs);
    Ok((version, test, results))
}

/// How `escape eval` runs trained policies.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum PolicyMode {
    Greedy,
    Sample,
    Both,
}

impl PolicyMode {
    /// [`columns`] of `checkpoints` in this mode: greedy, sampled at each of `temperatures`,
    /// or both.
    pub fn columns(
        self,
        config: &escape_config::Config,
        checkpoints: &[std::path::PathBuf],
        temperatures: &[f32],
    ) -> Result<Vec<Column>> {
        let greedy = matches!(self, PolicyMode::Greedy | PolicyMode::Both);
        let sampled = matches!(self, PolicyMode::Sample | PolicyMode::Both).then_some(temperatures);
        columns(config, checkpoints, greedy, sampled)
    }
}
