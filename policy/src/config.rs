//! Every hyperparameter of the network and of discrete SAC, one field each (config section
//! `[policy]`), with the method presets of the paper's ablations.

use serde::{Deserialize, Serialize};

/// A configuration value that cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid config: {field} {problem}")]
pub struct PolicyConfigError {
    pub field: String,
    pub problem: String,
}

/// `[ppo]`: PPO's own knobs, for the on-policy comparison (the network's and the discount
/// come from [`PolicyConfig`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Steps of every environment per rollout (a rollout is `rollout x envs` transitions).
    pub rollout: usize,
    /// GAE lambda.
    pub lambda: f32,
    /// Clip range of the probability ratio.
    pub clip: f32,
    /// Entropy bonus weight.
    pub entropy_weight: f32,
    /// Value loss weight.
    pub value_weight: f32,
    /// Passes over each rollout.
    pub epochs: usize,
    /// Minibatch size.
    pub minibatch: usize,
    /// Rollouts at the start of a run from trained actor weights (`escape train
    /// --init-weights`) in which only the critic learns, so that the actor's first updates
    /// see advantages from a critic that fits it.
    pub critic_warmup: usize,
    /// Across processes (`escape learner --method ppo` on a queue): the most updates a
    /// rollout's acting weights may be behind the learner's. Newer rows are corrected by
    /// PPO's own importance ratio (against the acting weights' probability, recomputed
    /// from the learner's copy of them); older ones are dropped, counted (`stale_dropped`).
    pub max_lag: usize,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            rollout: 128,
            lambda: 0.95,
            clip: 0.2,
            entropy_weight: 0.01,
            value_weight: 0.5,
            epochs: 4,
            minibatch: 256,
            critic_warmup: 8,
            max_lag: 4,
        }
    }
}

impl PpoConfig {
    /// Checks every field; the error names the first wrong one.
    pub fn validate(&self) -> Result<(), PolicyConfigError> {
        let bad = |field: &str, problem: String| PolicyConfigError { field: format!("ppo.{field}"), problem };
        if self.rollout == 0 || self.epochs == 0 || self.minibatch == 0 {
            return Err(bad(
                "rollout/epochs/minibatch",
                format!(
                    "must each be at least 1 (got {}, {}, {})",
                    self.rollout, self.epochs, self.minibatch
                ),
            ));
        }
        for (name, v) in [("lambda", self.lambda), ("clip", self.clip)] {
            if !(v.is_finite() && v > 0.0 && v <= 1.0) {
                return Err(bad(name, format!("must be in (0, 1] (got {v})")));
            }
        }
        for (name, v) in [("entropy_weight", self.entropy_weight), ("value_weight", self.value_weight)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(name, format!("must be a finite number >= 0 (got {v})")));
            }
        }
        Ok(())
    }
}

/// The network and the algorithm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    /// Token width of the transformer.
    pub d_model: usize,
    /// Transformer encoder layers.
    pub layers: usize,
    /// Attention heads (must divide d_model).
    pub heads: usize,
    /// Feed-forward width inside each layer.
    pub d_ff: usize,
    /// Hidden width of the per-part token MLPs and of the head.
    pub hidden: usize,
    /// The nonlinearity of the token MLPs, the head and the transformer's feed-forward
    /// layers.
    pub activation: Activation,
    /// Dropout inside the transformer (0 for RL: the targets are noisy enough).
    pub dropout: f64,
    /// Feed the action mask to the network as a token (off for the SAC and SAC-HY ablations).
    pub mask_input: bool,
    /// Give invalid actions probability 0 (off for SAC and SAC-HY).
    pub masking: bool,
    /// Discount.
    pub gamma: f32,
    /// Adam learning rate of actor, critics and temperature.
    pub lr: f64,
    /// Polyak factor of the target critics.
    pub tau: f32,
    /// Samples per update.
    pub batch: usize,
    /// Target entropy = ratio * ln(number of valid actions), per state.
    pub target_entropy_ratio: f32,
    /// Initial temperature alpha.
    pub initial_alpha: f32,
    /// Gradient norm clip (0 = off).
    pub grad_clip: f32,
}

