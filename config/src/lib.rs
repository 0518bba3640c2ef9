//! The one configuration file of `escape`: the embedded default (`config/default.toml`),
//! a user's file on top of it, and `--set key=value` overrides on top of that. Every
//! subcommand reads it the same way.

use anyhow::{Context, Result, anyhow, bail};
use escape_policy::{ObservationShape, PolicyConfig};
use escape_sim::SimConfig;
use escape_sim::config as sim;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The default configuration, as shipped. `escape config show` prints it.
pub const DEFAULT_TOML: &str = include_str!("../default.toml");

/// The whole configuration: one field per section of the file. The simulator's sections
/// are those of [`SimConfig`]; the crates that come later add theirs here.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub robot: sim::RobotConfig,
    pub lidar: sim::LidarConfig,
    pub actions: sim::ActionsConfig,
    pub mask: sim::MaskConfig,
    pub observation: sim::ObservationConfig,
    pub reward: sim::RewardConfig,
    pub episode: sim::EpisodeConfig,
    pub scenarios: sim::ScenarioConfig,
    pub families: sim::FamiliesConfig,
    pub randomise: escape_sim::randomise::RandomiseConfig,
    pub guide: escape_sim::planning::guide::GuideConfig,
    pub eval: EvalConfig,
    pub policy: escape_policy::PolicyConfig,
    pub replay: ReplayConfig,
    pub learner: LearnerConfig,
    pub actor: ActorConfig,
    pub ppo: escape_policy::PpoConfig,
    pub security: SecurityConfig,
    pub server: ServerConfig,
}

/// `[security]`: TLS and bearer tokens of every server and client of a process (the global
/// `--token-file` and `--tls-*` flags and their environment variables win over these). An
/// empty path is none. docs/DISTRIBUTED.md, "Security".
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SecurityConfig {
    pub token_file: String,
    pub tls_cert: String,
    pub tls_key: String,
    pub tls_ca: String,
    pub tls_client_ca: String,
}

/// `[eval]`: the evaluator's knobs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Seed of the evaluation episodes (start/target perturbations, sensor noise, planners).
    pub seed: u64,
    /// Episodes per category (Table I uses 200; Table II is all of them, 1,000).
    pub per_category: usize,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self { seed: 7, per_category: 200 }
    }
}

/// `[replay]`: owned by the replay (`escape_replay::ReplayConfig`, a comment per field).
pub use escape_replay::ReplayConfig;

/// `[learner]`: the learner (every run of `escape_learner::learning::Learning`: the
/// services' learner and `escape train --in-process`). It is composed here rather than
/// in escape-learner, as `[actor]` is rather than in escape-actor: both role crates link
/// gRPC, and the evaluator, which reads this config, links no gRPC (ARCHITECTURE.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// Updates between weight broadcasts.
    pub publish_every: u64,
    /// Seconds between checkpoints (one is also written on shutdown).
    pub checkpoint_every_s: u64,
    /// Batches sampled ahead while the update computes.
    pub prefetch: usize,
    /// Non-finite updates in a row (each skipped, the last good parameters kept) before the
    /// learner stops; 0 = never.
    pub max_skipped_updates: u64,
    /// Where the SAC update runs: `cpu` (burn's flex backend, always built), or `cuda`,
    /// `wgpu`, `vulkan` in a binary built with that cargo feature (escape_policy::device).
    /// Weights and checkpoints are the same files whatever the device.
    pub device: String,
    /// On the CPU, compute the SAC update with the hand-written network passes
    /// (`escape_policy::sac::fused`) where they cover the network (ReLU, no dropout);
    /// false: burn's autodiff, the reference they are tested against. The same update to
    /// float rounding either way.
    pub fused: bool,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            publish_every: 20,
            checkpoint_every_s: 300,
            prefetch: 4,
            max_skipped_updates: 100,
            device: "cpu".into(),
            fused: true,
        }
    }
}

