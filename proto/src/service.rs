//! What every escape service shares: logs, shutdown on SIGINT/SIGTERM, the status RPC,
//! Prometheus text over HTTP, gRPC health, retry backoff and the message-size limits.

use crate::v1::status_service_server::{StatusService, StatusServiceServer};
use crate::v1::{Status, StatusRequest};
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;
use tokio::sync::watch;

/// Largest gRPC message a service accepts or sends (a 4,096-transition insert batch or a
/// paper-sized weights message fit with room to spare).
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;

/// Counters of a service, as (name, value) pairs: names are snake_case, Prometheus-ready.
pub type Counters = Vec<(String, f64)>;
pub type CounterFn = Arc<dyn Fn() -> Counters + Send + Sync>;

/// Structured logs to stderr; `RUST_LOG` (e.g. `RUST_LOG=escape=debug`) picks the level,
/// info by default. Safe to call more than once.
pub fn init_logs() {
    init_logs_or("info")
}

/// [`init_logs`] with another default filter than `info` (used when `RUST_LOG` is unset).
pub fn init_logs_or(default: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    use std::io::IsTerminal;
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .try_init();
}

/// The tokio runtime of every escape service: two worker threads (this project's machines
/// have two cores; the learner's and the actors' work runs on threads of their own).
pub fn runtime() -> std::io::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()
}

/// A shutdown switch: `trigger` flips it, `wait` resolves once it has flipped.
#[derive(Clone)]
pub struct Shutdown {
    tx: Arc<watch::Sender<bool>>,
    rx: watch::Receiver<bool>,
}

impl Default for Shutdown {
    fn default() -> Self {
        Self::new()
    }
}

impl Shutdown {
    pub fn new() -> Self {
        let (tx, rx) = watch::channel(false);
        Self { tx: Arc::new(tx), rx }
    }
    pub fn trigger(&self) {
        let _ = self.tx.send(true);
    }
    pub fn is_triggered(&self) -> bool {
        *self.rx.borrow()
    }
    pub async fn wait(&self) {
        let mut rx = self.rx.clone();
        let _ = rx.wait_for(|&v| v).await;
    }
    /// As [`Shutdown::on_signals`], for a synchronous loop with no runtime of its own (PPO
    /// and `escape train --in-process`): the signals are watched on a thread of their own,
    /// and the loop polls [`Shutdown::is_triggered`].
    pub fn on_signals_in_thread(&self) {
        let s = self.clone();
        let spawned = std::thread::Builder::new().name("signals".into()).spawn(move || {
            let rt = match tokio::runtime::Builder::new_current_thread().enable_all().build() {
                Ok(rt) => rt,
                Err(e) => {
                    tracing::warn!("no signal handler (a runtime for it failed: {e}): Ctrl-C stops without a final checkpoint");
                    return;
                }
            };
            rt.block_on(async {
                let watch = Shutdown::new();
                watch.on_signals();
                watch.wait().await;
            });
            s.trigger();
        });
        if let Err(e) = spawned {
            tracing::warn!(
                "no signal handler (its thread failed: {e}): Ctrl-C stops without a final checkpoint"
            );
        }
    }
    /// Flips the switch on SIGINT (Ctrl-C) or SIGTERM.
    pub fn on_signals(&self) {
        let s = self.clone();
        tokio::spawn(async move {
            let ctrl_c = tokio::signal::ctrl_c();
            #[cfg(unix)]
            {
                let Ok(mut term) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
                else {
                    tracing::warn!(
                        "no SIGTERM handler could be installed: only SIGINT (Ctrl-C) shuts down cleanly"
                    );
                    if ctrl_c.await.is_ok() {
                        tracing::info!("SIGINT: shutting down");
                    }
                    s.trigger();
                    return;
                };
                tokio::select! {
                    _ = ctrl_c => tracing::info!("SIGINT: shutting down"),
                    _ = term.recv() => tracing::info!("SIGTERM: shutting down"),
                }
            }
            #[cfg(not(unix))]
            {
                let _ = ctrl_c.await;
            }
            s.trigger();
        });
    }
}

/// The status RPC of a service, from its counter function.
pub struct StatusSvc {
    role: String,
    started: Instant,
    counters: CounterFn,
}

