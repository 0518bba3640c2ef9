//! What every training loop of `escape train` shares besides the periodic evaluation
//! (`escape_eval::periodic`): the stop on a signal.

use escape_proto::service::Shutdown;

/// Ctrl-C or SIGTERM for the loops that run without a runtime (PPO, `--in-process`): they
/// stop at the end of the rollout or step in hand and write their checkpoint, so a stop
/// loses nothing trained (as the services do).
pub(super) fn signal_stop() -> Shutdown {
    let stop = Shutdown::new();
    stop.on_signals_in_thread();
    stop
}