/// The most transitions one insert or sample request may hold (`replay.max_insert_batch`,
/// `replay.max_sample_batch`, `policy.batch`): 65,536 transitions of the default
/// observation are about 130 MB in one message.
pub const MAX_REQUEST_TRANSITIONS: u64 = 65_536;
/// The most transitions a table may hold (`replay.capacity`, `replay.min_size`).
pub const MAX_CAPACITY: u64 = 50_000_000;

/// `[server]`: the limits every gRPC server of the project keeps (replay, learner, serve,
/// the evaluator's status), so that clients that never read, never speak or never leave
/// cannot exhaust it. Read once at start.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServerConfig {
    /// Connections open at once; one more is closed as it is accepted (logged, counted in
    /// `refused_connections`).
    pub max_connections: usize,
    /// Concurrent gRPC streams (calls) on one connection (HTTP/2 SETTINGS_MAX_CONCURRENT_STREAMS).
    pub max_streams_per_connection: u32,
    /// Weights streams (`WatchWeights`) the learner serves at once; one more is answered
    /// RESOURCE_EXHAUSTED (counted in `refused_watchers`). Each may hold one encoded copy
    /// of the weights its client has not read yet.
    pub max_watchers: usize,
    /// Seconds a connection may go with nothing read from it before it is closed (counted in
    /// `idle_connections_closed`); a live client always answers the keepalive pings, so only
    /// a peer that went silent is cut off. 0 = never.
    pub idle_timeout_s: u64,
    /// Seconds between HTTP/2 keepalive pings to each client (a client that does not answer
    /// within as long again is dropped); 0 = none.
    pub keepalive_s: u64,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            max_connections: 1024,
            max_streams_per_connection: 256,
            max_watchers: 256,
            idle_timeout_s: 120,
            keepalive_s: 30,
        }
    }
}

/// `[actor]`: each actor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorConfig {
    /// Environments an actor steps together (one batched inference per step).
    pub envs: usize,
    /// Transitions in one insert request to the replay.
    pub send_batch: usize,
    /// Insert requests in flight, not yet acknowledged, before the actor waits (its
    /// backpressure: the replay's rate limiter holds acknowledgements back).
    pub max_unacked: usize,
    /// The probability that an episode starts with the A* guide leading, at weights version 0
    /// (the methods with guidance: `ours`, `sac-hy`).
    pub guide_start: f64,
    /// ... and after `guide_anneal_updates` (linear in between).
    pub guide_end: f64,
    /// Weights versions (updates) over which the guide's probability anneals; 0 = `guide_end`
    /// from the start.
    pub guide_anneal_updates: u64,
}

impl Default for ActorConfig {
    fn default() -> Self {
        Self {
            envs: 8,
            send_batch: 64,
            max_unacked: 64,
            guide_start: 0.5,
            guide_end: 0.1,
            guide_anneal_updates: 60_000,
        }
    }
}

impl ActorConfig {
    /// Probability that an episode starts guided, at learner version `version`.
    pub fn guide_probability(&self, version: u64) -> f64 {
        let f = if self.guide_anneal_updates == 0 {
            1.0
        } else {
            (version as f64 / self.guide_anneal_updates as f64).min(1.0)
        };
        self.guide_start + (self.guide_end - self.guide_start) * f
    }
}

impl Config {
    /// The rows one PPO update of the distributed learner takes from the replay's queue:
    /// `ppo.rollout` steps of `actor.envs` environments (one actor's rollout of
    /// `escape train --method ppo`), in one sample request.
    pub fn queue_rows(&self) -> u64 {
        (self.ppo.rollout as u64).saturating_mul(self.actor.envs as u64)
    }

    /// The largest sample the learner asks the replay for: `policy.batch`, or with
    /// `replay.queue` one PPO update's rows ([`Config::queue_rows`]).
    pub fn sample_batch(&self) -> u64 {
        if self.replay.queue { self.queue_rows() } else { self.policy.batch as u64 }
    }