impl StatusSvc {
    /// The status service of `role`, behind the token check ([`guarded`]).
    pub fn server(role: &str, counters: CounterFn) -> Guarded<StatusServiceServer<Self>> {
        guarded(StatusServiceServer::new(Self { role: role.into(), started: Instant::now(), counters }))
    }
}

pub use crate::security::{
    AuthChannel, Guarded, PERMISSION_DENIED, UNAUTHENTICATED, authed, guarded, has_token, read_token_file,
    require_full, set_token,
};

/// The counters every role shows beside its own.
fn common_counters(mut c: Counters) -> Counters {
    c.extend(crate::limits::counters());
    if has_token() {
        c.push(("unauthenticated_requests".into(), UNAUTHENTICATED.load(Ordering::Relaxed) as f64));
        c.push(("permission_denied_requests".into(), PERMISSION_DENIED.load(Ordering::Relaxed) as f64));
    }
    c.push(("tls".into(), crate::security::tls_server().level()));
    c
}

#[tonic::async_trait]
impl StatusService for StatusSvc {
    async fn get_status(
        &self,
        _: tonic::Request<StatusRequest>,
    ) -> Result<tonic::Response<Status>, tonic::Status> {
        Ok(tonic::Response::new(Status {
            role: self.role.clone(),
            counters: common_counters((self.counters)()).into_iter().collect(),
            uptime_seconds: self.started.elapsed().as_secs_f64(),
            version: env!("CARGO_PKG_VERSION").into(),
        }))
    }
}

/// The status counters that only ever grow (Prometheus counters, exported with `_total`);
/// every other one is a gauge. With the help line of each.
const MONOTONIC: &[(&str, &str)] = &[
    ("requests", "Act requests answered or refused"),
    ("invalid_requests", "requests refused as invalid (INVALID_ARGUMENT)"),
    ("reloads", "weights files reloaded"),
    ("reload_failures", "weights files that changed but could not be loaded (the old weights stay)"),
    ("nonfinite_outputs", "answers refused because the network's output was not finite"),
    ("inserted", "transitions inserted into the table"),
    ("sampled", "transitions sampled from the table"),
    ("evicted", "transitions evicted (FIFO)"),
    (
        "evicted_early",
        "transitions evicted before capacity newer ones came (observation ring full: observations not shared)",
    ),
    ("observations_stored", "observations written into the observation ring"),
    ("guided_inserted", "accepted transitions whose action the A* guide chose"),
    ("truncated_inserted", "accepted transitions whose episode the step limit cut"),
    ("rejected", "transitions rejected by validation"),
    ("rejected_by_actor", "transitions rejected by validation, by the actor that sent them"),
    (
        "refused_requests",
        "requests refused as a whole (too large, undecodable, another observation layout, a sample over the bound)",
    ),
    ("skipped_updates", "updates not applied because they were not finite (the last good parameters kept)"),
    (
        "refused_batches",
        "sampled batches refused as malformed (empty, a field of the wrong length, an action outside the table)",
    ),
    ("refused_connections", "connections closed at accept: the server already held its limit of connections"),
    ("idle_connections_closed", "connections closed after a time with nothing read from them"),
    ("refused_watchers", "weights streams refused: the learner already served its limit of watchers"),
    (
        "fused_fallbacks",
        "updates the fused CPU passes did not cover (computed with burn's autodiff instead; the reason is logged)",
    ),
    ("weights_rejected", "weights versions not taken (older than those held, or not loadable)"),
    ("versions_evaluated", "weights versions the evaluator evaluated (a Table I row each)"),
    ("checkpoints", "checkpoints written"),
    ("wal_syncs", "write-ahead log syncs (fdatasync)"),
    ("wal_entries", "write-ahead log entries appended"),
    ("wal_errors", "write-ahead log appends or syncs that failed"),
    (
        "wal_damaged_entries",
        "write-ahead log entries found damaged at start (dropped, or skipped by a salvage)",
    ),
    ("updates", "SAC updates"),
    ("env_steps", "environment steps"),
    ("episodes", "episodes finished"),
    ("guided_steps", "steps taken by the A* guide"),
    ("weights_updates", "weights versions received"),
    ("transitions_sent", "transitions sent to the replay"),
    ("transitions_acked", "transitions acknowledged by the replay"),
    ("transitions_rejected", "transitions the replay rejected"),
    ("reconnects", "reconnections after a lost connection"),
    ("weights_refused", "weights versions refused (another network config)"),
    (
        "undecodable_requests",
        "request bodies that were not a valid protobuf message of their type, or too large (INVALID_ARGUMENT)",
    ),
    ("unauthenticated_requests", "requests refused for a missing or wrong bearer token (UNAUTHENTICATED)"),
    (
        "permission_denied_requests",
        "requests refused because the token's scope does not allow them (PERMISSION_DENIED)",
    ),
    ("refusals_reported", "reports from actors that refuse the learner's weights (another network config)"),
    // Seconds and counts that only grow, exported as counters (they were gauges; issue #44).
    (
        "insert_blocked_seconds",
        "seconds inserts were held back by the rate limiter (the actors waiting for the learner)",
    ),
    (
        "sample_blocked_seconds",
        "seconds samples were held back by the rate limiter (the learner waiting for the actors)",
    ),
    ("sample_wait_seconds", "seconds the learner waited for sampled batches"),
    (
        "blind_scans",
        "scans answered with a zero command as blind (too few valid readings or beams, a contradicting angle_max)",
    ),
    ("gate_promoted", "versions the promotion gate promoted"),
    ("gate_refused", "versions the promotion gate refused"),
    // escape ros2
    ("ticks", "control intervals published (a Twist and a status each)"),
    ("actions", "control intervals that drove an action"),
    ("zero_twists", "zero Twists published (no goal, stale input, every action masked, goal reached)"),
    ("scans", "scans received"),
    ("odometry", "odometry messages received"),
    ("goals", "goals received"),
    ("refused_inputs", "control intervals whose scan or target the policy endpoint refused"),
    ("refused_odometry", "odometry messages refused (pose not finite or not a rotation)"),
    ("refused_goals", "goals refused (frame without TF, pose not finite)"),
    ("stale_inputs", "control intervals with a stale scan or odometry"),
    ("all_masked", "control intervals with every action masked"),
    ("goals_reached", "goals reached"),
    ("odometry_behind", "sim-time intervals acted on odometry older than the scan"),
];

