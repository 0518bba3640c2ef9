//! The limits every gRPC server of the project keeps, so that clients that never read, never
//! speak or never leave cannot exhaust it: connections open at once (one more is closed as it
//! is accepted), streams per connection (HTTP/2's max concurrent streams), an idle timeout
//! (a connection nothing has been read from for that long is closed; a live client answers
//! the keepalive pings, so only a silent peer is cut off), HTTP/2 keepalive pings, and the
//! learner's watchers ([`ServerLimits::max_watchers`]). Set once at start from `[server]`
//! ([`set_limits`]); every count of what they cut off is a counter in status and metrics.

use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpStream;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tonic::transport::server::{Connected, TcpConnectInfo};

/// `[server]` as the servers read it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServerLimits {
    pub max_connections: usize,
    pub max_streams_per_connection: u32,
    pub max_watchers: usize,
    /// None: never.
    pub idle_timeout: Option<Duration>,
    /// None: no keepalive pings.
    pub keepalive: Option<Duration>,
}

impl Default for ServerLimits {
    /// The defaults of `[server]` in config/default.toml.
    fn default() -> Self {
        Self {
            max_connections: 1024,
            max_streams_per_connection: 256,
            max_watchers: 256,
            idle_timeout: Some(Duration::from_secs(120)),
            keepalive: Some(Duration::from_secs(30)),
        }
    }
}

static LIMITS: OnceLock<ServerLimits> = OnceLock::new();

/// Sets this process's limits (once, at start, before any server starts; later calls are
/// ignored and say so).
pub fn set_limits(limits: ServerLimits) {
    if LIMITS.set(limits).is_err() && LIMITS.get() != Some(&limits) {
        tracing::warn!("server limits were already set; {limits:?} ignored");
    }
}

/// This process's limits (the defaults where none were set).
pub fn limits() -> ServerLimits {
    *LIMITS.get_or_init(ServerLimits::default)
}

/// Connections closed at accept because the server held its limit.
pub static REFUSED_CONNECTIONS: AtomicU64 = AtomicU64::new(0);
/// Connections closed after `idle_timeout` with nothing read.
pub static IDLE_CONNECTIONS_CLOSED: AtomicU64 = AtomicU64::new(0);

/// The counters of the limits, for every role's status.
pub fn counters() -> Vec<(String, f64)> {
    vec![
        ("refused_connections".into(), REFUSED_CONNECTIONS.load(Ordering::Relaxed) as f64),
        ("idle_connections_closed".into(), IDLE_CONNECTIONS_CLOSED.load(Ordering::Relaxed) as f64),
    ]
}

/// One accepted connection: its slot among `max_connections` (freed when it closes) and its
/// idle timer, reset by every read.
pub struct Limited {
    io: TcpStream,
    idle: Option<(Duration, Pin<Box<tokio::time::Sleep>>)>,
    _slot: OwnedSemaphorePermit,
}

impl Limited {
    fn new(io: TcpStream, idle: Option<Duration>, slot: OwnedSemaphorePermit) -> Self {
        Self { io, idle: idle.map(|d| (d, Box::pin(tokio::time::sleep(d)))), _slot: slot }
    }
}

impl AsyncRead for Limited {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let before = buf.filled().len();
        let this = &mut *self;
        match Pin::new(&mut this.io).poll_read(cx, buf) {
            Poll::Ready(r) => {
                if let Some((d, sleep)) = &mut this.idle
                    && buf.filled().len() > before
                {
                    sleep.as_mut().reset(tokio::time::Instant::now() + *d);
                }
                Poll::Ready(r)
            }
            Poll::Pending => {
                let idle = match &mut this.idle {
                    Some((d, sleep)) => {
                        if sleep.as_mut().poll(cx).is_pending() {
                            return Poll::Pending;
                        }
                        *d
                    }
                    None => return Poll::Pending,
                };
                IDLE_CONNECTIONS_CLOSED.fetch_add(1, Ordering::Relaxed);
                let peer = this.io.peer_addr().map_or_else(|_| "?".into(), |a| a.to_string());
                tracing::info!(
                    "closing connection from {peer}: nothing read for {} s (server.idle_timeout_s)",
                    idle.as_secs()
                );
                Poll::Ready(Err(std::io::Error::new(
                    std::io::ErrorKind::TimedOut,
                    format!("nothing read for {} s (server.idle_timeout_s)", idle.as_secs()),
                )))
            }
        }
    }
}

impl AsyncWrite for Limited {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.io).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.io).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.io).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.io).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }
}

impl Connected for Limited {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.io.connect_info()
    }
}

/// Admits accepted connections up to `max_connections` at once, each with the idle timeout.
pub(crate) struct Admission {
    slots: Arc<Semaphore>,
    max: usize,
    idle: Option<Duration>,
}

impl Admission {
    pub(crate) fn new(l: ServerLimits) -> Self {
        Self {
            slots: Arc::new(Semaphore::new(l.max_connections)),
            max: l.max_connections,
            idle: l.idle_timeout,
        }
    }

    /// The connection, or None (it is closed: dropped) when the server holds its limit.
    pub(crate) fn admit(&self, io: TcpStream) -> Option<Limited> {
        match Arc::clone(&self.slots).try_acquire_owned() {
            Ok(slot) => Some(Limited::new(io, self.idle, slot)),
            Err(_) => {
                let n = REFUSED_CONNECTIONS.fetch_add(1, Ordering::Relaxed) + 1;
                if n.is_power_of_two() {
                    let peer = io.peer_addr().map_or_else(|_| "?".into(), |a| a.to_string());
                    tracing::warn!(
                        "connection from {peer} closed: {} connections open, the limit (server.max_connections); \
                         {n} refused in all",
                        self.max
                    );
                }
                None
            }
        }
    }
}
