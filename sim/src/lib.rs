//! # escape-sim
//!
//! The 2D world of `escape`: a square differential-drive robot with a 2D lidar in a world of
//! boxes, convex polygons and discs; the paper's 42-action set with its precomputed action
//! mask; the observation, reward and episode of `docs/SPEC.md`. Pure Rust — no async, no gRPC —
//! so that it can be used on its own (a notebook-style experiment, a benchmark, a robot's
//! own safety check).
//!
//! ```
//! use escape_sim::{Env, EnvSpec, Pose, SimConfig, World, Obstacle};
//! use glam::Vec2;
//! use std::sync::Arc;
//!
//! let spec = EnvSpec::new(SimConfig::default()).unwrap();
//! let world = Arc::new(World::new(vec![Obstacle::rect(Vec2::new(1.0, 0.0), Vec2::new(0.1, 1.0), 0.0)]).unwrap());
//! let mut env = Env::new(spec, 42);
//! let obs = env.reset(world, Pose::new(0.0, 0.0, 0.0), Pose::new(0.0, 0.5, 0.0)).unwrap();
//! assert_eq!(obs.lidar.len(), 500);
//! assert_eq!(obs.mask.len(), 42);
//! let step = env.step(0).unwrap(); // rotate left in place
//! assert!(step.outcome.is_none());
//! ```
//!
//! Frames follow ROS REP 103: x forward, y left, angles counter-clockwise, SI units.

pub mod actions;
pub mod base;
pub mod clutter;
pub mod config;
pub mod episode;
pub mod files;
pub mod geometry;
pub mod grid;
pub mod laserscan;
pub mod lidar;
pub mod mask;
pub mod observation;
pub mod parallel;
pub mod planning;
pub mod randomise;
pub mod reward;
pub mod robot;
pub mod safety;
pub mod scenario;
pub mod sensing;
pub mod world;

pub use actions::{Action, ActionSet};
pub use config::{ConfigError, ScenarioConfig, SimConfig};
pub use episode::{Env, EnvSpec, SimError, Step};
pub use geometry::Pose;
pub use lidar::{Lidar, Scan};
pub use mask::{ActionMask, MaskTable};
pub use observation::Observation;
pub use reward::{Outcome, RewardParts};
pub use robot::{Footprint, arc};
pub use safety::{Motion, SafeCommands};
pub use world::{Obstacle, ObstacleError, World};
