//! # escape-policy
//!
//! The escape policy and its learning: the transformer network of the paper
//! ([`network`]), its forward and backward passes written out for the CPU ([`fused`]),
//! discrete soft actor-critic with action masking ([`sac`]: the losses once, the update on
//! autodiff or on the fused passes), PPO ([`ppo`]), inference ([`inference`]), the byte
//! formats of weights and checkpoints ([`weights`]) and ONNX export ([`onnx`]). Built on
//! burn with the CPU `flex` backend; GPU backends are features. It knows nothing of gRPC or
//! of the simulator: observations come in as flat vectors.
//!
//! Without its default feature `net` the crate is only what needs no burn: the network's
//! config ([`PolicyConfig`], [`config_hash`]), the [`Method`]s and the [`Batch`] layout (what
//! the config loader and the transition codec use; the fuzz targets build that alone).

pub mod batch;
pub mod config;
#[cfg(feature = "net")]
pub mod device;
#[cfg(feature = "net")]
pub mod errors;
#[cfg(feature = "net")]
pub mod fused;
#[cfg(feature = "net")]
pub mod inference;
pub mod method;
#[cfg(feature = "net")]
pub mod network;
#[cfg(feature = "net")]
pub mod onnx;
#[cfg(feature = "net")]
pub mod ppo;
#[cfg(feature = "net")]
pub mod sac;
#[cfg(feature = "net")]
pub mod weights;

pub use batch::{Batch, BatchError};
pub use config::{Activation, ObservationShape, PolicyConfig, PpoConfig, config_hash};
pub use method::Method;
#[cfg(feature = "net")]
pub use sac::{Sac, UpdateStats};
