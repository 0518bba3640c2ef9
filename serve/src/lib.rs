//! # escape-serve
//!
//! `escape serve`: the trained policy as a gRPC endpoint for robots (escape.v1.Policy).
//! A request carries what a robot has — a `sensor_msgs/LaserScan`-like scan (any beam count
//! and start angle) and the target pose in its own frame; the server resamples the scan to
//! the policy's beams (REP 117 for the special values), computes the action mask from it,
//! runs the actor and answers with the action, its (angular.z, linear.x), the probabilities
//! and the mask. Unary and bidirectional-streaming forms; gRPC health and reflection; the
//! weights file is watched and reloaded when it changes, without dropping streams.
//!
//! Invariants: no request makes the server panic or stop serving; a request it cannot use
//! is answered `INVALID_ARGUMENT` naming the field; a reload that fails keeps the weights
//! in use and is logged and counted (`reload_failures`).

use anyhow::{Context, Result, bail};
use escape_config::Config;
use escape_policy::inference::Policy;
use escape_policy::{ObservationShape, PolicyConfig};
use escape_proto::service::{Shutdown, StatusSvc};
use escape_proto::v1::policy_server::{Policy as PolicyRpc, PolicyServer};
use escape_proto::v1::{ActMode, ActRequest, ActResponse, LaserScan, PolicyInfo, PolicyInfoRequest};
use escape_sim::{EnvSpec, Pose};
use rand::SeedableRng;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, SystemTime};
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

mod rpc;
pub use rpc::PolicySvc;

mod bench;
pub use bench::bench;

pub mod export;

/// Largest target distance along either axis the policy endpoint accepts, metres: the
/// network divides it by `observation.distance_scale`, and far beyond the lidar's range
/// the float arithmetic of its features runs out (1e20 m gave NaN probabilities).
pub const MAX_TARGET_M: f32 = 1.0e4;
/// Largest angle (target heading, scan start) accepted, radians: any real one is within
/// a few turns; beyond, f32 loses the fraction of a turn that sets the beam.
pub const MAX_ANGLE: f32 = escape_sim::laserscan::MAX_ANGLE;

#[derive(clap::Args, Debug, Clone)]
pub struct ServeArgs {
    /// Actor weights to serve (an `actor.weights` file, or a run folder that holds one),
    /// reloaded when the file changes. Default: the shipped checkpoint embedded in the
    /// binary (checkpoints/ppo-swa, with its config.toml), so `escape serve` works
    /// from any folder.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Where to serve (host:port, or a port on 127.0.0.1).
    #[arg(long, default_value = "127.0.0.1:50061")]
    pub listen: String,
    /// Serve Prometheus metrics on this address (GET /metrics).
    #[arg(long)]
    pub metrics: Option<String>,
    /// Method the weights were trained with (ours, sac-am, sac-hy, sac): picks the network
    /// shape and whether invalid actions are masked. Only used when there is no run
    /// `config.toml` beside the weights (`escape train --out` writes one; it names the network).
    #[arg(long, default_value = "ours")]
    pub method: escape_policy::Method,
    /// Seconds between checks of the weights file for a newer version (0 = never reload).
    #[arg(long, default_value_t = 2.0)]
    pub reload_every: f64,
    /// How a request that does not say (`mode` unset, `stochastic` false) is answered:
    /// `sample` draws from the policy (the mode that evaluates best, docs/SERVING.md),
    /// `greedy` takes its most probable action (memoryless: it can cycle in place).
    #[arg(long, value_enum, default_value_t = ServeMode::Sample)]
    pub mode: ServeMode,
    /// Sampling temperature: draws from p^(1/T) renormalised (1 = the policy itself). The
    /// default, 1, is what evaluated best for the shipped checkpoint (PPO) on the test set
    /// and the out-of-distribution suite, success and SPL (docs/SERVING.md).
    #[arg(long, default_value_t = DEFAULT_TEMPERATURE)]
    pub temperature: f32,
    /// Wait for the weights file to appear (a learner that has not written its first
    /// weights yet) instead of exiting.
    #[arg(long)]
    pub wait: bool,
    /// Serve only what the promotion gate promoted (`escape eval --follow ADDR --promote
    /// DIR`): the shipped checkpoint until DIR's `promotions.jsonl` names a promoted
    /// version, then each newly promoted version (`DIR/v<VERSION>.weights`), checked every
    /// --reload-every seconds. A robot never gets weights nobody evaluated
    /// (docs/DISTRIBUTED.md, "The promotion gate").
    #[arg(long, value_name = "DIR", conflicts_with_all = ["checkpoint", "wait"])]
    pub promoted: Option<PathBuf>,
    /// With --promoted: serve this promoted version and no other (a rollback: any version
    /// the record promoted, whatever was promoted after it); never reloads.
    #[arg(long, value_name = "VERSION", requires = "promoted")]
    pub pin: Option<u64>,
    #[command(flatten)]
    pub safety: SafetyArgs,
}

/// What keeps a served command safe on a real base (docs/SERVING.md, "Safe to hold"): the
/// latency it must tolerate and when a scan is too broken to drive on. Shared by
/// `escape serve` and `escape ros2`.
/// `--hold-latency`'s default, seconds.
pub const DEFAULT_HOLD_LATENCY: f32 = 0.1;

#[derive(clap::Args, Debug, Clone, Copy, PartialEq)]
pub struct SafetyArgs {
    /// Seconds from a scan until its command takes effect on the base (scan age, control
    /// latency, network jitter); the previous command (ActRequest.previous_*) runs
    /// meanwhile. With `[mask] dynamic` (the default) every command is checked by sweeping
    /// the footprint through this latency, the ramp to the command at `[robot] max_accel`
    /// and the stop after it at `max_decel`; with it off, the command is slowed to end at
    /// its last safe sub-step when held for duration_s plus this. The default, 0.1 s,
    /// covers a 10 Hz lidar's scan age; 0 assumes none.
    #[arg(long, default_value_t = DEFAULT_HOLD_LATENCY)]
    pub hold_latency: f32,
    /// A scan with fewer valid readings than this fraction is blind (REP 117: NaN and
    /// values outside [range_min, range_max] are invalid): the command is zero.
    #[arg(long, default_value_t = 0.5)]
    pub min_valid_fraction: f32,
    /// A scan of fewer readings than this is blind (a 360-beam lidar passes at 180).
    #[arg(long, default_value_t = 180)]
    pub min_beams: usize,
}

