//! What every escape service shares: logs, shutdown on SIGINT/SIGTERM, the status RPC,
//! Prometheus text over HTTP, gRPC health, retry backoff and the message-size limits.

use crate::v1::status_service_server::{StatusService, StatusServiceServer};
use crate::v1::{Status, StatusRequest};
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};
use tokio::net::TcpListener;
use tokio::sync::watch;

/// Largest gRPC message a service accepts or sends (a 4,096-transition insert batch or a
/// paper-sized weights message fit with room to spare).
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;

/// Counters of a service, as (name, value) pairs: names are snake_case, Prometheus-ready.
pub type Counters = Vec<(String, f64)>;
pub type CounterFn = Arc<dyn Fn() -> Counters + Send + Sync>;

/// A panic on any thread of any role stops the whole process, loudly: the panic's message
/// (Rust's own report), an ERROR line naming the thread, and exit status 101. A worker thread
/// that dies alone (the learner's update thread, a tokio task) would otherwise leave a process
/// whose health still says SERVING while nothing moves. A panic a GPU probe expects and catches
/// (`expected()` true: `escape_policy::device::probing`) passes through.
pub fn stop_on_panic(expected: fn() -> bool) {
    let report = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        report(info);
        if expected() {
            return;
        }
        let thread = std::thread::current();
        let name = thread.name().unwrap_or("unnamed");
        let at = info.location().map(|l| format!(" at {}:{}", l.file(), l.line())).unwrap_or_default();
        tracing::error!("thread '{name}' panicked{at}; stopping the process (exit status 101)");
        std::process::exit(101);
    }));
}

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
pub(crate) fn common_counters(mut c: Counters) -> Counters {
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

pub use crate::metrics::{
    BOUNDS, HISTOGRAMS, Histogram, LEARNER_UPDATE_SECONDS, REPLAY_INSERT_SECONDS, REPLAY_SAMPLE_SECONDS,
    SERVE_ACT_SECONDS, prometheus_text, serve_metrics, spawn_metrics,
};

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
    fn listen_addresses_and_urls() {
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

/// `escape status ADDR`: the counters of the service at `addr`, sorted by name, as a table
/// (or one JSON object with `json`).
pub async fn status_text(addr: &str, json: bool, timeout: Duration) -> Result<String, ClientError> {
    let s = fetch_status(addr, timeout).await?;
    let mut counters: Vec<_> = s.counters.into_iter().collect();
    counters.sort_by(|a, b| a.0.cmp(&b.0));
    if json {
        let map: serde_json::Map<String, serde_json::Value> =
            counters.iter().map(|(k, v)| (k.clone(), serde_json::json!(v))).collect();
        let all = serde_json::json!({"role": s.role, "uptime_seconds": s.uptime_seconds, "version": s.version, "counters": map});
        return Ok(all.to_string());
    }
    let mut out = format!("{} at {addr} (escape {}, up {:.0} s)", s.role, s.version, s.uptime_seconds);
    for (k, v) in counters {
        out.push_str(&format!("\n  {k:<28} {v}"));
    }
    Ok(out)
}

/// `escape health ADDR`: the grpc.health.v1 answer of `service` at `addr` as a line, and
/// whether it is SERVING (a line naming the failure otherwise).
pub fn health_line(addr: &str, service: &str, timeout: Duration) -> (String, bool) {
    let answer = runtime().map_err(|e| e.to_string()).and_then(|rt| {
        rt.block_on(check_health(
            addr,
            service,
            timeout.clamp(Duration::from_millis(100), Duration::from_secs(600)),
        ))
        .map_err(|e| e.to_string())
    });
    match answer {
        Ok(s) => (format!("{addr}: {s}"), s == "SERVING"),
        Err(e) => (e, false),
    }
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
) -> Result<Option<SocketAddr>, MetricsFlagError> {
    let Some(m) = addr else { return Ok(None) };
    let a = parse_listen(m).map_err(|e| MetricsFlagError::Address { given: m.to_string(), source: e })?;
    spawn_metrics(Some(a), role, counters, shutdown)
        .await
        .map_err(|e| MetricsFlagError::Bind { given: m.to_string(), source: e })
}

/// Binds `--listen ADDR` for `what` (a role's name, in the error).
pub async fn bind(addr: &str, what: &str) -> Result<TcpListener, BindError> {
    let a = parse_listen(addr).map_err(|e| BindError::Address { what: what.to_string(), source: e })?;
    TcpListener::bind(a).await.map_err(|e| BindError::Bind { what: what.to_string(), addr: a, source: e })
}

/// Why a role could not listen ([`bind`]).
#[derive(Debug, thiserror::Error)]
pub enum BindError {
    #[error("{what}: --listen: {source}")]
    Address { what: String, source: ListenError },
    #[error("{what}: binding {addr}: {source}")]
    Bind { what: String, addr: SocketAddr, source: std::io::Error },
}

/// A [`CounterFn`] reading `f` of a shared value (a role's stats, a core).
pub fn counter_fn<T: Send + Sync + 'static>(x: &Arc<T>, f: fn(&T) -> Vec<(String, f64)>) -> CounterFn {
    let x = Arc::clone(x);
    Arc::new(move || f(&x))
}

/// Why `--metrics ADDR` could not be served ([`metrics_flag`]).
#[derive(Debug, thiserror::Error)]
pub enum MetricsFlagError {
    #[error("--metrics {given}: {source}")]
    Address { given: String, source: ListenError },
    #[error("--metrics {given}: binding: {source}")]
    Bind { given: String, source: std::io::Error },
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
