//! The `escape` binary's library: its subcommands as modules, so that the fuzz targets
//! (`fuzz/`) and the binary share them. `src/main.rs` is the command line.

pub use escape_config as config;
pub use escape_replay::wire;

pub mod actor;
pub mod bench;
pub mod eval;
pub mod learner;
pub mod render;
pub mod scenarios;
pub mod serve;
pub mod services;
pub mod train;