/// A latency histogram in seconds, exported as a Prometheus histogram (`_bucket{le=..}`,
/// `_sum`, `_count`). Lock-free: an observation is two atomic adds.
pub struct Histogram {
    /// The full metric name, `escape_<role>_<what>_seconds`.
    pub name: &'static str,
    pub help: &'static str,
    counts: [AtomicU64; BOUNDS.len()],
    count: AtomicU64,
    sum_ns: AtomicU64,
}

/// Bucket upper bounds in seconds, 100 us to 10 s: one set for every histogram, so that
/// dashboards can compare them.
pub const BOUNDS: [f64; 16] =
    [0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0];

impl Histogram {
    pub const fn new(name: &'static str, help: &'static str) -> Self {
        Self {
            name,
            help,
            counts: [const { AtomicU64::new(0) }; BOUNDS.len()],
            count: AtomicU64::new(0),
            sum_ns: AtomicU64::new(0),
        }
    }

    pub fn observe(&self, d: Duration) {
        let s = d.as_secs_f64();
        if let Some(i) = BOUNDS.iter().position(|&b| s <= b) {
            self.counts[i].fetch_add(1, Ordering::Relaxed);
        }
        self.sum_ns.fetch_add(d.as_nanos().min(u64::MAX as u128) as u64, Ordering::Relaxed);
        self.count.fetch_add(1, Ordering::Relaxed);
    }

    pub fn count(&self) -> u64 {
        self.count.load(Ordering::Relaxed)
    }

    /// The upper bound of the bucket holding quantile `q` (0..1), or None if empty.
    pub fn quantile(&self, q: f64) -> Option<f64> {
        let n = self.count();
        if n == 0 {
            return None;
        }
        let want = (q * n as f64).ceil().max(1.0) as u64;
        let mut seen = 0;
        for (i, c) in self.counts.iter().enumerate() {
            seen += c.load(Ordering::Relaxed);
            if seen >= want {
                return Some(BOUNDS[i]);
            }
        }
        Some(f64::INFINITY)
    }