impl Default for SafetyArgs {
    fn default() -> Self {
        let rule = escape_sim::laserscan::BlindRule::default();
        Self {
            hold_latency: DEFAULT_HOLD_LATENCY,
            min_valid_fraction: rule.min_valid_fraction,
            min_beams: rule.min_readings,
        }
    }
}

impl SafetyArgs {
    /// The values checked: an error names the flag.
    pub fn validate(&self) -> Result<()> {
        if !(self.hold_latency.is_finite() && (0.0..=2.0).contains(&self.hold_latency)) {
            bail!("--hold-latency {}: must be within [0, 2] seconds", self.hold_latency);
        }
        if !(0.0..=1.0).contains(&self.min_valid_fraction) {
            bail!("--min-valid-fraction {}: must be within [0, 1]", self.min_valid_fraction);
        }
        if self.min_beams == 0 {
            bail!("--min-beams must be at least 1");
        }
        Ok(())
    }

    pub fn rule(&self) -> escape_sim::laserscan::BlindRule {
        escape_sim::laserscan::BlindRule {
            min_valid_fraction: self.min_valid_fraction,
            min_readings: self.min_beams,
        }
    }
}

/// The default action choice of `escape serve`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ServeMode {
    Sample,
    Greedy,
}

struct Loaded {
    policy: Policy,
    version: u64,
}

/// `escape serve --promoted DIR`: what the promotion gate's record says and what of it is
/// served.
struct Promotions {
    gate: escape_eval::gate::Gate,
    pin: Option<u64>,
    state: Mutex<PromotedState>,
}

#[derive(Default)]
struct PromotedState {
    /// The record line of the version served from the gate (None: the shipped checkpoint).
    serving: Option<escape_eval::gate::Record>,
    /// Promotions the record holds.
    promotions: u64,
    /// Record lines that do not read (cut short by a crash).
    unreadable: u64,
    /// A promoted version whose weights did not load: not retried until another is promoted.
    failed: Option<u64>,
    /// The record could not be read: said once until it reads again.
    unreadable_file: bool,
    /// The record's modification time and length when last read: an unchanged record is
    /// not read again (serve polls every 2 s).
    seen: Option<(SystemTime, u64)>,
}

/// The serving state: the simulator's sensor and mask model, and the current weights.
pub struct Server {
    spec: Arc<EnvSpec>,
    config: PolicyConfig,
    shape: ObservationShape,
    path: PathBuf,
    loaded: RwLock<Arc<Loaded>>,
    stamp: Mutex<Option<SystemTime>>,
    rng: Mutex<rand_chacha::ChaCha8Rng>,
    /// Requests that do not choose are sampled (else greedy).
    sample_by_default: bool,
    temperature: f32,
    safety: SafetyArgs,
    pub requests: AtomicU64,
    /// Scans answered with a zero command because they were blind.
    pub blind: AtomicU64,
    /// Answers refused because the network's output was not finite.
    pub nonfinite: AtomicU64,
    pub invalid: AtomicU64,
    pub reloads: AtomicU64,
    /// Weights files that changed (or went away) and could not be loaded.
    pub reload_failures: AtomicU64,
    /// Set when the weights in use answered an observation with a non-finite output (they
    /// passed the probe at load, so they fail only on some inputs): health says NOT_SERVING
    /// until weights that load replace them.
    pub failing: std::sync::atomic::AtomicBool,
    promoted: Option<Promotions>,
}

/// The sampling temperature `escape serve` uses unless told: the one that evaluated best.
pub const DEFAULT_TEMPERATURE: f32 = 1.0;

/// The shipped checkpoint, embedded: what `escape serve` answers with by default.
pub const EMBEDDED_WEIGHTS: &[u8] = include_bytes!("../../checkpoints/ppo-swa/actor.weights");
/// Its run config (the network it trains).
pub const EMBEDDED_CONFIG: &str = include_str!("../../checkpoints/ppo-swa/config.toml");
/// How the embedded checkpoint is named in logs and status (no such file exists).
pub const EMBEDDED_NAME: &str = "embedded:checkpoints/ppo-swa/actor.weights";

/// The network of the embedded checkpoint, from its embedded config.toml, checked against
/// the config in effect (the sensor and the actions it was trained for).
pub fn embedded_policy(config: &Config) -> Result<PolicyConfig> {
    let run = Config::load_text(Some((EMBEDDED_NAME, EMBEDDED_CONFIG)), &[])?;
    escape_config::run_policy(&run, config, EMBEDDED_NAME, "its embedded config.toml")
}

fn weights_path(p: &Path) -> PathBuf {
    if p.is_dir() { p.join("actor.weights") } else { p.to_path_buf() }
}

fn bad(field: &str, why: impl std::fmt::Display) -> Status {
    Status::invalid_argument(format!("{field}: {why}"))
}

impl Server {
    /// A server that samples by default, at [`DEFAULT_TEMPERATURE`].
    pub fn new(config: &Config, method: escape_policy::Method, checkpoint: &Path) -> Result<Arc<Self>> {
        Self::with_mode(
            config,
            method,
            Some(checkpoint),
            ServeMode::Sample,
            DEFAULT_TEMPERATURE,
            SafetyArgs::default(),
        )
    }

    /// `checkpoint` None: the embedded checkpoint ([`EMBEDDED_WEIGHTS`]), never reloaded.
    pub fn with_mode(
        config: &Config,
        method: escape_policy::Method,
        checkpoint: Option<&Path>,
        mode: ServeMode,
        temperature: f32,
        safety: SafetyArgs,
    ) -> Result<Arc<Self>> {
        Self::build(config, method, checkpoint, mode, temperature, safety).map(Arc::new)
    }

