//! escape-replay: the replay server of the distributed trainer (Reverb's model, one table).
//!
//! - [`table`]: fixed-size records in ring arrays, FIFO eviction, uniform or prioritised
//!   sampling, a checkpoint byte format.
//! - [`limiter`]: the samples-per-insert rate limiter, refusing configurations that could
//!   deadlock.
//! - [`server`]: validation on insert, waiting on the limiter, periodic and final
//!   checkpoints, the escape.v1.Replay gRPC service.
//! - [`wal`]: the write-ahead log: an insert is acknowledged once it is on disk (group
//!   commit), and a restart replays the log after the last checkpoint.
//!
//! It knows nothing of burn or of the simulator: a transition is bytes and floats of a
//! [`table::Layout`].
//!
//! The `grpc` feature (on by default) is the server and its wire: [`server`], the checks
//! of [`codec`], [`wal`], [`wire`], [`bench`] and [`serve`]. Without it the crate is the
//! table (with the record bytes of its checkpoints), the limiter and the [`options`], with
//! no gRPC and no async runtime: what `escape-config` (and through it the evaluator) needs.

#[cfg(feature = "grpc")]
pub mod bench;
pub mod codec;
pub mod limiter;
pub mod options;
#[cfg(feature = "grpc")]
pub mod server;
pub mod table;
#[cfg(feature = "grpc")]
pub mod wal;
#[cfg(feature = "wire")]
pub mod wire;

#[cfg(feature = "grpc")]
use escape_proto::service::{MAX_MESSAGE_BYTES, Shutdown, StatusSvc};
#[cfg(feature = "grpc")]
use escape_proto::v1::replay_server::ReplayServer;
#[cfg(feature = "grpc")]
use std::sync::Arc;
#[cfg(feature = "grpc")]
use tokio::net::TcpListener;

pub use options::{FieldBounds, ReplayConfig, ReplayOptions};
#[cfg(feature = "grpc")]
pub use server::{CheckpointError, Checkpointed, ReplayCore, ReplayService, StartError};

/// Serves `core` on `listener` (Replay, Status and gRPC health) until `shutdown`, then
/// writes a final checkpoint (if the replay has a checkpoint path).
#[cfg(feature = "grpc")]
pub async fn serve(
    core: Arc<ReplayCore>,
    listener: TcpListener,
    shutdown: Shutdown,
) -> Result<(), tonic::transport::Error> {
    let (health, health_svc) = tonic_health::server::health_reporter();
    health.set_serving::<ReplayServer<ReplayService>>().await;
    let counters = {
        let core = Arc::clone(&core);
        Arc::new(move || core.counters()) as escape_proto::service::CounterFn
    };
    let svc = ReplayServer::new(ReplayService { core: Arc::clone(&core), shutdown: shutdown.clone() })
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    tokio::spawn(Arc::clone(&core).tick(shutdown.clone()));
    {
        let (core, shutdown) = (Arc::clone(&core), shutdown.clone());
        tokio::spawn(async move {
            shutdown.wait().await;
            core.close();
        });
    }
    let s = shutdown.clone();
    let result = escape_proto::service::server()?
        .add_service(health_svc)
        .add_service(StatusSvc::server("replay", counters))
        .add_service(escape_proto::service::guarded(svc))
        .serve_with_incoming_shutdown(
            escape_proto::service::incoming(listener),
            async move { s.wait().await },
        )
        .await;
    if core.options.checkpoint.is_some() {
        let c = Arc::clone(&core);
        match tokio::task::spawn_blocking(move || c.checkpoint()).await {
            Ok(Ok(server::Checkpointed { path, items, .. })) => {
                tracing::info!("final checkpoint: {items} transitions in {path}")
            }
            Ok(Err(e)) => tracing::error!("final checkpoint failed: {e}"),
            Err(e) => tracing::error!("final checkpoint task failed: {e}"),
        }
    }
    result
}

/// `escape replay`: a replay of `options` served on `listen` (metrics on `metrics` when
/// given) until SIGINT or SIGTERM, then its final checkpoint; logs to stderr.
#[cfg(feature = "grpc")]
pub fn run_service(listen: &str, metrics: Option<&str>, options: ReplayOptions) -> anyhow::Result<()> {
    use escape_proto::service;
    service::init_logs();
    let c = options.config.clone();
    service::runtime()?.block_on(async {
        let core = ReplayCore::start(options)?;
        let listener = service::bind(listen, "escape replay").await?;
        let shutdown = Shutdown::new();
        shutdown.on_signals();
        let counters = service::counter_fn(&core, ReplayCore::counters);
        service::metrics_flag(metrics, "replay", counters, shutdown.clone()).await?;
        tracing::info!(
            "replay on {} (capacity {}, min_size {}, samples_per_insert {})",
            listener.local_addr()?,
            c.capacity,
            c.min_size,
            c.samples_per_insert
        );
        serve(core, listener, shutdown).await?;
        Ok(())
    })
}