    /// The Prometheus text of this histogram.
    pub fn text(&self) -> String {
        let n = self.name;
        let mut s = format!("# HELP {n} {}.\n# TYPE {n} histogram\n", self.help);
        let mut cum = 0;
        for (b, c) in BOUNDS.iter().zip(&self.counts) {
            cum += c.load(Ordering::Relaxed);
            s.push_str(&format!("{n}_bucket{{le=\"{b}\"}} {cum}\n"));
        }
        let count = self.count();
        s.push_str(&format!("{n}_bucket{{le=\"+Inf\"}} {count}\n"));
        s.push_str(&format!("{n}_sum {}\n", self.sum_ns.load(Ordering::Relaxed) as f64 * 1e-9));
        s.push_str(&format!("{n}_count {count}\n"));
        s
    }
}

/// Time to answer one `Act` request (or one request of an `ActStream`), scan resampling,
/// mask and network included.
pub static SERVE_ACT_SECONDS: Histogram =
    Histogram::new("escape_serve_act_seconds", "Time to answer one Act request, in seconds");
/// Time of one learner update (a SAC gradient step on one batch).
pub static LEARNER_UPDATE_SECONDS: Histogram =
    Histogram::new("escape_learner_update_seconds", "Time of one SAC update, in seconds");
/// Time from an insert batch's arrival to its acknowledgement (rate limiter waits and the
/// write-ahead log's sync included).
pub static REPLAY_INSERT_SECONDS: Histogram = Histogram::new(
    "escape_replay_insert_seconds",
    "Time from an insert batch's arrival to its acknowledgement (limiter and log sync included), in seconds",
);
/// Time to answer one Sample request (rate limiter waits included).
pub static REPLAY_SAMPLE_SECONDS: Histogram = Histogram::new(
    "escape_replay_sample_seconds",
    "Time to answer one Sample request (limiter waits included), in seconds",
);

/// Every histogram; a role's metrics page shows those named `escape_<role>_...`.
pub static HISTOGRAMS: [&Histogram; 4] =
    [&SERVE_ACT_SECONDS, &LEARNER_UPDATE_SECONDS, &REPLAY_INSERT_SECONDS, &REPLAY_SAMPLE_SECONDS];

/// Counters in the Prometheus text exposition format, as `escape_<role>_<name>`: a HELP
/// and a TYPE line each, monotonic counts as counters named `..._total`, the rest gauges.
pub fn prometheus_text(role: &str, counters: &Counters) -> String {
    let mut s = String::new();
    let mut described = std::collections::BTreeSet::new();
    for (name, v) in counters {
        // `name{label="value"}`: one series of a family, described once.
        let (base, labels) = name.split_at(name.find('{').unwrap_or(name.len()));
        match MONOTONIC.iter().find(|(m, _)| *m == base) {
            Some((_, help)) => {
                let n = format!("escape_{role}_{base}_total");
                if described.insert(n.clone()) {
                    s.push_str(&format!("# HELP {n} {help}.\n# TYPE {n} counter\n"));
                }
                s.push_str(&format!("{n}{labels} {v}\n"));
            }
            None => {
                let n = format!("escape_{role}_{base}");
                if described.insert(n.clone()) {
                    let help = base.replace('_', " ");
                    s.push_str(&format!(
                        "# HELP {n} {role} {help} (as `escape status` shows it).\n# TYPE {n} gauge\n"
                    ));
                }
                s.push_str(&format!("{n}{labels} {v}\n"));
            }
        }
    }
    let prefix = format!("escape_{role}_");
    for h in HISTOGRAMS.iter().filter(|h| h.name.starts_with(&prefix)) {
        s.push_str(&h.text());
    }
    s
}