    /// [`Server::with_mode`], not yet shared.
    fn build(
        config: &Config,
        method: escape_policy::Method,
        checkpoint: Option<&Path>,
        mode: ServeMode,
        temperature: f32,
        safety: SafetyArgs,
    ) -> Result<Self> {
        if !(temperature.is_finite() && temperature > 0.0) {
            bail!("--temperature {temperature}: must be finite and above 0");
        }
        safety.validate()?;
        let shape = escape_config::shape_of(config);
        let spec = EnvSpec::new(config.sim())?;
        let (path, policy, loaded, stamp) = match checkpoint {
            Some(checkpoint) => {
                let path = weights_path(checkpoint);
                // A run's config.toml beside the weights names its network (method included);
                // without one, --method picks it from the config in effect.
                let policy = match escape_config::policy_beside(&path, config)? {
                    Some((policy, file)) => {
                        tracing::info!("network config from {}", file.display());
                        policy
                    }
                    None => escape_config::policy_for(config, method)?,
                };
                let (loaded, stamp) = load_weights(&path, &policy, &shape)?;
                (path, policy, loaded, stamp)
            }
            None => {
                let policy = embedded_policy(config)?;
                let (p, version) = Policy::from_weights(EMBEDDED_WEIGHTS, policy.clone(), shape)
                    .with_context(|| EMBEDDED_NAME.to_string())?;
                (PathBuf::from(EMBEDDED_NAME), policy, Loaded { policy: p, version }, None)
            }
        };
        Ok(Self {
            spec,
            config: policy,
            shape,
            path,
            loaded: RwLock::new(Arc::new(loaded)),
            stamp: Mutex::new(stamp),
            rng: Mutex::new(rand_chacha::ChaCha8Rng::seed_from_u64(1)),
            sample_by_default: mode == ServeMode::Sample,
            temperature,
            safety,
            requests: AtomicU64::new(0),
            blind: AtomicU64::new(0),
            nonfinite: AtomicU64::new(0),
            invalid: AtomicU64::new(0),
            reloads: AtomicU64::new(0),
            reload_failures: AtomicU64::new(0),
            failing: std::sync::atomic::AtomicBool::new(false),
            promoted: None,
        })
    }

    /// `escape serve --promoted DIR [--pin VERSION]`: the shipped checkpoint (embedded),
    /// or the version the gate's record promoted last (a restart goes on serving it), or the
    /// pinned one; later promotions are picked up by [`Server::reload_if_changed`]. A pin to
    /// a version the record never promoted is an error.
    pub fn with_promotions(
        config: &Config,
        dir: &Path,
        pin: Option<u64>,
        mode: ServeMode,
        temperature: f32,
        safety: SafetyArgs,
    ) -> Result<Arc<Self>> {
        let mut server = Self::build(config, escape_policy::Method::Ours, None, mode, temperature, safety)?;
        let gate = escape_eval::gate::Gate::open(dir);
        server.path = dir.join(escape_eval::gate::RECORD);
        if let Some(v) = pin {
            let records = gate.records()?;
            let Some(r) =
                records.iter().find(|r| r.kind == escape_eval::gate::Kind::Promoted && r.score.version == v)
            else {
                let promoted: Vec<String> = records
                    .iter()
                    .filter(|r| r.kind == escape_eval::gate::Kind::Promoted)
                    .map(|r| r.score.version.to_string())
                    .collect();
                bail!(
                    "--pin {v}: {} never promoted version {v} (promoted: {})",
                    server.path.display(),
                    if promoted.is_empty() { "none".to_string() } else { promoted.join(", ") }
                );
            };
            let loaded = server.load_promoted(&gate, r)?;
            *server.loaded.write().unwrap_or_else(|p| p.into_inner()) = Arc::new(loaded);
            let state = PromotedState { serving: Some(r.clone()), ..Default::default() };
            server.promoted = Some(Promotions { gate, pin, state: Mutex::new(state) });
            return Ok(Arc::new(server));
        }
        server.promoted = Some(Promotions { gate, pin, state: Mutex::new(PromotedState::default()) });
        server.sync_promotions(true)?;
        Ok(Arc::new(server))
    }

    /// The weights of a promoted version, checked to be the version its record names.
    fn load_promoted(&self, gate: &escape_eval::gate::Gate, r: &escape_eval::gate::Record) -> Result<Loaded> {
        let path = gate.weights(r.score.version);
        let (loaded, _) = load_weights(&path, &self.config, &self.shape)?;
        if loaded.version != r.score.version {
            bail!(
                "{}: holds weights version {}, the record promoted {}: not served",
                path.display(),
                loaded.version,
                r.score.version
            );
        }
        Ok(loaded)
    }

    /// Reads the gate's record and serves its last promoted version if another is served;
    /// weights that do not load (or are not the version the record names) are refused and
    /// counted, and what is served stays. `first`: at start, where a record that cannot be
    /// read at all is an error.
    fn sync_promotions(&self, first: bool) -> Result<()> {
        let Some(p) = &self.promoted else { return Ok(()) };
        if p.pin.is_some() {
            return Ok(());
        }
        let mut state = p.state.lock().unwrap_or_else(|e| e.into_inner());
        let stamp = std::fs::metadata(&self.path).ok().and_then(|m| Some((m.modified().ok()?, m.len())));
        if stamp.is_some() && stamp == state.seen {
            return Ok(());
        }
        let (records, unreadable) = match p.gate.read() {
            Ok(r) => {
                state.unreadable_file = false;
                state.seen = stamp;
                r
            }
            Err(e) if first => return Err(e),
            Err(e) => {
                if !state.unreadable_file {
                    state.unreadable_file = true;
                    self.reload_failures.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!("not reloading: {e:#}; still serving weights version {}", self.version());
                }
                return Ok(());
            }
        };
        if unreadable as u64 > state.unreadable {
            tracing::warn!(
                "{}: {unreadable} line(s) do not read (cut short by a crash): never acted on",
                self.path.display()
            );
        }
        state.unreadable = unreadable as u64;
        let promoted: Vec<&escape_eval::gate::Record> =
            records.iter().filter(|r| r.kind == escape_eval::gate::Kind::Promoted).collect();
        state.promotions = promoted.len() as u64;
        let Some(last) = promoted.last().copied() else { return Ok(()) };
        let version = last.score.version;
        if state.serving.as_ref().is_some_and(|s| s == last) || state.failed == Some(version) {
            return Ok(());
        }
        let old = self.version();
        match self.load_promoted(&p.gate, last) {
            Ok(loaded) => {
                *self.loaded.write().unwrap_or_else(|p| p.into_inner()) = Arc::new(loaded);
                self.failing.store(false, Ordering::SeqCst);
                state.serving = Some(last.clone());
                state.failed = None;
                if !first {
                    self.reloads.fetch_add(1, Ordering::Relaxed);
                }
                tracing::info!(
                    "serving promoted version {version} (gate: success {:.3}, SPL {} on {} episodes); was version {old}",
                    last.score.success,
                    last.score.spl.map_or("–".into(), |v| format!("{v:.3}")),
                    last.score.episodes
                );
            }
            Err(e) => {
                // At start too: the shipped checkpoint (the gate's baseline) is served
                // rather than none, and the refusal is counted.
                state.failed = Some(version);
                self.reload_failures.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(
                    "not reloading promoted version {version}: {e:#}; still serving version {old}"
                );
            }
        }
        Ok(())
    }

