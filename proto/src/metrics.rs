//! The metrics page of every role (`--metrics ADDR`: `GET /metrics`), encoded by
//! prometheus-client in the OpenMetrics text format Prometheus reads: each status counter a
//! typed family (a counter where it only grows, [`MONOTONIC`], a gauge otherwise), the
//! latency histograms, `escape_build_info` and the process's `process_*` figures. The
//! names are those of the hand-written exposition before it (issue #44 item 7): a counter
//! family `escape_<role>_<name>` with the series `escape_<role>_<name>_total`.

use crate::service::{CounterFn, Counters, Shutdown, common_counters};
use prometheus_client::collector::Collector;
use prometheus_client::encoding::text::encode;
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric, NoLabelSet};
use prometheus_client::metrics::MetricType;
use prometheus_client::metrics::counter::ConstCounter;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::registry::Registry;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;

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
    (
        "queue_skipped",
        "queue items never served: gone from the table before a restored sample count reached them",
    ),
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

/// A role's counters as they are at one scrape, encoded as typed families by
/// prometheus-client: each series of a status counter (`name` or `name{label="value"}`)
/// as `escape_<role>_<name>`, a counter (`..._total`) where the name is in [`MONOTONIC`],
/// a gauge otherwise; the role's histograms; `escape_build_info`; the process's own
/// figures (`process_*`, read from /proc where there is one).
#[derive(Debug)]
struct Scrape {
    role: String,
    counters: Counters,
}

/// One series of a family: its labels and its value.
type Series = (Vec<(String, String)>, f64);

/// `name{k="v",...}` split into the family name and its labels.
fn series(name: &str) -> (&str, Vec<(String, String)>) {
    let Some(open) = name.find('{') else { return (name, Vec::new()) };
    let inner = name[open + 1..].trim_end_matches('}');
    let labels = inner
        .split(',')
        .filter_map(|kv| kv.split_once('='))
        .map(|(k, v)| (k.trim().to_string(), v.trim().trim_matches('"').to_string()))
        .collect();
    (&name[..open], labels)
}

impl Collector for Scrape {
    fn encode(&self, mut encoder: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        // The series of one family, contiguous, in the order the role lists them.
        let mut families: Vec<(&str, Vec<Series>)> = Vec::new();
        for (name, v) in &self.counters {
            let (base, labels) = series(name);
            match families.iter_mut().find(|(b, _)| *b == base) {
                Some((_, s)) => s.push((labels, *v)),
                None => families.push((base, vec![(labels, *v)])),
            }
        }
        let role = &self.role;
        for (base, all) in families {
            let name = format!("escape_{role}_{base}");
            match MONOTONIC.iter().find(|(m, _)| *m == base) {
                Some((_, help)) => {
                    let mut family = encoder.encode_descriptor(&name, help, None, MetricType::Counter)?;
                    for (labels, v) in all {
                        ConstCounter::new(v).encode(family.encode_family(&labels)?)?;
                    }
                }
                None => {
                    let help = format!("{role} {} (as `escape status` shows it)", base.replace('_', " "));
                    let mut family = encoder.encode_descriptor(&name, &help, None, MetricType::Gauge)?;
                    for (labels, v) in all {
                        ConstGauge::new(v).encode(family.encode_family(&labels)?)?;
                    }
                }
            }
        }
        let prefix = format!("escape_{role}_");
        for h in HISTOGRAMS.iter().filter(|h| h.name.starts_with(&prefix)) {
            let mut buckets: Vec<(f64, u64)> =
                BOUNDS.iter().zip(&h.counts).map(|(b, c)| (*b, c.load(Ordering::Relaxed))).collect();
            let count = h.count();
            let within: u64 = buckets.iter().map(|b| b.1).sum();
            // The last bucket, above the largest bound: `le="+Inf"`.
            buckets.push((f64::INFINITY, count.saturating_sub(within)));
            let sum = h.sum_ns.load(Ordering::Relaxed) as f64 * 1e-9;
            let mut family = encoder.encode_descriptor(h.name, h.help, None, MetricType::Histogram)?;
            family.encode_histogram::<NoLabelSet>(sum, count, &buckets, None)?;
        }
        let mut info = encoder.encode_descriptor(
            "escape_build_info",
            "the escape build serving these metrics (1, labelled with its version and role)",
            None,
            MetricType::Gauge,
        )?;
        let labels = [("version", env!("CARGO_PKG_VERSION")), ("role", role.as_str())];
        ConstGauge::new(1i64).encode(info.encode_family(&labels)?)?;
        if let Some(p) = Process::read() {
            let gauges = [
                ("process_resident_memory_bytes", "resident memory size in bytes", p.rss_bytes),
                ("process_virtual_memory_bytes", "virtual memory size in bytes", p.vsize_bytes),
                (
                    "process_start_time_seconds",
                    "start time of the process since the Unix epoch in seconds",
                    p.start_s,
                ),
                ("process_open_fds", "number of open file descriptors", p.open_fds),
                ("process_threads", "number of OS threads in the process", p.threads),
            ];
            for (name, help, v) in gauges {
                ConstGauge::new(v).encode(encoder.encode_descriptor(
                    name,
                    help,
                    None,
                    MetricType::Gauge,
                )?)?;
            }
            let cpu = encoder.encode_descriptor(
                "process_cpu_seconds",
                "total user and system CPU time spent in seconds",
                None,
                MetricType::Counter,
            )?;
            ConstCounter::new(p.cpu_s).encode(cpu)?;
        }
        Ok(())
    }
}