/// Serves `GET /metrics` (Prometheus text) and `GET /healthz` on `listener` until
/// `shutdown`. A tiny HTTP/1.1 responder: one request per connection.
pub async fn serve_metrics(listener: TcpListener, role: String, counters: CounterFn, shutdown: Shutdown) {
    loop {
        let (mut sock, _) = tokio::select! {
            r = listener.accept() => match r {
                Ok(c) => c,
                Err(e) => {
                    tracing::warn!("metrics: accept failed: {e}");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            },
            _ = shutdown.wait() => return,
        };
        let (role, counters) = (role.clone(), counters.clone());
        tokio::spawn(async move {
            let mut buf = vec![0u8; 4096];
            let n = match tokio::time::timeout(Duration::from_secs(5), sock.read(&mut buf)).await {
                Ok(Ok(n)) => n,
                _ => return,
            };
            let req = String::from_utf8_lossy(&buf[..n]);
            let path = req.split_whitespace().nth(1).unwrap_or("/");
            let (code, body) = match path {
                "/metrics" => ("200 OK", prometheus_text(&role, &common_counters(counters()))),
                "/healthz" => ("200 OK", "ok\n".to_string()),
                _ => ("404 Not Found", "try /metrics or /healthz\n".to_string()),
            };
            let resp = format!(
                "HTTP/1.1 {code}\r\ncontent-type: text/plain; version=0.0.4\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}",
                body.len()
            );
            let _ = sock.write_all(resp.as_bytes()).await;
        });
    }
}

/// Binds the metrics listener (if an address is given) and serves it in the background.
pub async fn spawn_metrics(
    addr: Option<SocketAddr>,
    role: &str,
    counters: CounterFn,
    shutdown: Shutdown,
) -> std::io::Result<Option<SocketAddr>> {
    let Some(addr) = addr else { return Ok(None) };
    let listener = TcpListener::bind(addr).await?;
    let local = listener.local_addr()?;
    tokio::spawn(serve_metrics(listener, role.to_string(), counters, shutdown));
    tracing::info!("metrics on http://{local}/metrics");
    Ok(Some(local))
}

/// Exponential backoff with a cap, for reconnecting to a server that is away.
#[derive(Debug, Clone)]
pub struct Backoff {
    next: Duration,
    first: Duration,
    max: Duration,
}

impl Backoff {
    pub fn new(first: Duration, max: Duration) -> Self {
        Self { next: first, first, max }
    }
    /// The wait before the next try (doubling each time, up to the cap).
    pub fn next_delay(&mut self) -> Duration {
        let d = self.next;
        self.next = (self.next * 2).min(self.max);
        d
    }
    pub fn reset(&mut self) {
        self.next = self.first;
    }
}

impl Default for Backoff {
    fn default() -> Self {
        Self::new(Duration::from_millis(100), Duration::from_secs(2))
    }
}

/// `host:port` or a bare port (then 127.0.0.1) to a socket address, with a clear error.
pub fn parse_listen(s: &str) -> Result<SocketAddr, ListenError> {
    if let Ok(port) = s.parse::<u16>() {
        return Ok(SocketAddr::from(([127, 0, 0, 1], port)));
    }
    s.parse().map_err(|error| ListenError { given: s.to_string(), error })
}

/// A listen address that is neither `host:port` with an IP host nor a bare port.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{given:?} is not an address like 127.0.0.1:50051 ({error})")]
pub struct ListenError {
    pub given: String,
    pub error: std::net::AddrParseError,
}

/// A client endpoint URL from `host:port` or a URL: `https://` when this process's clients
/// speak TLS (`--tls-ca`), `http://` otherwise.
pub fn endpoint_url(s: &str) -> String {
    if s.starts_with("http://") || s.starts_with("https://") {
        s.to_string()
    } else if crate::security::tls_client() {
        format!("https://{s}")
    } else {
        format!("http://{s}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_to_the_cap_and_resets() {
        let mut b = Backoff::new(Duration::from_millis(100), Duration::from_millis(350));
        let d: Vec<u128> = (0..4).map(|_| b.next_delay().as_millis()).collect();
        assert_eq!(d, vec![100, 200, 350, 350]);
        b.reset();
        assert_eq!(b.next_delay().as_millis(), 100);
    }

    #[test]
    fn histogram_buckets_are_cumulative_and_quantiles_read_them() {
        let h = Histogram::new("escape_test_seconds", "a test");
        assert_eq!(h.quantile(0.5), None);
        for ms in [0.05, 0.3, 0.3, 2.0, 20_000.0] {
            h.observe(Duration::from_secs_f64(ms * 1e-3));
        }
        let t = h.text();
        assert!(t.contains("escape_test_seconds_bucket{le=\"0.0001\"} 1\n"), "{t}");
        assert!(t.contains("escape_test_seconds_bucket{le=\"0.0005\"} 3\n"), "{t}");
        assert!(t.contains("escape_test_seconds_bucket{le=\"10\"} 4\n"), "{t}");
        assert!(t.contains("escape_test_seconds_bucket{le=\"+Inf\"} 5\n"), "{t}");
        assert!(t.contains("escape_test_seconds_count 5\n"), "{t}");
        assert_eq!(h.quantile(0.5), Some(0.0005));
        assert_eq!(h.quantile(0.8), Some(0.0025));
        assert_eq!(h.quantile(1.0), Some(f64::INFINITY));
    }

    #[test]
    fn prometheus_names_and_addresses() {
        let t = prometheus_text("replay", &vec![("size".into(), 3.0), ("inserted".into(), 7.0)]);
        // The replay's two histograms follow its counters; the other roles' do not.
        let (t, hist) =
            t.split_at(t.find("# HELP escape_replay_insert_seconds").expect("the insert histogram"));
        assert!(hist.contains("# TYPE escape_replay_sample_seconds histogram"));
        assert!(!hist.contains("escape_serve_act_seconds"));
        assert_eq!(
            t,
            "# HELP escape_replay_size replay size (as `escape status` shows it).\n# TYPE escape_replay_size gauge\nescape_replay_size 3\n\
             # HELP escape_replay_inserted_total transitions inserted into the table.\n# TYPE escape_replay_inserted_total counter\nescape_replay_inserted_total 7\n"
        );
        // Seconds that only grow are counters too (the limiter's waits: rate() is the share held).
        let t = prometheus_text("replay", &vec![("insert_blocked_seconds".into(), 1.5)]);
        assert!(t.contains("# TYPE escape_replay_insert_blocked_seconds_total counter\n"), "{t}");
        assert!(t.contains("escape_replay_insert_blocked_seconds_total 1.5\n"), "{t}");
        assert_eq!(parse_listen("9000").unwrap().to_string(), "127.0.0.1:9000");
        assert_eq!(parse_listen("0.0.0.0:1").unwrap().to_string(), "0.0.0.0:1");
        assert!(parse_listen("localhost").unwrap_err().to_string().contains("localhost"));
        assert_eq!(endpoint_url("127.0.0.1:5"), "http://127.0.0.1:5");
    }
}

/// HTTP/2 flow-control windows: a batch of 256 transitions is about 550 KB, far above
/// HTTP/2's default 64 KB stream window, which would cost a round trip per window.
pub const STREAM_WINDOW: u32 = 8 * 1024 * 1024;
pub const CONNECTION_WINDOW: u32 = 16 * 1024 * 1024;

/// A client endpoint for `addr` (host:port or URL) with escape's windows and timeouts, and
/// this process's TLS for an `https://` address.
pub fn endpoint(addr: &str) -> Result<tonic::transport::Endpoint, tonic::transport::Error> {
    let url = endpoint_url(addr);
    let mut e = tonic::transport::Endpoint::from_shared(url.clone())?
        .connect_timeout(Duration::from_secs(2))
        .initial_stream_window_size(STREAM_WINDOW)
        .initial_connection_window_size(CONNECTION_WINDOW)
        .tcp_nodelay(true);
    if url.starts_with("https://")
        && let Some(tls) = crate::security::client_tls()
    {
        e = e.tls_config(tls)?;
    }
    Ok(e)
}

/// A server builder with escape's windows, serving this process's TLS (if any; the
/// certificate and key were checked when it was set).
pub fn server() -> Result<tonic::transport::Server, tonic::transport::Error> {
    let l = crate::limits::limits();
    let s = tonic::transport::Server::builder()
        .initial_stream_window_size(STREAM_WINDOW)
        .initial_connection_window_size(CONNECTION_WINDOW)
        .max_concurrent_streams(l.max_streams_per_connection)
        .http2_keepalive_interval(l.keepalive)
        .http2_keepalive_timeout(l.keepalive)
        .tcp_nodelay(true);
    match crate::security::server_tls() {
        Some(tls) => s.tls_config(tls),
        None => Ok(s),
    }
}

/// The connections of `listener`, with Nagle's algorithm off (with it, small responses
/// wait for the peer's delayed ACK: 40 ms a call). A server's own `tcp_nodelay` setting
/// does not reach connections handed to it this way. Warns when the listener is reachable
/// beyond loopback without TLS or a token.
///
/// Each connection holds one of `server.max_connections` slots while it is open (one more
/// is closed as it is accepted) and is closed after `server.idle_timeout_s` with nothing read
/// ([`crate::limits`]).
pub fn incoming(
    listener: TcpListener,
) -> impl tokio_stream::Stream<Item = std::io::Result<crate::limits::Limited>> + Send + 'static {
    use tokio_stream::StreamExt;
    if let Ok(a) = listener.local_addr() {
        crate::security::warn_if_exposed(a);
    }
    let admission = crate::limits::Admission::new(crate::limits::limits());
    tokio_stream::wrappers::TcpListenerStream::new(listener).filter_map(move |s| {
        let s = match s {
            Ok(s) => s,
            Err(e) => return Some(Err(e)),
        };
        if let Err(e) = s.set_nodelay(true) {
            return Some(Err(e));
        }
        admission.admit(s).map(Ok)
    })
}

/// Why a client call to a service gave no answer: the address, and what failed.
#[derive(Debug, thiserror::Error)]
#[error("{addr}: {what}")]
pub struct ClientError {
    pub addr: String,
    pub what: String,
}

/// A call's error as a user can act on it: the message, what caused it (a TLS alert, a
/// protocol error) and, for the usual mistakes, which flag is missing.
pub fn explain(e: &tonic::Status) -> String {
    let mut what = crate::security::with_causes(e.message().to_string(), e);
    let tls = crate::security::tls_client();
    if !tls && (what.contains("h2 protocol error") || what.contains("connection closed")) {
        what.push_str(" (does the server speak TLS? then give its CA: --tls-ca)");
    } else if tls
        && (what.contains("CertificateRequired")
            || what.contains("HandshakeFailure")
            || what.contains("transport error"))
    {
        what.push_str(" (a server with mutual TLS wants a client certificate: --tls-cert and --tls-key)");
    }
    what
}

async fn connect_for(addr: &str, timeout: Duration) -> Result<tonic::transport::Channel, ClientError> {
    let err = |what: String| ClientError { addr: addr.to_string(), what };
    endpoint(addr)
        .map_err(|e| err(e.to_string()))?
        .connect_timeout(timeout)
        .timeout(timeout)
        .connect()
        .await
        .map_err(|e| err(format!("not reachable ({})", crate::security::source_chain(&e))))
}

/// The grpc.health.v1 `Check` of `service` ("" = the server as a whole) at `addr`: the
/// answer's name (`SERVING`, `NOT_SERVING`, ...).
pub async fn check_health(addr: &str, service: &str, timeout: Duration) -> Result<String, ClientError> {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};
    let ch = connect_for(addr, timeout).await?;
    let r = HealthClient::new(authed(ch))
        .check(HealthCheckRequest { service: service.to_string() })
        .await
        .map_err(|e| ClientError {
            addr: addr.to_string(),
            what: format!("health check: {}", explain(&e)),
        })?;
    let s = r.into_inner().status;
    Ok(ServingStatus::try_from(s).map_or_else(|_| format!("status {s}"), |x| x.as_str_name().to_string()))
}