    fn load(&self) -> Result<u64> {
        let (loaded, stamp) = load_weights(&self.path, &self.config, &self.shape)?;
        let version = loaded.version;
        if version < self.version() {
            bail!(
                "{}: weights version {version} is older than version {} served (a learner restarted from \
                 an older checkpoint, or another run's file); restart escape serve to serve it",
                self.path.display(),
                self.version()
            );
        }
        *self.loaded.write().unwrap_or_else(|p| p.into_inner()) = Arc::new(loaded);
        *self.stamp.lock().unwrap_or_else(|p| p.into_inner()) = stamp;
        self.failing.store(false, Ordering::SeqCst);
        Ok(version)
    }

    /// Reloads the weights if the file changed (with --promoted: if the gate promoted
    /// another version); a bad file is logged and the old weights stay.
    pub fn reload_if_changed(&self) {
        if self.promoted.is_some() {
            let _ = self.sync_promotions(false);
            return;
        }
        let stamp = std::fs::metadata(&self.path).and_then(|m| m.modified()).ok();
        let mut last = self.stamp.lock().unwrap_or_else(|p| p.into_inner());
        if stamp.is_none() {
            // The file went away (or never was: the embedded checkpoint): say so once.
            if last.take().is_some() {
                self.reload_failures.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(
                    "{} is gone; still serving weights version {}",
                    self.path.display(),
                    self.version()
                );
            }
            return;
        }
        if stamp == *last {
            return;
        }
        drop(last);
        let old = self.version();
        match self.load() {
            Ok(v) => {
                self.reloads.fetch_add(1, Ordering::Relaxed);
                tracing::info!("reloaded {}: weights version {old} -> {v}", self.path.display());
            }
            Err(e) => {
                self.reload_failures.fetch_add(1, Ordering::Relaxed);
                // Remember the stamp so that a half-written file is retried only once it changes.
                *self.stamp.lock().unwrap_or_else(|p| p.into_inner()) = stamp;
                tracing::warn!("not reloading: {e:#}; still serving version {old}");
            }
        }
    }

    /// With --promoted: whether a promoted version is served (not the shipped checkpoint).
    pub fn version_is_promoted(&self) -> bool {
        self.promoted
            .as_ref()
            .is_some_and(|p| p.state.lock().unwrap_or_else(|e| e.into_inner()).serving.is_some())
    }

    pub fn version(&self) -> u64 {
        self.loaded.read().unwrap_or_else(|p| p.into_inner()).version
    }

    /// The scan in the policy's beams and units (ranges / range_max, beam 0 ahead,
    /// counter-clockwise), following REP 117; errors name the field.
    pub fn resample(&self, scan: &LaserScan) -> Result<Vec<f32>, Status> {
        self.read(scan).map(|r| r.network)
    }

    /// The scan read for the network and, conservatively, for the mask, with its quality
    /// ([`escape_sim::laserscan::read`]); errors name the field. The robot is taken to be
    /// at rest while the scan was taken (see [`Self::read_moving`]).
    pub fn read(&self, scan: &LaserScan) -> Result<escape_sim::laserscan::Reading, Status> {
        self.read_moving(scan, &escape_sim::Motion::rest())
    }

    /// As [`Self::read`] for a robot moving (`motion`: its velocity, ramping towards the
    /// previous command) while its lidar turned: with the scan's `time_increment` set, each
    /// reading is moved to where the robot is at the last one
    /// ([`escape_sim::laserscan::Deskew`]).
    pub fn read_moving(
        &self,
        scan: &LaserScan,
        motion: &escape_sim::Motion,
    ) -> Result<escape_sim::laserscan::Reading, Status> {
        let velocity = motion.velocity;
        let ramp = escape_sim::laserscan::Ramp::of(&self.spec.config.robot, motion.previous);
        let motion =
            escape_sim::laserscan::Deskew::of(velocity.v, velocity.w, scan.time_increment, scan.ranges.len())
                .map_err(|e| bad(e.field, e.why))?
                .filter(|_| self.spec.config.lidar.deskew)
                .map(|d| d.ramping(ramp));
        let s = escape_sim::laserscan::LaserScan {
            angle_min: scan.angle_min,
            angle_max: scan.angle_max,
            angle_increment: scan.angle_increment,
            range_min: scan.range_min,
            range_max: scan.range_max,
            ranges: &scan.ranges,
        };
        // Unseen space (outside the field of view, long NaN runs) is clear only to the
        // circumscribed radius: turning in place and driving forward stay possible, reversing
        // or sweeping into what the lidar cannot see does not.
        let unknown = self.unknown_range();
        let lidar = &self.spec.config.lidar;
        if lidar.is_mounted_off_centre() || motion.is_some() {
            // The lidar's mount ([lidar] mount): its scan as a centred lidar would read it,
            // the robot's own body dropped, its motion distortion corrected and the wedge a
            // turning robot missed unseen (escape_sim::laserscan::read_recentred). The scan's
            // fields are checked first, as for any scan, and its validity (the blind rule)
            // is its own, not the re-binned one's.
            let own = escape_sim::laserscan::read(&s, self.shape.beams, lidar.range_max, unknown)
                .map_err(|e| bad(e.field, e.why))?;
            let mut r = escape_sim::laserscan::read_recentred(
                &s,
                lidar.mount_pose(),
                &self.spec.footprint,
                self.shape.beams,
                motion,
                lidar.range_max,
                unknown,
            )
            .map_err(|e| bad(e.field, e.why))?;
            r.readings = own.readings;
            r.valid = own.valid;
            r.angle_max_error = own.angle_max_error;
            return Ok(r);
        }
        escape_sim::laserscan::read(&s, self.shape.beams, lidar.range_max, unknown)
            .map_err(|e| bad(e.field, e.why))
    }