/// The process's figures of the Prometheus client libraries' `process_*` metrics, from
/// Linux's /proc (None elsewhere).
struct Process {
    rss_bytes: f64,
    vsize_bytes: f64,
    start_s: f64,
    open_fds: f64,
    threads: f64,
    cpu_s: f64,
}

impl Process {
    fn read() -> Option<Self> {
        // /proc/self/stat: the fields after the command's closing parenthesis, from field 3.
        let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
        let f: Vec<&str> = stat[stat.rfind(')')? + 2..].split_whitespace().collect();
        let field = |n: usize| f.get(n - 3).and_then(|v| v.parse::<f64>().ok());
        // USER_HZ: 100 on every Linux architecture escape runs on.
        let tick = 100.0;
        let boot = std::fs::read_to_string("/proc/stat")
            .ok()?
            .lines()
            .find_map(|l| l.strip_prefix("btime ").and_then(|v| v.trim().parse::<f64>().ok()))?;
        let rss_kb = std::fs::read_to_string("/proc/self/status").ok()?.lines().find_map(|l| {
            l.strip_prefix("VmRSS:")
                .and_then(|v| v.split_whitespace().next())
                .and_then(|v| v.parse::<f64>().ok())
        })?;
        Some(Self {
            rss_bytes: rss_kb * 1024.0,
            vsize_bytes: field(23)?,
            start_s: boot + field(22)? / tick,
            open_fds: std::fs::read_dir("/proc/self/fd").map_or(0, |d| d.count()) as f64,
            threads: field(20)?,
            cpu_s: (field(14)? + field(15)?) / tick,
        })
    }
}

/// The metrics page of `role` with `counters` (see [`Scrape`]), in the OpenMetrics text
/// format ([`CONTENT_TYPE`]) that Prometheus reads.
pub fn prometheus_text(role: &str, counters: &Counters) -> String {
    let mut registry = Registry::default();
    registry.register_collector(Box::new(Scrape { role: role.to_string(), counters: counters.clone() }));
    let mut s = String::new();
    // Writing into a String does not fail; a collector's error would be a bug of the above.
    if let Err(e) = encode(&mut s, &registry) {
        tracing::error!("metrics: encoding failed: {e}");
    }
    s
}

/// The content type of [`prometheus_text`].
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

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
            let kind = if path == "/metrics" { CONTENT_TYPE } else { "text/plain; charset=utf-8" };
            let resp = format!(
                "HTTP/1.1 {code}\r\ncontent-type: {kind}\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}",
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_buckets_are_cumulative_and_quantiles_read_them() {
        let h = Histogram::new("escape_test_seconds", "a test");
        assert_eq!(h.quantile(0.5), None);
        for ms in [0.05, 0.3, 0.3, 2.0, 20_000.0] {
            h.observe(Duration::from_secs_f64(ms * 1e-3));
        }
        assert_eq!(h.count(), 5);
        assert_eq!(h.quantile(0.5), Some(0.0005));
        assert_eq!(h.quantile(0.8), Some(0.0025));
        assert_eq!(h.quantile(1.0), Some(f64::INFINITY));
    }

    #[test]
    fn prometheus_names_types_and_histograms() {
        REPLAY_INSERT_SECONDS.observe(Duration::from_micros(300));
        let counters = vec![
            ("size".into(), 3.0),
            ("inserted".into(), 7.0),
            ("rejected_by_actor{actor=\"4\"}".into(), 2.0),
        ];
        let t = prometheus_text("replay", &counters);
        // The replay's two histograms follow its counters; the other roles' do not.
        let (t, rest) =
            t.split_at(t.find("# HELP escape_replay_insert_seconds").expect("the insert histogram"));
        assert!(rest.contains("# TYPE escape_replay_sample_seconds histogram"), "{rest}");
        assert!(rest.contains("escape_replay_insert_seconds_bucket{le=\"0.0005\"} "), "{rest}");
        assert!(rest.contains("escape_replay_insert_seconds_bucket{le=\"+Inf\"} "), "{rest}");
        assert!(!rest.contains("escape_serve_act_seconds"));
        assert!(t.contains("# TYPE escape_replay_size gauge\nescape_replay_size 3"), "{t}");
        // Monotonic counts are counters: the family's TYPE, the series `_total`.
        assert!(t.contains("# TYPE escape_replay_inserted counter\nescape_replay_inserted_total 7"), "{t}");
        assert!(t.contains("escape_replay_rejected_by_actor_total{actor=\"4\"} 2"), "{t}");
        // Seconds that only grow are counters too (the limiter's waits: rate() is the share held).
        let t = prometheus_text("replay", &vec![("insert_blocked_seconds".into(), 1.5)]);
        assert!(t.contains("# TYPE escape_replay_insert_blocked_seconds counter\n"), "{t}");
        assert!(t.contains("escape_replay_insert_blocked_seconds_total 1.5\n"), "{t}");
        // The build and the process.
        assert!(t.contains("escape_build_info{version=\""), "{t}");
        assert!(t.contains("role=\"replay\"} 1"), "{t}");
        if cfg!(target_os = "linux") {
            assert!(t.contains("# TYPE process_resident_memory_bytes gauge\n"), "{t}");
            assert!(t.contains("process_cpu_seconds_total "), "{t}");
        }
        assert!(t.ends_with("# EOF\n"), "{t}");
    }
}