    /// The default, overlaid with the file at `path` (if any), then with `overrides`
    /// (`section.key=value`, the value in TOML syntax; a bare word is a string), then
    /// validated. Errors name the file, the key and what was wrong.
    pub fn load(path: Option<&Path>, overrides: &[String]) -> Result<Self> {
        let text = path
            .map(|p| {
                std::fs::read_to_string(p).with_context(|| format!("reading config file {}", p.display()))
            })
            .transpose()?;
        let name = path.map(|p| p.display().to_string());
        Self::load_text(name.as_deref().zip(text.as_deref()), overrides)
    }

    /// As [`Config::load`], the file given as (name, text): a run config embedded in the
    /// binary reads the same way as one on disk.
    #[expect(clippy::expect_used, reason = "the embedded default config is tested to parse")]
    pub fn load_text(file: Option<(&str, &str)>, overrides: &[String]) -> Result<Self> {
        let mut table: toml::Table = DEFAULT_TOML.parse().expect("the embedded default config parses");
        if let Some((name, text)) = file {
            // Parsed on its own first, so that a wrong key or type is reported at its line in
            // the user's file (every field has a default, so a partial file is complete).
            toml::from_str::<Config>(text).map_err(|e| anyhow!("config file {name}: {e}"))?;
            let user: toml::Table = text.parse().map_err(|e| anyhow!("config file {name}: {e}"))?;
            merge(&mut table, user);
        }
        let path = file.map(|(name, _)| name);
        for o in overrides {
            let (key, value) = o.split_once('=').ok_or_else(|| {
                anyhow!("--set {o:?}: expected section.key=value, e.g. --set robot.v_max=0.25")
            })?;
            set_path(&mut table, key.trim(), parse_value(value.trim()))
                .with_context(|| format!("--set {o:?}"))?;
        }
        let source = path.map_or_else(|| "the default config".to_string(), |p| format!("config file {p}"));
        let merged = toml::to_string(&table).with_context(|| format!("--set {overrides:?}"))?;
        let config: Config = toml::from_str(&merged)
            .map_err(|e| anyhow!("{e}"))
            .with_context(|| format!("in {source} with {} --set override(s)", overrides.len()))?;
        let context = || format!("in {source} with {} --set override(s)", overrides.len());
        config.sim().validate().with_context(context)?;
        config.scenarios.validate().with_context(context)?;
        config.families.validate().with_context(context)?;
        config.validate_rest().with_context(context)?;
        Ok(config)
    }