    /// The simulator's spec this server answers for (its config: robot, lidar, mask).
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// The mask's ranges from a reading: through `[mask] median` and `noise_k` for the
    /// configured lidar profile ([`escape_sim::sensing::MaskFilter`]), as the simulator's.
    pub fn mask_ranges(&self, mut ranges: Vec<f32>) -> escape_sim::lidar::Scan {
        let filter = escape_sim::sensing::MaskFilter::of(&self.spec.config);
        if !filter.is_identity() {
            filter.apply(&mut ranges, &mut Vec::new());
        }
        escape_sim::lidar::Scan { ranges }
    }

    pub fn act(&self, req: &ActRequest) -> Result<ActResponse, Status> {
        self.requests.fetch_add(1, Ordering::Relaxed);
        let start = std::time::Instant::now();
        let r = self.act_inner(req);
        escape_proto::service::SERVE_ACT_SECONDS.observe(start.elapsed());
        if r.is_err() {
            self.invalid.fetch_add(1, Ordering::Relaxed);
        }
        r
    }

    fn act_inner(&self, req: &ActRequest) -> Result<ActResponse, Status> {
        if let Some(why) = escape_proto::codec::unusable_act_request(req) {
            return Err(Status::invalid_argument(why));
        }
        let scan = req.scan.as_ref().ok_or_else(|| bad("scan", "missing"))?;
        let t = req.target.as_ref().ok_or_else(|| bad("target", "missing"))?;
        for (name, v, limit) in [
            ("target.x", t.x, MAX_TARGET_M),
            ("target.y", t.y, MAX_TARGET_M),
            ("target.theta", t.theta, MAX_ANGLE),
        ] {
            if !v.is_finite() {
                return Err(bad(name, format!("{v} is not finite")));
            }
            if v.abs() > limit {
                return Err(bad(name, format!("{v} is beyond +-{limit} (no real target is that far)")));
            }
        }
        // What the base is doing: the previous command through the latency, its measured
        // velocity (else the previous command) — for the scan's motion distortion and the
        // safe commands.
        let previous = escape_sim::Action { w: req.previous_angular_z, v: req.previous_linear_x };
        let velocity = match (req.measured_linear_x, req.measured_angular_z) {
            (Some(v), Some(w)) if v.is_finite() && w.is_finite() => escape_sim::Action { w, v },
            (None, None) => previous,
            (v, w) => {
                return Err(bad(
                    "measured_linear_x / measured_angular_z",
                    format!("{v:?} / {w:?}: give both, finite, or neither"),
                ));
            }
        };
        let loaded = Arc::clone(&self.loaded.read().unwrap_or_else(|p| p.into_inner()));
        let motion = escape_sim::Motion { velocity, previous, latency: self.safety.hold_latency };
        let reading = match self.sense(scan, &motion, req.seq, loaded.version)? {
            Ok(r) => r,
            Err(blind) => return Ok(blind),
        };
        let ranges = self.mask_ranges(reading.mask);
        // Safe to hold: every action's command is swept from what the base is doing — the
        // previous command through the latency, its measured velocity ramping to the new
        // one at the configured limits, and the stop after it (docs/SERVING.md).
        let safe = escape_sim::SafeCommands::of(&self.spec, &ranges, &motion);
        let mask = &safe.mask;
        // The robot is the origin of its own frame, the target is given in it.
        let escape_sim::Observation { lidar, target, mask: mask_f } = escape_sim::Observation::assemble(
            reading.network,
            &Pose::new(0.0, 0.0, 0.0),
            &Pose::new(t.x, t.y, t.theta),
            self.spec.config.observation.distance_scale,
            mask,
        );
        let sample = match ActMode::try_from(req.mode) {
            Ok(ActMode::Greedy) => false,
            Ok(ActMode::Sample) => true,
            Ok(ActMode::Default) => req.stochastic || self.sample_by_default,
            Err(_) => return Err(bad("mode", format!("{} is not an ActMode (0, 1 or 2)", req.mode))),
        };
        let mut d = if sample {
            let mut rng = self.rng.lock().unwrap_or_else(|p| p.into_inner());
            loaded.policy.act_batch_tempered(&lidar, &target, &mask_f, 1, Some(&mut *rng), self.temperature)
        } else {
            loaded
                .policy
                .act_batch_tempered::<rand_chacha::ChaCha8Rng>(&lidar, &target, &mask_f, 1, None, 1.0)
        }
        .map_err(|e| Status::internal(format!("the policy refused the observation: {e}")))?
        .remove(0);
        if d.probs.iter().any(|p| !p.is_finite()) {
            self.nonfinite.fetch_add(1, Ordering::Relaxed);
            if !self.failing.swap(true, Ordering::SeqCst) {
                tracing::error!(
                    "weights version {}: the policy's output is not finite for an observation; health is \
                     NOT_SERVING until weights that load replace them",
                    loaded.version
                );
            }
            return Err(Status::internal("the policy's output is not finite for this observation (counted)"));
        }
        let all_masked = mask.all_invalid();
        if all_masked {
            // Nothing may run: every action has probability 0, as the proto says.
            d.probs.iter_mut().for_each(|p| *p = 0.0);
        }
        self.spec.actions.get(d.action).ok_or_else(|| {
            Status::internal(format!("the policy chose action {} of {}", d.action, self.shape.actions))
        })?;
        let (cmd, fraction) = safe.command(d.action);
        Ok(ActResponse {
            action: d.action as u32,
            angular_z: cmd.w,
            linear_x: cmd.v,
            duration_s: self.spec.actions.dt(),
            probabilities: d.probs,
            mask: mask_f,
            weights_version: loaded.version,
            seq: req.seq,
            all_masked,
            error: String::new(),
            blind: false,
            blind_reason: String::new(),
            safe_fraction: fraction,
        })
    }

    /// The scan read for the policy, or the zero-command answer for a blind one (counted,
    /// logged at the first and then every power of two).
    fn sense(
        &self,
        scan: &LaserScan,
        motion: &escape_sim::Motion,
        seq: u64,
        version: u64,
    ) -> Result<Result<escape_sim::laserscan::Reading, ActResponse>, Status> {
        let reading = self.read_moving(scan, motion)?;
        let Some(why) = reading.blind(&self.safety.rule()) else { return Ok(Ok(reading)) };
        // A blind scan stops the robot: nothing is known about what a command would hit.
        let n = self.blind.fetch_add(1, Ordering::Relaxed) + 1;
        if n.is_power_of_two() {
            tracing::warn!("blind scan ({n} so far): {why}; answering a zero command");
        }
        Ok(Err(ActResponse {
            duration_s: self.spec.actions.dt(),
            probabilities: vec![0.0; self.shape.actions],
            mask: vec![0.0; self.shape.actions],
            weights_version: version,
            seq,
            blind: true,
            blind_reason: why,
            ..ActResponse::default()
        }))
    }

