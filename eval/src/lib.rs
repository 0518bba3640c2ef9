//! # escape-eval
//!
//! The evaluator of `escape`: evaluation episodes drawn from the fixed test set
//! ([`episodes`]), the methods it compares — the rule-based baselines and trained policies
//! ([`policy`]) — behind one interface ([`method::Method`]), the episode runner on several
//! threads ([`run`]), the paper's Tables I and II ([`report`]), episode logs in MCAP that
//! Foxglove opens ([`mcap_log`]), pictures of scenarios and trajectories ([`render`]), and
//! the simulator's and planner's benchmarks ([`bench`]). It knows nothing of gRPC.
//!
//! Invariant: the same config and seed give the same episodes and the same figures,
//! whatever the number of threads.

pub mod bench;
pub mod efficiency;
pub mod episodes;
pub mod files;
pub mod gate;
pub mod mcap_log;
pub mod method;
pub mod periodic;
pub mod policy;
pub mod render;
pub mod report;
pub mod run;
pub mod scenes;
pub mod tables;
pub mod tensorboard;
