//! # escape-policy
//!
//! The escape policy and its learning: the transformer network of the paper
//! ([`network`]), discrete soft actor-critic with action masking ([`sac`]), inference
//! ([`inference`]), and the byte formats of weights and checkpoints ([`weights`]). Built on
//! burn with the CPU `flex` backend; GPU backends are features. It knows nothing of gRPC or
//! of the simulator: observations come in as flat vectors.

pub mod config;
pub mod inference;
pub mod network;
pub mod ppo;
pub mod sac;
pub mod weights;

pub use config::{Activation, ObservationShape, PolicyConfig, config_hash};
pub use sac::{Batch, Sac, UpdateStats};