    /// A turn in place towards `yaw_error` (radians, counter-clockwise positive) that is
    /// safe to hold: the rotation action the mask allows, slowed so that it neither runs
    /// past its safe sub-step nor past the heading. Used by `escape ros2` to meet a goal's
    /// yaw once the policy has reached its position. Blind scans get the blind answer, a
    /// masked rotation a zero command with `all_masked`.
    pub fn turn_in_place(
        &self,
        scan: &LaserScan,
        yaw_error: f32,
        motion: escape_sim::Motion,
    ) -> Result<ActResponse, Status> {
        if !(yaw_error.is_finite() && yaw_error.abs() <= MAX_ANGLE) {
            return Err(bad("yaw_error", format!("{yaw_error} must be finite and within +-{MAX_ANGLE} rad")));
        }
        let version = self.version();
        let reading = match self.sense(scan, &motion, 0, version)? {
            Ok(r) => r,
            Err(blind) => return Ok(blind),
        };
        let motion = escape_sim::Motion { latency: self.safety.hold_latency, ..motion };
        let safe = escape_sim::SafeCommands::of(&self.spec, &self.mask_ranges(reading.mask), &motion);
        let mask_f: Vec<f32> = safe.mask.fractions().collect();
        let index = if yaw_error >= 0.0 { 0 } else { 1 };
        let a =
            self.spec.actions.get(index).ok_or_else(|| Status::internal("no rotation in the action set"))?;
        let dt = self.spec.actions.dt();
        let allowed = mask_f.get(index).copied().unwrap_or(0.0);
        let needed = (yaw_error.abs() / (a.w.abs() * dt).max(1e-6)).min(1.0);
        let fraction = allowed.min(needed);
        // Swept (the default): the rotation scaled by the fraction was checked as it is;
        // the ideal table's command is slowed for the latency.
        let cmd = if self.spec.config.mask.dynamic {
            escape_sim::Action { w: a.w * fraction, v: 0.0 }
        } else {
            self.spec.actions.hold_command(a, fraction, self.safety.hold_latency)
        };
        let mut probabilities = vec![0.0; self.shape.actions];
        probabilities[index] = 1.0;
        Ok(ActResponse {
            action: index as u32,
            angular_z: cmd.w,
            linear_x: cmd.v,
            duration_s: dt,
            probabilities,
            mask: mask_f,
            weights_version: version,
            all_masked: allowed <= 0.0,
            safe_fraction: fraction,
            ..ActResponse::default()
        })
    }

    pub fn info(&self) -> PolicyInfo {
        let acts = self.spec.actions.actions();
        PolicyInfo {
            weights_version: self.version(),
            config_hash: escape_policy::config_hash(&self.config, &self.shape),
            checkpoint: self.path.display().to_string(),
            beams: self.shape.beams as u32,
            actions: self.shape.actions as u32,
            range_max: self.spec.config.lidar.range_max,
            action_angular_z: acts.iter().map(|a| a.w).collect(),
            action_linear_x: acts.iter().map(|a| a.v).collect(),
            duration_s: self.spec.actions.dt(),
        }
    }

    pub fn counters(&self) -> Vec<(String, f64)> {
        let mut c: Vec<(String, f64)> = vec![
            ("requests".into(), self.requests.load(Ordering::Relaxed) as f64),
            ("invalid_requests".into(), self.invalid.load(Ordering::Relaxed) as f64),
            ("blind_scans".into(), self.blind.load(Ordering::Relaxed) as f64),
            ("undecodable_requests".into(), escape_proto::codec::undecodable_total() as f64),
            ("act_seconds_p50".into(), escape_proto::service::SERVE_ACT_SECONDS.quantile(0.5).unwrap_or(0.0)),
            (
                "act_seconds_p99".into(),
                escape_proto::service::SERVE_ACT_SECONDS.quantile(0.99).unwrap_or(0.0),
            ),
            ("reloads".into(), self.reloads.load(Ordering::Relaxed) as f64),
            ("nonfinite_outputs".into(), self.nonfinite.load(Ordering::Relaxed) as f64),
            ("reload_failures".into(), self.reload_failures.load(Ordering::Relaxed) as f64),
            ("weights_failing".into(), self.failing.load(Ordering::Relaxed) as u8 as f64),
            ("weights_version".into(), self.version() as f64),
        ];
        if let Some(p) = &self.promoted {
            let state = p.state.lock().unwrap_or_else(|e| e.into_inner());
            let s = state.serving.as_ref();
            c.extend([
                ("gate_promotions".into(), state.promotions as f64),
                ("gate_unreadable_lines".into(), state.unreadable as f64),
                ("promoted_version".into(), s.map_or(0.0, |r| r.score.version as f64)),
                ("promoted_success".into(), s.map_or(f64::NAN, |r| r.score.success)),
                ("promoted_spl".into(), s.and_then(|r| r.score.spl).unwrap_or(f64::NAN)),
                ("promoted_unix_seconds".into(), s.map_or(0.0, |r| r.unix_seconds as f64)),
                ("pinned_version".into(), p.pin.map_or(0.0, |v| v as f64)),
            ]);
        }
        c
    }
}

fn load_weights(
    path: &Path,
    config: &PolicyConfig,
    shape: &ObservationShape,
) -> Result<(Loaded, Option<SystemTime>)> {
    let stamp = std::fs::metadata(path).and_then(|m| m.modified()).ok();
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let (policy, version) = Policy::from_weights(&bytes, config.clone(), *shape)
        .with_context(|| format!("{}", path.display()))?;
    Ok((Loaded { policy, version }, stamp))
}

