//! The `escape` binary's library: its subcommands as modules (the command line, config
//! loading and the wiring of the role crates). `src/main.rs` is the command line.

pub use escape_config as config;
pub use escape_replay::wire;

pub mod bench;
pub mod certs;
pub mod eval;
pub mod scenarios;
pub mod services;
pub mod train;