    /// The checks of the sections above the simulator's (guide, policy, replay, learner,
    /// actor, ...): for a config changed in code after [`Config::load`].
    pub fn validate_rest(&self) -> Result<()> {
        self.randomise.validate(&self.sim()).map_err(|e| anyhow!("invalid config: {e}"))?;
        let g = &self.guide;
        for (name, v) in [
            ("guide.inflation", g.inflation),
            ("guide.cell", g.cell),
            ("guide.reach", g.reach),
            ("guide.rotate_threshold", g.rotate_threshold),
        ] {
            if !(v.is_finite() && v > 0.0) {
                bail!("invalid config: {name} must be a finite number > 0 (got {v})");
            }
        }
        self.policy.validate()?;
        self.ppo.validate()?;
        if self.eval.per_category == 0 {
            bail!("invalid config: eval.per_category must be at least 1 (got 0)");
        }
        let r = &self.replay;
        if r.capacity == 0 {
            bail!("invalid config: replay.capacity must be at least 1 (got 0)");
        }
        if !(r.priority_exponent.is_finite() && r.priority_exponent >= 0.0) {
            bail!(
                "invalid config: replay.priority_exponent must be a finite number >= 0 (got {})",
                r.priority_exponent
            );
        }
        if !(r.error_buffer.is_finite() && r.error_buffer >= 0.0) {
            bail!(
                "invalid config: replay.error_buffer must be a finite number >= 0 (got {})",
                r.error_buffer
            );
        }
        if r.max_insert_batch == 0 {
            bail!("invalid config: replay.max_insert_batch must be at least 1 (got 0)");
        }
        // Upper bounds: a request's size is what the server allocates for it, so a bound
        // past what a machine holds turns one request into an out-of-memory abort.
        for (name, v, max) in [
            ("replay.capacity", r.capacity as u64, MAX_CAPACITY),
            ("replay.max_insert_batch", r.max_insert_batch as u64, MAX_REQUEST_TRANSITIONS),
            ("replay.max_sample_batch", r.max_sample_batch, MAX_REQUEST_TRANSITIONS),
            ("replay.min_size", r.min_size, MAX_CAPACITY),
            ("policy.batch", self.policy.batch as u64, MAX_REQUEST_TRANSITIONS),
            ("learner.prefetch", self.learner.prefetch as u64, 64),
            ("actor.envs", self.actor.envs as u64, 4096),
            ("actor.max_unacked", self.actor.max_unacked as u64, 1024),
            ("server.max_connections", self.server.max_connections as u64, 65_536),
            ("server.max_streams_per_connection", self.server.max_streams_per_connection as u64, 65_536),
            ("server.max_watchers", self.server.max_watchers as u64, 65_536),
            ("server.idle_timeout_s", self.server.idle_timeout_s, 86_400),
            ("server.keepalive_s", self.server.keepalive_s, 3_600),
        ] {
            if v > max {
                bail!("invalid config: {name} is {v}, at most {max}");
            }
        }
        let sv = &self.server;
        if sv.max_connections == 0 || sv.max_streams_per_connection == 0 || sv.max_watchers == 0 {
            bail!(
                "invalid config: server.max_connections, server.max_streams_per_connection and server.max_watchers \
                 must be at least 1"
            );
        }
        if r.max_sample_batch < self.policy.batch as u64 {
            bail!(
                "invalid config: replay.max_sample_batch ({}) is less than the learner's batch (policy.batch = {})",
                r.max_sample_batch,
                self.policy.batch
            );
        }
        // The rate limiter checks itself (deadlock, min_size, ratio) with the learner's batch
        // (a queue: with the rows of one PPO update, which the learner asks for at once).
        if r.queue && r.prioritized {
            bail!(
                "invalid config: replay.queue samples in insertion order; replay.prioritized does not apply (set it false)"
            );
        }
        let batch = self.sample_batch();
        if r.queue && batch > r.max_sample_batch {
            bail!(
                "invalid config: a PPO update takes ppo.rollout x actor.envs = {batch} rows from the queue in one \
                 request, more than replay.max_sample_batch ({})",
                r.max_sample_batch
            );
        }
        escape_replay::limiter::RateLimiter::of(r, batch).map_err(|e| anyhow!("invalid config: {e}"))?;
        if self.learner.publish_every == 0 || self.learner.prefetch == 0 {
            bail!("invalid config: learner.publish_every and learner.prefetch must be at least 1");
        }
        let a = &self.actor;
        if a.envs == 0 || a.send_batch == 0 || a.max_unacked == 0 {
            bail!("invalid config: actor.envs, actor.send_batch and actor.max_unacked must be at least 1");
        }
        if a.send_batch > r.max_insert_batch {
            bail!(
                "invalid config: actor.send_batch ({}) is more than replay.max_insert_batch ({})",
                a.send_batch,
                r.max_insert_batch
            );
        }
        for (name, p) in [("actor.guide_start", a.guide_start), ("actor.guide_end", a.guide_end)] {
            if !(0.0..=1.0).contains(&p) {
                bail!("invalid config: {name} must be a probability in [0, 1] (got {p})");
            }
        }
        Ok(())
    }