/// Serves `server` on `listener` until `shutdown`.
pub async fn serve(
    server: Arc<Server>,
    listener: tokio::net::TcpListener,
    shutdown: Shutdown,
    reload_every: f64,
) -> Result<()> {
    let (health, health_svc) = tonic_health::server::health_reporter();
    health.set_serving::<PolicyServer<PolicySvc>>().await;
    {
        // Health follows the weights in use: NOT_SERVING while they fail (Server::failing).
        let (s, stop, health) = (Arc::clone(&server), shutdown.clone(), health.clone());
        tokio::spawn(async move {
            let mut shown = false;
            loop {
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_millis(250)) => {}
                    _ = stop.wait() => return,
                }
                let failing = s.failing.load(Ordering::SeqCst);
                if failing != shown {
                    shown = failing;
                    if failing {
                        health.set_not_serving::<PolicyServer<PolicySvc>>().await;
                    } else {
                        health.set_serving::<PolicyServer<PolicySvc>>().await;
                    }
                }
            }
        });
    }
    // Reflection lists what this port serves (not the Replay and Learner services that
    // share the proto file), in both versions clients use: v1 and v1alpha (grpcurl, and
    // grpcio-reflection's own client, ask v1alpha).
    let reflection = || {
        let mut b = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(escape_proto::v1::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET);
        for name in ["escape.v1.Policy", "escape.v1.StatusService", "grpc.health.v1.Health"] {
            b = b.with_service_name(name);
        }
        b
    };
    let reflection_v1alpha = reflection().build_v1alpha()?;
    let reflection = reflection().build_v1()?;
    if reload_every > 0.0 {
        let (s, stop) = (Arc::clone(&server), shutdown.clone());
        tokio::spawn(async move {
            loop {
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_secs_f64(reload_every)) => {}
                    _ = stop.wait() => return,
                }
                let s = Arc::clone(&s);
                let _ = tokio::task::spawn_blocking(move || s.reload_if_changed()).await;
            }
        });
    }
    let counters = {
        let s = Arc::clone(&server);
        Arc::new(move || s.counters()) as escape_proto::service::CounterFn
    };
    let s = shutdown.clone();
    escape_proto::service::server()?
        .add_service(health_svc)
        .add_service(reflection)
        .add_service(reflection_v1alpha)
        .add_service(StatusSvc::server("serve", counters))
        .add_service(escape_proto::service::guarded(
            PolicyServer::new(PolicySvc(server))
                // Frames up to the transport's limit are read whole, so that one over
                // MAX_ACT_REQUEST_BYTES is answered as a bad request and a stream goes on
                // (escape_proto::codec); only a frame over this limit ends the stream.
                .max_decoding_message_size(escape_proto::service::MAX_MESSAGE_BYTES)
                .max_encoding_message_size(escape_proto::codec::MAX_ACT_REQUEST_BYTES),
        ))
        .serve_with_incoming_shutdown(
            escape_proto::service::incoming(listener),
            async move { s.wait().await },
        )
        .await?;
    Ok(())
}

