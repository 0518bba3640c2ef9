//! # escape-actor
//!
//! What an actor does, as a library: [`pool::EnvPool`] steps the environments of the
//! training tasks ([`pool::TaskPool`]: the corridors of the fixed set and the scene families,
//! drawn by weight) with one batched inference and the A* guide. [`remote`] is the
//! distributed actor (`escape actor`): it follows the learner's weights
//! (`escape.v1.Learner/WatchWeights`) and streams what the pool yields to the replay
//! (`escape.v1.Replay/Insert`), holding each batch until it is acknowledged and sending it
//! again after a reconnect; `escape train --in-process` and PPO feed their own learners
//! (escape-learner) from the same pool.
//!
//! [`acting::Actor::step`] is the one actor loop both run: the environments restarted and
//! stepped with the weights of a [`WeightsSource`] (the gRPC follower, or the learner in the
//! same process), every transition handed to an [`Adder`].
//!
//! Invariant: an environment is only stepped through [`pool::EnvPool::step`], after
//! [`pool::EnvPool::reset_finished`]; the same seed, tasks and policy give the same steps.
//! A batch is dropped by the remote actor only once the replay has acknowledged it (or, on
//! shutdown, after a logged 5 s flush).

pub mod acting;
pub mod pool;
pub mod remote;

pub use acting::{Actor, WeightsSource};

pub use pool::{
    EnvPool, Outcomes, Stepped, Task, TaskPool, scene_cache_file, task_from, training_tasks,
    training_tasks_cached,
};

/// Where an actor's transitions go: the replay over gRPC ([`remote::GrpcAdder`]: insert
/// requests held until acknowledged) or a table in the same process (escape-learner's
/// `LocalReplay`). An actor steps its [`EnvPool`] and adds what it yields, whichever it is.
pub trait Adder {
    /// Adds one stepped transition, chosen by weights `version`; may wait (backpressure).
    /// An error means the destination is gone.
    fn add(&mut self, s: &Stepped, version: u64) -> anyhow::Result<()>;
    /// Hands over whatever is held back (the end of a run).
    fn flush(&mut self) -> anyhow::Result<()>;
}

/// The one insert form of a stepped transition, for every adder: the remote actor sends it
/// over the wire, the in-process replay runs it through the server's own check
/// (`escape_replay::codec::validate`) into its table, so both store the same record and
/// count the same guided and truncated steps.
pub fn transition(s: &Stepped, version: u64) -> escape_proto::v1::Transition {
    escape_proto::v1::Transition {
        observation: Some(escape_replay::wire::observation(&s.obs)),
        action: s.action as u32,
        reward: s.reward,
        terminated: s.terminated,
        truncated: s.truncated,
        next_observation: Some(escape_replay::wire::observation(&s.next)),
        weights_version: version,
        guided: s.guided,
        priority: 0.0,
    }
}