    /// The simulator's sections.
    pub fn sim(&self) -> SimConfig {
        SimConfig {
            robot: self.robot.clone(),
            lidar: self.lidar.clone(),
            actions: self.actions.clone(),
            mask: self.mask.clone(),
            observation: self.observation.clone(),
            reward: self.reward.clone(),
            episode: self.episode.clone(),
        }
    }

    /// The configuration as TOML.
    #[expect(clippy::expect_used, reason = "every config field serialises to TOML")]
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("the config serialises")
    }

    /// A training run's `config.toml`: this config with `policy` (the network the method
    /// trains, e.g. without the mask token for `sac`) in `[policy]`, so that `escape eval` and
    /// `escape serve` rebuild that network from the file alone.
    pub fn run_toml(&self, method: &str, policy: escape_policy::PolicyConfig) -> String {
        let run = Config { policy, ..self.clone() };
        format!(
            "# written by `escape train --method {method}`; [policy] is the network it trains\n{}",
            run.to_toml()
        )
    }
}

/// Overlays `top` onto `base`, table by table.
fn merge(base: &mut toml::Table, top: toml::Table) {
    for (k, v) in top {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(t)) => merge(b, t),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

fn parse_value(s: &str) -> toml::Value {
    format!("v = {s}")
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(s.to_string()))
}

fn set_path(table: &mut toml::Table, key: &str, value: toml::Value) -> Result<()> {
    let parts: Vec<&str> = key.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        bail!("key {key:?} has an empty part");
    }
    let Some((last, sections)) = parts.split_last() else {
        bail!("key {key:?} is empty");
    };
    let mut t = table;
    for s in sections {
        t = t
            .entry(s.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .ok_or_else(|| anyhow!("{s} is a value, not a section"))?;
    }
    t.insert(last.to_string(), value);
    Ok(())
}

/// The replay server's options from `[replay]` (the table's layout from the simulator's
/// shape, the limiter's batch from `[policy]`), with its checkpoint path and seed.
pub fn replay_options(
    config: &Config,
    checkpoint: Option<std::path::PathBuf>,
    seed: u64,
) -> Result<escape_replay::ReplayOptions> {
    let shape = shape_of(config);
    Ok(escape_replay::ReplayOptions {
        config: config.replay.clone(),
        layout: escape_replay::table::Layout { beams: shape.beams, actions: shape.actions },
        batch: config.sample_batch(),
        checkpoint,
        seed,
        bounds: field_bounds(config),
    })
}

/// What a transition's numbers can be in a run of `config`: one step's reward at most every
/// reward term at its largest (the robot moving twice v_max x dt towards the target, the
/// whole IoU gained, the largest terminal reward), and the target's distance within the
/// largest scene a scenario may have (a square of [`escape_sim::scenario::MAX_BOUNDS_SIDE`]).
pub fn field_bounds(config: &Config) -> escape_replay::FieldBounds {
    let w = &config.reward;
    let step = 2.0 * config.robot.v_max * config.actions.dt;
    let terminal = [w.success, w.collision, w.stuck, w.timeout].iter().fold(0f32, |m, x| m.max(x.abs()));
    let reward = w.reward_scale.abs() * (w.w_time.abs() + w.w_dist.abs() * step + w.w_iou.abs() + terminal);
    let diagonal = escape_sim::scenario::MAX_BOUNDS_SIDE * std::f32::consts::SQRT_2;
    escape_replay::FieldBounds {
        reward: reward * 1.01 + 1e-3,
        target_distance: diagonal / config.observation.distance_scale * 1.01,
    }
}

/// The network shape of `config`'s simulator: its beams, the target encoding, its actions.
pub fn shape_of(config: &Config) -> ObservationShape {
    ObservationShape {
        beams: config.lidar.beams,
        target: escape_sim::observation::TARGET_LEN,
        actions: escape_sim::ActionSet::new(&config.robot, &config.actions).len(),
    }
}

