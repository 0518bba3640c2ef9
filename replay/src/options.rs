//! What a replay is configured with: the `[replay]` section as the server takes it
//! ([`ReplayOptions`]) and the ranges a transition's numbers may have ([`FieldBounds`]).
//! Plain data, built without the `grpc` feature: `escape-config` composes them, and the
//! evaluator, which links the config, links no gRPC and no async runtime.

use crate::table::Layout;
use std::path::PathBuf;
use std::time::Duration;

/// The `[replay]` section of the config, plus what the server is told on its command line.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayOptions {
    pub layout: Layout,
    pub capacity: usize,
    pub min_size: u64,
    pub samples_per_insert: f64,
    pub error_buffer: f64,
    /// The largest sample request the limiter must allow (the learner's batch).
    pub batch: u64,
    pub prioritized: bool,
    pub priority_exponent: f64,
    /// Where checkpoints go (and are restored from on start); None: no checkpoints.
    pub checkpoint: Option<PathBuf>,
    pub checkpoint_every: Duration,
    pub seed: u64,
    /// Most transitions in one insert request.
    pub max_insert_batch: usize,
    /// With a checkpoint path: keep a write-ahead log beside it (`<checkpoint>.wal`) and
    /// acknowledge an insert only once it is on disk (see [`crate::wal`]).
    pub wal: bool,
    /// Most transitions in one sample request (whatever the rate limiter would allow).
    pub max_sample_batch: u64,
    /// What a transition's numbers may be (from the simulator's config): the rest is
    /// rejected, naming the field.
    pub bounds: FieldBounds,
    /// A write-ahead log damaged before its last entry: restore what is intact (keeping a
    /// copy of the file) instead of refusing to start.
    pub salvage: bool,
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