/// The counters of any escape service at `addr` (`escape.v1.StatusService/GetStatus`).
pub async fn fetch_status(addr: &str, timeout: Duration) -> Result<Status, ClientError> {
    let ch = connect_for(addr, timeout).await?;
    Ok(crate::v1::status_service_client::StatusServiceClient::new(authed(ch))
        .get_status(StatusRequest {})
        .await
        .map_err(|e| ClientError { addr: addr.to_string(), what: explain(&e) })?
        .into_inner())
}

/// What [`follow_weights`] saw, for the follower's counters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FollowEvent {
    /// A weights message arrived (and was sent on).
    Weights,
    /// The stream broke or ended; reconnecting.
    Reconnect,
}

/// Follows the learner's weights at `url` into `tx` until `shutdown`: `WatchWeights` from
/// the newest version `tx` holds, reconnecting with backoff while the learner is away
/// (a warning at most every 10 s). It asks for network config `hash` as actor `id` (0 and 0:
/// any network, e.g. an evaluator). A learner that trains another network answers
/// FAILED_PRECONDITION: that ends the follow, and its message is returned.
pub async fn follow_weights(
    url: &str,
    (hash, id): (u64, u32),
    tx: &watch::Sender<Option<Arc<crate::v1::Weights>>>,
    shutdown: &Shutdown,
    mut on: impl FnMut(FollowEvent),
) -> Option<String> {
    use crate::v1::WatchRequest;
    use crate::v1::learner_client::LearnerClient;
    use tokio_stream::StreamExt;
    let mut backoff = Backoff::default();
    let mut warned = Instant::now() - Duration::from_secs(60);
    while !shutdown.is_triggered() {
        let after = tx.borrow().as_ref().map_or(0, |w| w.version);
        let attempt = async {
            let ch = endpoint(url)?.connect_timeout(Duration::from_secs(2)).connect().await?;
            let mut client = LearnerClient::new(authed(ch)).max_decoding_message_size(MAX_MESSAGE_BYTES);
            let req = WatchRequest { after_version: after, config_hash: hash, actor_id: id };
            Ok::<_, Box<dyn std::error::Error + Send + Sync>>(client.watch_weights(req).await?.into_inner())
        };
        let mut stream = match attempt.await {
            Ok(s) => s,
            Err(e) => {
                if let Some(s) = e.downcast_ref::<tonic::Status>()
                    && matches!(s.code(), tonic::Code::FailedPrecondition | tonic::Code::Unauthenticated)
                {
                    return Some(format!("the learner at {url} refuses: {}", s.message()));
                }
                if warned.elapsed() > Duration::from_secs(10) {
                    tracing::warn!(
                        "learner {url} unreachable ({e}); retrying, acting with the weights it has"
                    );
                    warned = Instant::now();
                }
                tokio::select! {
                    _ = tokio::time::sleep(backoff.next_delay()) => {}
                    _ = shutdown.wait() => return None,
                }
                continue;
            }
        };
        backoff.reset();
        loop {
            let m = tokio::select! {
                m = stream.next() => m,
                _ = shutdown.wait() => return None,
            };
            match m {
                Some(Ok(w)) => {
                    on(FollowEvent::Weights);
                    let _ = tx.send(Some(Arc::new(w)));
                }
                Some(Err(e)) => {
                    tracing::warn!("weights stream from {url}: {}; reconnecting", e.message());
                    break;
                }
                None => {
                    tracing::info!("weights stream from {url} ended; reconnecting");
                    break;
                }
            }
        }
        on(FollowEvent::Reconnect);
        tokio::time::sleep(backoff.next_delay()).await;
    }
    None
}