pub fn run(args: &ServeArgs, config: &Config) -> Result<std::process::ExitCode> {
    escape_proto::service::init_logs();
    if let (true, Some(checkpoint)) = (args.wait, &args.checkpoint) {
        let path = weights_path(checkpoint);
        let t = std::time::Instant::now();
        let mut said = None::<u64>;
        while !path.is_file() {
            let waited = t.elapsed().as_secs();
            if said.is_none_or(|s| waited >= s + 10) {
                tracing::info!("waiting for {} to appear ({waited} s)", path.display());
                said = Some(waited);
            }
            std::thread::sleep(Duration::from_millis(500));
        }
    }
    let server = match &args.promoted {
        Some(dir) => {
            Server::with_promotions(config, dir, args.pin, args.mode, args.temperature, args.safety)?
        }
        None => Server::with_mode(
            config,
            args.method,
            args.checkpoint.as_deref(),
            args.mode,
            args.temperature,
            args.safety,
        )?,
    };
    escape_proto::service::runtime()?.block_on(async {
        let addr = escape_proto::service::parse_listen(&args.listen)
            .map_err(|e| anyhow::anyhow!("--listen: {e}"))?;
        let listener = tokio::net::TcpListener::bind(addr)
            .await
            .with_context(|| format!("escape serve: binding {addr}"))?;
        let shutdown = Shutdown::new();
        shutdown.on_signals();
        let s = Arc::clone(&server);
        escape_proto::service::metrics_flag(
            args.metrics.as_deref(),
            "serve",
            Arc::new(move || s.counters()),
            shutdown.clone(),
        )
        .await?;
        match (&args.promoted, args.pin) {
            (Some(dir), Some(v)) => tracing::info!(
                "serving promoted version {v}, pinned, from {} on {}",
                dir.display(),
                listener.local_addr()?
            ),
            (Some(_), None) => tracing::info!(
                "serving weights version {} ({}) on {}; promotions from {}",
                server.version(),
                if server.version_is_promoted() { "promoted" } else { "the shipped checkpoint" },
                listener.local_addr()?,
                server.path.display()
            ),
            (None, _) => tracing::info!(
                "serving {} (weights version {}) on {}",
                server.path.display(),
                server.version(),
                listener.local_addr()?
            ),
        }

        serve(server, listener, shutdown, args.reload_every).await?;
        Ok(std::process::ExitCode::SUCCESS)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use escape_proto::v1::Pose2D;
    use proptest::prelude::*;
    use std::sync::OnceLock;

    fn server() -> &'static Arc<Server> {
        static S: OnceLock<Arc<Server>> = OnceLock::new();
        S.get_or_init(|| {
            let config = Config::load(None, &[]).unwrap();
            Server::with_mode(
                &config,
                escape_policy::Method::Ours,
                None,
                ServeMode::Sample,
                DEFAULT_TEMPERATURE,
                SafetyArgs::default(),
            )
            .unwrap()
        })
    }

    /// A reading as REP 117 allows it: any f32, the infinities and NaN included.
    fn reading() -> impl Strategy<Value = f32> {
        prop_oneof![
            6 => 0.0f32..12.0,
            1 => any::<f32>(),
            1 => Just(f32::INFINITY),
            1 => Just(f32::NEG_INFINITY),
            1 => Just(f32::NAN),
        ]
    }

    fn request() -> impl Strategy<Value = ActRequest> {
        (1usize..1500)
            .prop_flat_map(|n| {
                (
                    proptest::collection::vec(reading(), n),
                    -MAX_ANGLE..MAX_ANGLE,
                    // Any increment whose scan is at most one turn, either way round.
                    0.001f32..1.0,
                    any::<bool>(),
                    0.0f32..2.0,
                    0.01f32..1e6,
                    (-MAX_TARGET_M..MAX_TARGET_M, -MAX_TARGET_M..MAX_TARGET_M, -MAX_ANGLE..MAX_ANGLE),
                    0i32..3,
                    // A rotating lidar's turn (0 to 1 s) and the base's motion meanwhile.
                    (0.0f32..1.0, -0.5f32..0.5, -2.0f32..2.0),
                )
            })
            .prop_map(|(ranges, angle_min, frac, ccw, range_min, span, (x, y, theta), mode, (turn, v, w))| {
                let n = ranges.len() as f32;
                let inc = std::f32::consts::TAU / n * frac * if ccw { 1.0 } else { -1.0 };
                ActRequest {
                    scan: Some(LaserScan {
                        angle_min,
                        angle_max: angle_min + inc * (n - 1.0),
                        angle_increment: inc,
                        range_min,
                        range_max: range_min + span,
                        ranges,
                        time_increment: turn / n,
                    }),
                    target: Some(Pose2D { x, y, theta }),
                    mode,
                    measured_linear_x: Some(v),
                    measured_angular_z: Some(w),
                    ..ActRequest::default()
                }
            })
    }

    #[test]
    fn a_scans_time_increment_moves_its_readings_and_a_bad_one_is_refused() {
        let s = server();
        let n = 500;
        let inc = std::f32::consts::TAU / n as f32;
        // A wall 0.6 m ahead, read by a 5 Hz lidar while driving at it at 0.3 m/s: beam 0,
        // the oldest, saw it 6 cm further than it is now.
        let mut ranges: Vec<f32> = (0..n)
            .map(|j| {
                let c = (j as f32 * inc).cos();
                if c > 0.1 { 0.6 / c } else { 5.0 }
            })
            .collect();
        ranges[0] = 0.66;
        let scan = LaserScan {
            angle_increment: inc,
            range_min: 0.05,
            range_max: 8.0,
            ranges,
            time_increment: 0.2 / n as f32,
            ..LaserScan::default()
        };
        let still = s.read(&scan).unwrap();
        let driving = escape_sim::Motion {
            velocity: escape_sim::Action { w: 0.0, v: 0.3 },
            previous: escape_sim::Action { w: 0.0, v: 0.3 },
            latency: 0.0,
        };
        let moving = s.read_moving(&scan, &driving).unwrap();
        assert!((still.mask[0] - 0.66).abs() < 1e-4, "{}", still.mask[0]);
        assert!((moving.mask[0] - 0.6).abs() < 0.005, "moved to where the robot is: {}", moving.mask[0]);
        for bad in [-1e-3, f32::NAN, 0.01] {
            let e = s.read_moving(&LaserScan { time_increment: bad, ..scan.clone() }, &driving);
            let e = e.unwrap_err();
            assert!(e.message().contains("scan.time_increment"), "{e:?}");
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]

        /// Finite in, finite out: any scan REP 117 allows and any target within the limits
        /// gets an answer whose probabilities are finite, sum to 1 and are 0 on masked
        /// actions (all 0, and a stop, when every action is masked).
        #[test]
        fn any_valid_request_gets_a_finite_distribution(req in request()) {
            let r = server().act(&req).map_err(|e| TestCaseError::fail(format!("{e:?}")))?;
            prop_assert_eq!(r.probabilities.len(), 42);
            prop_assert_eq!(r.mask.len(), 42);
            prop_assert!(r.probabilities.iter().all(|p| p.is_finite() && (0.0..=1.0).contains(p)), "{:?}", r.probabilities);
            for (p, m) in r.probabilities.iter().zip(&r.mask) {
                prop_assert!(*m > 0.0 || *p == 0.0, "masked action with probability {p}");
            }
            let sum: f32 = r.probabilities.iter().sum();
            if r.blind {
                // A blind scan: a zero command, nothing probable, and the reason.
                prop_assert_eq!(sum, 0.0);
                prop_assert_eq!((r.angular_z, r.linear_x), (0.0, 0.0));
                prop_assert!(!r.blind_reason.is_empty());
            } else if r.all_masked {
                prop_assert_eq!(sum, 0.0);
                prop_assert_eq!((r.angular_z, r.linear_x), (0.0, 0.0));
            } else {
                prop_assert!((sum - 1.0).abs() < 1e-4, "probabilities sum to {sum}");
                prop_assert!(r.mask[r.action as usize] > 0.0, "chose masked action {}", r.action);
                // Safe to hold: the action slowed by exactly its mask fraction.
                let info = server().info();
                let (w, v) = (info.action_angular_z[r.action as usize], info.action_linear_x[r.action as usize]);
                prop_assert_eq!(r.safe_fraction, r.mask[r.action as usize]);
                prop_assert!((r.angular_z - w * r.safe_fraction).abs() < 1e-6 && (r.linear_x - v * r.safe_fraction).abs() < 1e-6,
                    "command ({}, {}) is not action {} ({w}, {v}) x {}", r.angular_z, r.linear_x, r.action, r.safe_fraction);
            }
            prop_assert!(r.angular_z.is_finite() && r.linear_x.is_finite());
        }

        /// A finite target beyond the limits is refused naming the field, never answered
        /// with NaN (1e20 m gave 42 NaN probabilities before the limits).
        #[test]
        fn targets_beyond_the_limits_are_invalid_arguments(x in prop_oneof![1.0e4f32..f32::MAX, -f32::MAX..-1.0e4f32]) {
            prop_assume!(x.abs() > MAX_TARGET_M);
            let req = ActRequest {
                scan: Some(LaserScan {
                    angle_min: 0.0,
                    angle_max: std::f32::consts::TAU,
                    angle_increment: std::f32::consts::TAU / 500.0,
                    range_min: 0.0,
                    range_max: 12.0,
                    ranges: vec![3.0; 500],
                    time_increment: 0.0,
                }),
                target: Some(Pose2D { x, y: 0.0, theta: 0.0 }),
                ..ActRequest::default()
            };
            let e = server().act(&req).expect_err("refused");
            prop_assert_eq!(e.code(), tonic::Code::InvalidArgument);
            prop_assert!(e.message().starts_with("target.x"), "{}", e.message());
        }
    }
}