/// The network config of the actor weights at `weights`, from the `config.toml` beside them
/// (as `escape train --out` writes it: `[policy]` is the network the run trained), with that
/// file's path; None when there is no such file. A run whose robot, lidar, actions, mask or
/// observation differ from `config` is refused: its policy would see other observations than
/// it was trained on.
pub fn policy_beside(
    weights: &std::path::Path,
    config: &Config,
) -> Result<Option<(PolicyConfig, std::path::PathBuf)>> {
    let Some(file) = weights.parent().map(|d| d.join("config.toml")).filter(|p| p.is_file()) else {
        return Ok(None);
    };
    let run = Config::load(Some(&file), &[])
        .with_context(|| format!("{} (the run config beside {})", file.display(), weights.display()))?;
    let policy = run_policy(&run, config, &weights.display().to_string(), &file.display().to_string())?;
    Ok(Some((policy, file)))
}

/// The network of run config `run` (read from `file`, for the weights `weights`), refused
/// when what shapes the network's observations and actions differs from the config in
/// effect: the robot and the action set, the lidar's beams and ranges (the scan's encoding),
/// the target's distance scale. Sensor noise and dropout, target noise, the mask margin,
/// the robot's footprint and its acceleration limits are conditions of an evaluation, not of
/// the network (they reach it through the mask): they may differ (an evaluation under them
/// names them in its tables).
pub fn run_policy(run: &Config, config: &Config, weights: &str, file: &str) -> Result<PolicyConfig> {
    let (a, b) = (&run.lidar, &config.lidar);
    let (r, c) = (&run.robot, &config.robot);
    let differ: Vec<&str> = [
        ("[robot] v_max/w_max", (r.v_max, r.w_max) != (c.v_max, c.w_max)),
        (
            "[lidar] beams/range_min/range_max",
            (a.beams, a.range_min, a.range_max) != (b.beams, b.range_min, b.range_max),
        ),
        ("[actions]", run.actions != config.actions),
        ("[observation] distance_scale", run.observation.distance_scale != config.observation.distance_scale),
    ]
    .into_iter()
    .filter_map(|(name, d)| d.then_some(name))
    .collect();
    if !differ.is_empty() {
        bail!(
            "{weights}: the run config beside it, {file}, differs from the config in effect in {}, which shape \
             the network's observations and actions; pass --config {file}",
            differ.join(", ")
        );
    }
    Ok(run.policy.clone())
}

/// The network of `method` on `config`: `[policy]` with the method's mask preset applied
/// (what a server, an evaluator or a role of a training run builds).
pub fn policy_for(config: &Config, m: escape_policy::Method) -> Result<PolicyConfig> {
    Ok(m.policy(config.policy.clone()))
}

/// What the roles of one run derive from its config and method, derived once (at the
/// command line, or by a test) and handed to each role: the network the method trains, the
/// observation shape, and the config hash that actors, learner and replay compare.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub method: escape_policy::Method,
    pub policy: PolicyConfig,
    pub shape: ObservationShape,
    pub hash: u64,
}