/// `--metrics ADDR` of a role: Prometheus text on `addr` (host:port, or a port on
/// 127.0.0.1), if given; the error names the flag and the address.
pub async fn metrics_flag(
    addr: Option<&str>,
    role: &str,
    counters: CounterFn,
    shutdown: Shutdown,
) -> Result<Option<SocketAddr>, String> {
    let Some(m) = addr else { return Ok(None) };
    let a = parse_listen(m).map_err(|e| format!("--metrics {m}: {e}"))?;
    spawn_metrics(Some(a), role, counters, shutdown).await.map_err(|e| format!("--metrics {m}: binding: {e}"))
}

/// gRPC health (the server as a whole SERVING) and the status RPC of `role` on `listener`,
/// until `shutdown`: for a role that serves nothing else (an actor with `--listen`).
pub async fn spawn_health_status(listener: TcpListener, role: &str, counters: CounterFn, shutdown: Shutdown) {
    let (health, health_svc) = tonic_health::server::health_reporter();
    health.set_service_status("", tonic_health::ServingStatus::Serving).await;
    let mut server = match server() {
        Ok(s) => s,
        Err(e) => {
            tracing::error!("{role} status port: {e}");
            return;
        }
    };
    let service = server
        .add_service(health_svc)
        .add_service(StatusSvc::server(role, counters))
        .serve_with_incoming_shutdown(incoming(listener), async move { shutdown.wait().await });
    tokio::spawn(service);
}
