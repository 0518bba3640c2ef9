//! # escape-actor
//!
//! What an actor does, as a library: [`pool::EnvPool`] steps the environments of the
//! training tasks ([`pool::TaskPool`]: the corridors of the fixed set and the scene families,
//! drawn by weight) with one batched inference and the A* guide. `escape actor` streams what
//! it yields to the replay over gRPC; `escape train --in-process` and PPO feed their own
//! learners from the same pool.
//!
//! Invariant: an environment is only stepped through [`pool::EnvPool::step`], after
//! [`pool::EnvPool::reset_finished`]; the same seed, tasks and policy give the same steps.

pub mod pool;

pub use pool::{EnvPool, Outcomes, Stepped, Task, TaskPool, task_from, training_tasks};