impl Plan {
    /// The plan of `method` on `config`: refused where the replay is not of the method's
    /// kind (an on-policy method needs `replay.queue`, an off-policy one refuses it).
    pub fn of(config: &Config, method: escape_policy::Method) -> Result<Self> {
        let m = method;
        if m.on_policy() && !config.replay.queue {
            bail!(
                "method {m} learns from fresh rollouts: as replay, learner and actors its replay must be a queue \
                 (--set replay.queue=true, as deploy/cluster.toml has it; each item sampled once, in order), or \
                 train it in one process (`escape train --method {m}`)"
            );
        }
        if !m.on_policy() && config.replay.queue {
            bail!(
                "method {m} samples its replay at random, each item many times: replay.queue is for an on-policy \
                 method (--method ppo); set replay.queue=false"
            );
        }
        let policy = policy_for(config, method)?;
        let shape = shape_of(config);
        let hash = escape_policy::config_hash(&policy, &shape);
        Ok(Self { method, policy, shape, hash })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chain(e: &anyhow::Error) -> String {
        format!("{e:#}")
    }

    #[test]
    fn a_run_is_refused_for_what_shapes_its_network_not_for_the_robot_it_drives() {
        let run = Config::default();
        let mut other = Config::default();
        // Another footprint, other limits, a noisy lidar mounted ahead: the same network.
        other.robot.robot_radius = Some(0.17);
        other.robot.max_accel = [2.5, 0.0, 3.2];
        other.lidar.noise_sigma = 0.02;
        other.lidar.mount = [0.05, 0.0, 0.0];
        assert!(run_policy(&run, &other, "w", "run.toml").is_ok());
        other.robot.v_max = 0.25;
        other.lidar.beams = 360;
        let e = run_policy(&run, &other, "w", "run.toml").unwrap_err().to_string();
        assert!(
            e.contains("[robot] v_max/w_max")
                && e.contains("[lidar] beams")
                && e.contains("--config run.toml"),
            "{e}"
        );
    }

    #[test]
    fn the_default_file_has_exactly_the_keys_of_default() {
        // Equal values are not enough: a key missing from the file takes its Default value
        // and the comparison above cannot see it.
        fn keys(prefix: &str, t: &toml::Table, out: &mut Vec<String>) {
            for (k, v) in t {
                let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                match v {
                    toml::Value::Table(inner) => keys(&key, inner, out),
                    _ => out.push(key),
                }
            }
        }
        let (mut file, mut code) = (Vec::new(), Vec::new());
        keys("", &DEFAULT_TOML.parse::<toml::Table>().unwrap(), &mut file);
        keys("", &toml::Table::try_from(Config::default()).unwrap(), &mut code);
        file.sort();
        code.sort();
        let missing: Vec<&String> = code.iter().filter(|k| !file.contains(k)).collect();
        let extra: Vec<&String> = file.iter().filter(|k| !code.contains(k)).collect();
        assert!(
            missing.is_empty() && extra.is_empty(),
            "config/default.toml lacks {missing:?} and has {extra:?} that Default does not"
        );
    }

    /// A request size past what a machine holds is refused before anything runs (a
    /// `max_sample_batch` of 4294967295 once let one Sample abort the replay).
    #[test]
    fn sizes_have_upper_bounds() {
        for (set, what) in [
            ("replay.max_sample_batch=4294967295", "replay.max_sample_batch is 4294967295, at most 65536"),
            ("replay.max_insert_batch=100000", "replay.max_insert_batch"),
            ("replay.capacity=100000000000", "replay.capacity"),
            ("server.max_watchers=0", "server.max_watchers"),
            ("learner.prefetch=1000", "learner.prefetch"),
        ] {
            let e = Config::load(None, &[set.into()]).unwrap_err();
            assert!(chain(&e).contains(what), "{set}: {}", chain(&e));
        }
        assert!(Config::load(None, &["replay.max_sample_batch=65536".into()]).is_ok());
    }

    #[test]
    fn the_default_file_is_the_default_config() {
        let c = Config::load(None, &[]).unwrap();
        assert_eq!(c, Config::default(), "config/default.toml and the Default impls disagree");
    }

    #[test]
    fn a_user_file_and_overrides_apply_in_order() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("my.toml");
        std::fs::write(&path, "[robot]\nv_max = 0.25\n[lidar]\nbeams = 360\n").unwrap();
        let c = Config::load(Some(&path), &["lidar.beams=720".into(), "mask.enforce=false".into()]).unwrap();
        assert_eq!(c.robot.v_max, 0.25);
        assert_eq!(c.lidar.beams, 720);
        assert!(!c.mask.enforce);
        assert_eq!(c.robot.w_max, 1.0, "untouched keys keep the default");
    }

