//! What a replay is configured with: its section of the config file, `[replay]`
//! ([`ReplayConfig`], owned here and composed by `escape-config`), what the server is
//! started with on top of it ([`ReplayOptions`]) and the ranges a transition's numbers may
//! have ([`FieldBounds`]).
//! Plain data, built without the `grpc` feature: `escape-config` composes them, and the
//! evaluator, which links the config, links no gRPC and no async runtime.

use crate::table::Layout;
use std::path::PathBuf;
use std::time::Duration;

/// `[replay]`: the replay's table, its rate limiter (Reverb's `SampleToInsertRatio`), its
/// checkpoints and the limits of a request. `escape-config` validates it with the learner's
/// batch (the limiter refuses a band that could deadlock).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReplayConfig {
    /// Transitions the table holds; the oldest go first (FIFO) when it is full.
    pub capacity: usize,
    /// Transitions in the table before the first sample is allowed.
    pub min_size: u64,
    /// Transitions sampled per transition inserted, on average (the update-to-data ratio
    /// times the batch); 0 = no ratio (samples and inserts never wait for each other).
    pub samples_per_insert: f64,
    /// How far (in transitions sampled) the samples may run ahead of or behind the ratio
    /// before the limiter holds one side back; at least one batch's worth more than
    /// `samples_per_insert`, or it could deadlock.
    pub error_buffer: f64,
    /// Sample by priority (|TD error|^exponent) instead of uniformly.
    pub prioritized: bool,
    /// The exponent of prioritised sampling (0 = uniform, 1 = proportional).
    pub priority_exponent: f64,
    /// Seconds between the server's checkpoints (one is also written on shutdown).
    pub checkpoint_every_s: u64,
    /// Most transitions in one insert request.
    pub max_insert_batch: usize,
    /// With a checkpoint path: keep a write-ahead log beside it (`<checkpoint>.wal`) and
    /// acknowledge an insert only once it is on disk (see `wal`).
    pub wal: bool,
    /// Most transitions in one sample request (whatever the rate limiter would allow).
    pub max_sample_batch: u64,
    /// A write-ahead log damaged before its last entry: restore what is intact (keeping a
    /// copy of the file) instead of refusing to start.
    pub salvage: bool,
    /// A queue instead of a replay (Reverb's queue table, for on-policy learners: PPO across
    /// processes): samples take the oldest items in insertion order, each once; inserts
    /// wait while `capacity` items wait to be sampled (the queue holds the actors back).
    /// `min_size`, `samples_per_insert`, `error_buffer` and `prioritized` do not apply.
    /// Restarted from its checkpoint and log, it serves again what it had served after the
    /// last sample count it wrote (every second), at most `capacity` items: at least once,
    /// never lost.
    pub queue: bool,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        Self {
            capacity: 200_000,
            min_size: 5000,
            samples_per_insert: 16.0,
            error_buffer: 40960.0,
            prioritized: false,
            priority_exponent: 0.6,
            checkpoint_every_s: 300,
            max_insert_batch: 4096,
            wal: true,
            max_sample_batch: 8192,
            salvage: false,
            queue: false,
        }
    }
}

impl ReplayConfig {
    /// The records the table keeps: `capacity`, twice that as a queue (the sampled half
    /// stays until newer items need its slots, so that an item waiting to be sampled never
    /// gives up its slot or its observations' for another: see `Table`'s early eviction).
    pub fn table_slots(&self) -> usize {
        if self.queue { self.capacity.saturating_mul(2) } else { self.capacity }
    }

    /// The interval between checkpoints (at least a second).
    pub fn checkpoint_every(&self) -> Duration {
        Duration::from_secs(self.checkpoint_every_s.max(1))
    }
}

/// What the server is started with: its `[replay]` section and what follows from the rest
/// of the run (the table's layout, the learner's batch, the bounds of a transition) or is
/// told on its command line (the checkpoint path, the seed).
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayOptions {
    pub config: ReplayConfig,
    pub layout: Layout,
    /// The largest sample request the limiter must allow (the learner's batch).
    pub batch: u64,
    /// Where checkpoints go (and are restored from on start); None: no checkpoints.
    pub checkpoint: Option<PathBuf>,
    pub seed: u64,
    /// What a transition's numbers may be (from the simulator's config): the rest is
    /// rejected, naming the field.
    pub bounds: FieldBounds,
}

/// The ranges a simulator of the run's config can produce, checked on every insert.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldBounds {
    /// |reward| of one step at most (every reward term and the largest terminal reward).
    pub reward: f32,
    /// The target's first value (distance / distance_scale) at most.
    pub target_distance: f32,
}

impl FieldBounds {
    /// No bound but finiteness.
    pub const ANY: FieldBounds = FieldBounds { reward: f32::MAX, target_distance: f32::MAX };
}
