//! # escape-eval
//!
//! The evaluator of `escape`: evaluation episodes drawn from the fixed test set
//! ([`episodes`]), the methods it compares — the rule-based baselines now, trained policies
//! later — behind one interface ([`method::Method`]), the episode runner on several threads
//! ([`run`]), the paper's Tables I and II ([`report`]) and episode logs in MCAP that
//! Foxglove opens ([`mcap_log`]). It knows nothing of gRPC.

pub mod episodes;
pub mod mcap_log;
pub mod method;
pub mod report;
pub mod run;

use serde::{Deserialize, Serialize};

/// The evaluator's knobs (config section `[eval]`).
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