    #[test]
    fn bad_configs_name_what_is_wrong() {
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, text: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, text).unwrap();
            p
        };
        let e = Config::load(Some(&write("neg.toml", "[robot]\nwidth = -0.35\n")), &[]).unwrap_err();
        assert!(chain(&e).contains("robot.width") && chain(&e).contains("neg.toml"), "{}", chain(&e));
        let e = Config::load(Some(&write("zero.toml", "[lidar]\nbeams = 0\n")), &[]).unwrap_err();
        assert!(chain(&e).contains("lidar.beams"), "{}", chain(&e));
        let e = Config::load(Some(&write("nan.toml", "[robot]\nv_max = nan\n")), &[]).unwrap_err();
        assert!(chain(&e).contains("robot.v_max"), "{}", chain(&e));
        let e = Config::load(Some(&write("typo.toml", "[robot]\nvmax = 0.3\n")), &[]).unwrap_err();
        assert!(chain(&e).contains("vmax"), "{}", chain(&e));
        let e = Config::load(Some(&write("sect.toml", "[robto]\nv_max = 0.3\n")), &[]).unwrap_err();
        assert!(chain(&e).contains("robto"), "{}", chain(&e));
        let e = Config::load(Some(&write("type.toml", "[lidar]\nbeams = \"many\"\n")), &[]).unwrap_err();
        assert!(chain(&e).contains("beams"), "{}", chain(&e));
        let e = Config::load(Some(&write("syntax.toml", "[lidar\nbeams = 3\n")), &[]).unwrap_err();
        assert!(chain(&e).contains("syntax.toml"), "{}", chain(&e));
        let e = Config::load(None, &["robot.v_max".into()]).unwrap_err();
        assert!(chain(&e).contains("section.key=value"), "{}", chain(&e));
        let e = Config::load(None, &["scenarios.test=7".into()]).unwrap_err();
        assert!(chain(&e).contains("scenarios.test"), "{}", chain(&e));
        let e = Config::load(None, &["guide.cell=0".into()]).unwrap_err();
        assert!(chain(&e).contains("guide.cell"), "{}", chain(&e));
        let e = Config::load(None, &["eval.per_category=0".into()]).unwrap_err();
        assert!(chain(&e).contains("eval.per_category"), "{}", chain(&e));
        let e = Config::load(None, &["reward.success_iou=2".into()]).unwrap_err();
        assert!(chain(&e).contains("reward.success_iou"), "{}", chain(&e));
        let e = Config::load(None, &["replay.error_buffer=10".into()]).unwrap_err();
        assert!(
            chain(&e).contains("replay.error_buffer") && chain(&e).contains("wait for ever"),
            "{}",
            chain(&e)
        );
        let e = Config::load(None, &["replay.min_size=300000".into()]).unwrap_err();
        assert!(chain(&e).contains("replay.min_size"), "{}", chain(&e));
        let e = Config::load(None, &["actor.guide_end=1.5".into()]).unwrap_err();
        assert!(chain(&e).contains("actor.guide_end"), "{}", chain(&e));
        let e = Config::load(None, &["ppo.clip=2".into()]).unwrap_err();
        assert!(chain(&e).contains("ppo.clip"), "{}", chain(&e));
        let e = Config::load(None, &["ppo.rollout=0".into()]).unwrap_err();
        assert!(chain(&e).contains("ppo.rollout"), "{}", chain(&e));
        let e = Config::load(None, &["ppo.rolout=64".into()]).unwrap_err();
        assert!(chain(&e).contains("rolout"), "{}", chain(&e));
        let e = Config::load(Some(Path::new("/nonexistent/escape.toml")), &[]).unwrap_err();
        assert!(chain(&e).contains("/nonexistent/escape.toml"), "{}", chain(&e));
    }
}