impl Default for PolicyConfig {
    /// The CPU-sized default (see BENCHMARKS.md for its update rate).
    fn default() -> Self {
        Self {
            d_model: 64,
            layers: 1,
            heads: 4,
            d_ff: 128,
            hidden: 64,
            activation: Activation::Relu,
            dropout: 0.0,
            mask_input: true,
            masking: true,
            gamma: 0.99,
            lr: 3e-4,
            tau: 0.005,
            batch: 256,
            target_entropy_ratio: 0.5,
            initial_alpha: 0.2,
            grad_clip: 10.0,
        }
    }
}

impl PolicyConfig {
    /// The paper-sized network (d_model 128, 2 layers, 4 heads, feed-forward 256), for GPU users.
    pub fn paper() -> Self {
        Self { d_model: 128, layers: 2, heads: 4, d_ff: 256, hidden: 128, ..Self::default() }
    }

    pub fn validate(&self) -> Result<(), PolicyConfigError> {
        let bad = |field: &str, problem: String| {
            Err(PolicyConfigError { field: format!("policy.{field}"), problem })
        };
        for (f, v) in [
            ("d_model", self.d_model),
            ("layers", self.layers),
            ("heads", self.heads),
            ("d_ff", self.d_ff),
            ("hidden", self.hidden),
            ("batch", self.batch),
        ] {
            if v == 0 || v > 1 << 16 {
                return bad(f, format!("must be in 1..=65536 (got {v})"));
            }
        }
        if !self.d_model.is_multiple_of(self.heads) {
            return bad("heads", format!("must divide d_model ({} % {} != 0)", self.d_model, self.heads));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad("dropout", format!("must be in [0, 1) (got {})", self.dropout));
        }
        if !(self.gamma > 0.0 && self.gamma < 1.0) {
            return bad("gamma", format!("must be in (0, 1) (got {})", self.gamma));
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad("lr", format!("must be a finite number > 0 (got {})", self.lr));
        }
        if !(self.tau > 0.0 && self.tau <= 1.0) {
            return bad("tau", format!("must be in (0, 1] (got {})", self.tau));
        }
        if !(self.target_entropy_ratio.is_finite() && self.target_entropy_ratio >= 0.0) {
            return bad("target_entropy_ratio", format!("must be >= 0 (got {})", self.target_entropy_ratio));
        }
        if !(self.initial_alpha.is_finite() && self.initial_alpha > 0.0) {
            return bad("initial_alpha", format!("must be > 0 (got {})", self.initial_alpha));
        }
        if !(self.grad_clip.is_finite() && self.grad_clip >= 0.0) {
            return bad("grad_clip", format!("must be >= 0 (got {})", self.grad_clip));
        }
        Ok(())
    }
}

/// A network nonlinearity.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    /// max(0, x): the cheapest on the CPU (no erf per element, forward or backward).
    Relu,
    /// x Phi(x), exact (erf), burn's transformer default.
    Gelu,
}

/// The shape of an observation, which the network's input layers depend on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct ObservationShape {
    pub beams: usize,
    pub target: usize,
    pub actions: usize,
}

/// FNV-1a over the network's architecture and the observation shape: weights carry it, and
/// a network built from a different config refuses them.
pub fn config_hash(config: &PolicyConfig, shape: &ObservationShape) -> u64 {
    // GELU was the only nonlinearity before `activation` existed: it adds nothing to the
    // text, so weights written then keep their hash.
    let activation = match config.activation {
        Activation::Gelu => "",
        Activation::Relu => " activation=relu",
    };
    let text = format!(
        "d_model={} layers={} heads={} d_ff={} hidden={} mask_input={} beams={} target={} actions={}{activation}",
        config.d_model,
        config.layers,
        config.heads,
        config.d_ff,
        config.hidden,
        config.mask_input,
        shape.beams,
        shape.target,
        shape.actions
    );
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in text.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}
