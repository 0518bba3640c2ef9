//! # escape-evaluator
//!
//! The evaluator role: [`run`] follows a learner's weights broadcast
//! (`escape.v1.Learner/WatchWeights`) and scores each newer version on the test set — a
//! row of a Markdown table and of a CSV each, MCAP logs of its episodes (the newest
//! `keep_mcap` kept), health and status on a port of its own. With a gate folder
//! ([`GateArgs`], [`Promoter`]) it also judges each version for promotion: scored on the
//! gate's scene set, on the accel base with a noisy lidar, in the served mode, against the
//! reference (the shipped checkpoint, then each version promoted), recorded in
//! `promotions.jsonl` — what `escape serve --promoted` serves. [`promote`] is the same
//! verdict on weights files (`escape eval --promote DIR --checkpoint W...`).
//!
//! Invariants: a version is evaluated at most once and never one older than the last
//! evaluated; weights that do not load are said and counted (`weights_rejected`), and the
//! evaluator goes on; a gate it cannot write stops it with the reason (nothing could be
//! promoted).

use anyhow::{Context, Result, bail};
use escape_config::Config;
use escape_eval::policy::eval_weights;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};

/// What the evaluator follows and where its results go (`escape eval --follow`'s flags).
#[derive(Debug, Clone)]
pub struct Follow {
    /// The learner's address (host:port or URL).
    pub learner: String,
    /// Health and status on this address (None: none).
    pub listen: Option<String>,
    /// The network the weights are decoded with.
    pub method: escape_policy::Method,
    /// Episodes per category of the test set.
    pub per_category: usize,
    /// Threads (0: every core).
    pub threads: usize,
    /// MCAP logs of each version's episodes here, the newest `keep_mcap` kept (0: all).
    pub mcap: Option<PathBuf>,
    pub keep_mcap: usize,
    /// A row per version appended here.
    pub csv: PathBuf,
    /// The promotion gate, if any.
    pub gate: Option<GateArgs>,
    /// What each version is scored on, how often, and the target that times the run.
    pub scoring: Scoring,
}

/// What the follower scores each version on (`--scenarios`, `--policy-mode sample`), how
/// often (`--every`) and the quality whose first version it records (`--target`): the
/// cluster's time to quality (`scripts/cluster-time-to-quality.sh`).
#[derive(Debug, Clone, Default)]
pub struct Scoring {
    /// A scene file or folder (a row per family: the set layout of the CSV, as
    /// `escape train`'s eval.csv); None with `temperature` None: the test set's Table I row.
    pub scenarios: Option<PathBuf>,
    /// Sampled at this temperature, as `escape serve` answers (None: greedy).
    pub temperature: Option<f32>,
    /// At least this many seconds from one evaluation's start to the next (0: back to back).
    pub every_s: f64,
    /// [success] or [success, SPL]: the first version at least this good is recorded
    /// ([`TARGET_DIR`] beside the CSV, the status's `target_version`). Empty: none.
    pub target: Vec<f64>,
}

impl Scoring {
    /// The set layout (a scene set, or sampling) instead of the test set's Table I row.
    fn set_layout(&self) -> bool {
        self.scenarios.is_some() || self.temperature.is_some()
    }

    /// From `escape eval --follow`'s mode flags: greedy, or sampled at one temperature, on
    /// the masked base only (`masked`: no --base, --latency or --base-accel); the rest is
    /// set by the caller and checked by [`run`].
    pub fn from_flags(
        mode: escape_eval::policy::PolicyMode,
        temperatures: &[f32],
        masked: bool,
    ) -> Result<Self> {
        use escape_eval::policy::PolicyMode;
        if !masked {
            bail!(
                "--follow scores on the masked base (the gate, --promote, scores as serve answers): drop --base, --latency and --base-accel"
            );
        }
        let temperature = match (mode, temperatures) {
            (PolicyMode::Greedy, _) => None,
            (PolicyMode::Sample, [t]) => Some(*t),
            (PolicyMode::Sample, _) => bail!("--follow samples at one --temperature, not {temperatures:?}"),
            (PolicyMode::Both, _) => bail!("--follow scores in one mode: --policy-mode greedy or sample"),
        };
        Ok(Self { temperature, ..Self::default() })
    }

    /// Bad values, named by their flags.
    pub fn validate(&self) -> Result<()> {
        if !(self.every_s.is_finite() && self.every_s >= 0.0) {
            bail!("--every {}: seconds, 0 or more", self.every_s);
        }
        if let Some(t) = self.temperature
            && !(t.is_finite() && t > 0.0)
        {
            bail!("--temperature {t}: above 0 to sample (--policy-mode greedy for the most likely action)");
        }
        escape_eval::periodic::check_goal("--target", &self.target)?;
        escape_eval::periodic::check_scenes("--scenarios", self.scenarios.as_deref())?;
        Ok(())
    }

    fn describe(&self) -> String {
        format!(
            "{} ({})",
            self.scenarios.as_ref().map_or("the test set".into(), |d| d.display().to_string()),
            self.temperature.map_or("greedy".into(), |t| format!("sampled at T = {t}"))
        )
    }

    fn reached(&self, success: f64, spl: f64) -> bool {
        escape_eval::periodic::reaches(&self.target, success, spl)
    }
}

/// The folder beside the follower's CSV that holds the first version reaching `--target`:
/// `actor.weights`, the run's `config.toml` (so `escape eval --checkpoint` reads its
/// network) and `reached.txt` (version, when its weights arrived, its scores).
pub const TARGET_DIR: &str = "target";

const TABLE_HEADER: &str = "unix_seconds,weights_version,simple,N,N+C,N+C+S,N+C+S+L,total,spl";
const SET_HEADER: &str =
    "unix_seconds,received_unix_seconds,weights_version,set,mode,episodes,success,spl,groups";

/// Opens the follower's CSV for appending, with `header` written when it is new; refuses a
/// file that holds rows of another layout (another --follow-csv, or remove it).
fn open_csv(path: &std::path::Path, header: &str) -> Result<std::fs::File> {
    use std::io::BufRead;
    use std::io::Write;
    let first = std::fs::File::open(path).ok().and_then(|f| std::io::BufReader::new(f).lines().next()?.ok());
    if let Some(first) = first
        && first != header
    {
        bail!(
            "--follow-csv {}: its rows have another layout ({first}); this evaluation writes {header}: pick another file or remove it",
            path.display()
        );
    }
    let new = std::fs::metadata(path).map_or(true, |m| m.len() == 0);
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))?;
    if new {
        writeln!(f, "{header}")?;
    }
    Ok(f)
}

/// A version's result, as the follower records it.
struct Scored {
    version: u64,
    success: f64,
    spl: f64,
    /// The Markdown row printed.
    line: String,
    /// The CSV row (without the time columns).
    row: String,
}

/// The target's record of an earlier start: (version, received unix seconds).
fn target_reached(dir: &std::path::Path) -> Option<(u64, u64)> {
    let text = std::fs::read_to_string(dir.join("reached.txt")).ok()?;
    let mut fields = text.split_whitespace();
    Some((
        fields.next()?.strip_prefix("version=")?.parse().ok()?,
        fields.next()?.strip_prefix("received=")?.parse().ok()?,
    ))
}

/// The promotion gate: its folder, its rule and its scene set.
#[derive(Debug, Clone)]
pub struct GateArgs {
    pub dir: PathBuf,
    pub rule: escape_eval::gate::Rule,
    /// Scenes per family of the gate set written when `scenarios` is None.
    pub per_group: usize,
    /// Another scene set to judge on (a folder of scenario files).
    pub scenarios: Option<PathBuf>,
}

/// Deletes the oldest `v<VERSION>.mcap` files in `dir` beyond the newest `keep` (by version).
pub fn prune_mcap(dir: &std::path::Path, keep: usize) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    let mut logs: Vec<(u64, PathBuf)> = entries
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let v = name.strip_prefix('v')?.strip_suffix(".mcap")?.parse().ok()?;
            Some((v, e.path()))
        })
        .collect();
    logs.sort();
    let extra = logs.len().saturating_sub(keep);
    for (_, path) in logs.into_iter().take(extra) {
        match std::fs::remove_file(&path) {
            Ok(()) => tracing::info!("deleted {} (--keep-mcap {keep})", path.display()),
            Err(e) => tracing::warn!("deleting {}: {e}", path.display()),
        }
    }
}

/// What the evaluator shows on its status port (`escape status`, `/metrics`).
#[derive(Default)]
pub struct FollowStats {
    evaluated: AtomicU64,
    weights_rejected: AtomicU64,
    version: AtomicU64,
    /// f64 bits.
    success: AtomicU64,
    spl: AtomicU64,
    /// With --promote: versions promoted and refused, the last promoted (0: none yet), and
    /// the reference (f64 bits) a version is held to.
    promoted: AtomicU64,
    refused: AtomicU64,
    promoted_version: AtomicU64,
    reference_success: AtomicU64,
    reference_spl: AtomicU64,
    /// With --target: the first version that reached it (0: none yet) and when its weights
    /// arrived (unix seconds).
    target_version: AtomicU64,
    target_received: AtomicU64,
}

impl FollowStats {
    fn record(&self, version: u64, success: f64, spl: f64) {
        self.evaluated.fetch_add(1, Ordering::Relaxed);
        self.version.store(version, Ordering::Relaxed);
        self.success.store(success.to_bits(), Ordering::Relaxed);
        self.spl.store(spl.to_bits(), Ordering::Relaxed);
    }
    pub fn counters(&self) -> Vec<(String, f64)> {
        let f = |a: &AtomicU64| f64::from_bits(a.load(Ordering::Relaxed));
        vec![
            ("versions_evaluated".into(), self.evaluated.load(Ordering::Relaxed) as f64),
            ("weights_rejected".into(), self.weights_rejected.load(Ordering::Relaxed) as f64),
            ("weights_version".into(), self.version.load(Ordering::Relaxed) as f64),
            ("success".into(), f(&self.success)),
            ("spl".into(), f(&self.spl)),
            ("gate_promoted".into(), self.promoted.load(Ordering::Relaxed) as f64),
            ("gate_refused".into(), self.refused.load(Ordering::Relaxed) as f64),
            ("gate_promoted_version".into(), self.promoted_version.load(Ordering::Relaxed) as f64),
            ("gate_reference_success".into(), f(&self.reference_success)),
            ("gate_reference_spl".into(), f(&self.reference_spl)),
            ("target_version".into(), self.target_version.load(Ordering::Relaxed) as f64),
            ("target_received_unix_seconds".into(), self.target_received.load(Ordering::Relaxed) as f64),
        ]
    }

    fn reference(&self, r: &escape_eval::gate::Score) {
        self.reference_success.store(r.success.to_bits(), Ordering::Relaxed);
        self.reference_spl.store(r.spl.unwrap_or(f64::NAN).to_bits(), Ordering::Relaxed);
    }
}

/// The promotion gate of `escape eval --follow --promote` and `escape eval --promote`.
pub struct Promoter {
    gate: escape_eval::gate::Gate,
    rule: escape_eval::gate::Rule,
    episodes: escape_eval::gate::Episodes,
    /// The config the gate's episodes run in ([`gate_config`]).
    config: Config,
}

/// The gate judges on a noisy lidar, as safety is judged: the config's own sensor when it
/// names one (`[lidar] profile`, or noise fields of its own), else LDS-02's (1-3 cm of
/// range noise, dropouts, a rolling scan, mixed pixels).
fn gate_config(config: &Config) -> Config {
    let mut c = config.clone();
    if !c.lidar.names_a_sensor() {
        c.lidar = c.lidar.with_profile(escape_sim::config::LidarProfile::Lds02);
    }
    c
}

impl Promoter {
    /// The gate folder, its scene set (written when missing) and its baseline (the shipped
    /// checkpoint, scored when the record has none).
    pub fn start(args: &GateArgs, config: &Config, threads: usize, stats: &FollowStats) -> Result<Self> {
        let dir = &args.dir;
        let rule = args.rule;
        rule.validate()?;
        if args.per_group == 0 {
            bail!("--gate-per-group must be at least 1");
        }
        let gate = escape_eval::gate::Gate::create(dir)?;
        let scenes = match &args.scenarios {
            Some(s) => s.clone(),
            None => {
                let s = dir.join("scenes");
                if !s.exists() {
                    tracing::info!("gate: writing the gate set into {}", s.display());
                    let tmp = dir.join("scenes.partial");
                    let _ = std::fs::remove_dir_all(&tmp);
                    escape_eval::scenes::write_families(
                        config,
                        &escape_sim::scenario::families::Family::GATE,
                        args.per_group,
                        escape_eval::scenes::Set::Gate,
                        &tmp,
                        threads,
                    )?;
                    std::fs::rename(&tmp, &s)
                        .with_context(|| format!("moving the gate set to {}", s.display()))?;
                }
                s
            }
        };
        let limits = escape_sim::base::Limits::from_config(&config.robot);
        let base = escape_eval::run::Base::Accel { latency: escape_serve::DEFAULT_HOLD_LATENCY, limits };
        let episodes = escape_eval::gate::Episodes {
            scenes,
            per_group: args.per_group,
            temperature: escape_serve::DEFAULT_TEMPERATURE,
            base,
        };
        let p = Self { gate, rule, episodes, config: gate_config(config) };
        let (records, unreadable) = p.gate.read()?;
        if unreadable > 0 {
            tracing::warn!(
                "gate: {unreadable} line(s) of {} do not read (cut short by a crash): left out",
                escape_eval::gate::RECORD
            );
        }
        if !records.iter().any(|r| r.kind == escape_eval::gate::Kind::Baseline) {
            let policy = escape_serve::embedded_policy(config)?;
            let (score, set) = p.score(&policy, escape_serve::EMBEDDED_WEIGHTS, threads)?;
            tracing::info!(
                "gate: the shipped checkpoint ({}, version {}) on {set}: success {:.3}, SPL {}, {} collision(s) in {} episodes",
                escape_serve::EMBEDDED_NAME,
                score.version,
                score.success,
                score.spl.map_or("–".into(), |v| format!("{v:.3}")),
                score.collisions,
                score.episodes
            );
            p.gate.baseline(score, &set)?;
        }
        let records = p.gate.records()?;
        if let Some(r) = escape_eval::gate::reference(&records) {
            stats.reference(&r);
        }
        let promoted: Vec<_> =
            records.iter().filter(|r| r.kind == escape_eval::gate::Kind::Promoted).collect();
        stats.promoted.store(promoted.len() as u64, Ordering::Relaxed);
        stats.refused.store(
            records.iter().filter(|r| r.kind == escape_eval::gate::Kind::Refused).count() as u64,
            Ordering::Relaxed,
        );
        if let Some(last) = promoted.last() {
            stats.promoted_version.store(last.score.version, Ordering::Relaxed);
        }
        Ok(p)
    }

    fn score(
        &self,
        policy: &escape_policy::PolicyConfig,
        bytes: &[u8],
        threads: usize,
    ) -> Result<(escape_eval::gate::Score, String)> {
        escape_eval::policy::gate_score(&self.config, policy, bytes, &self.episodes, threads)
    }

    /// Scores and judges one version; the record's line.
    pub fn judge(
        &self,
        policy: &escape_policy::PolicyConfig,
        bytes: &[u8],
        threads: usize,
        stats: &FollowStats,
    ) -> Result<escape_eval::gate::Record> {
        let (score, set) = self.score(policy, bytes, threads)?;
        let escape_eval::gate::Judged { record: r, reference } =
            self.gate.judge(&self.rule, bytes, score, &set)?;
        let s = &r.score;
        let figures = format!(
            "success {:.3}, SPL {}, {} collision(s) in {} episodes",
            s.success,
            s.spl.map_or("–".into(), |v| format!("{v:.3}")),
            s.collisions,
            s.episodes
        );
        match &r.reason {
            None => {
                stats.promoted.fetch_add(1, Ordering::Relaxed);
                stats.promoted_version.store(s.version, Ordering::Relaxed);
                tracing::info!(
                    "gate: version {} promoted ({figures}): {}",
                    s.version,
                    self.gate.weights(s.version).display()
                );
            }
            Some(why) => {
                stats.refused.fetch_add(1, Ordering::Relaxed);
                tracing::info!("gate: version {} refused ({figures}): {why}", s.version);
            }
        }
        stats.reference(&reference);
        Ok(r)
    }
}

/// `escape eval --promote DIR --checkpoint W...`: the gate's verdict on each weights file,
/// in order (a model trained elsewhere, before robots get it), with `method`'s network
/// where a file has no run config beside it. Whether every one was promoted.
pub fn promote(
    args: &GateArgs,
    files: &[PathBuf],
    method: escape_policy::Method,
    config: &Config,
    threads: usize,
) -> Result<bool> {
    escape_proto::service::init_logs();
    if files.is_empty() {
        bail!("--promote without --follow judges weights files: give them with --checkpoint");
    }
    let threads = escape_eval::run::threads_or_all(threads);
    let stats = FollowStats::default();
    let gate = Promoter::start(args, config, threads, &stats)?;
    let mut refused = false;
    for path in files {
        let path = if path.is_dir() { path.join("actor.weights") } else { path.clone() };
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let policy = match escape_config::policy_beside(&path, config)? {
            Some((policy, _)) => policy,
            None => escape_config::policy_for(config, method)?,
        };
        let r = gate.judge(&policy, &bytes, threads, &stats).with_context(|| path.display().to_string())?;
        let verdict = r.reason.as_deref().map_or("promoted".to_string(), |why| format!("refused: {why}"));
        println!("{}: version {} {verdict}", path.display(), r.score.version);
        refused |= r.reason.is_some();
    }
    Ok(!refused)
}

/// The evaluator role (`escape eval --follow ADDR`): evaluates each newest version the
/// learner at `args.learner` publishes (at most one start every `scoring.every_s`), a row of
/// the table and of `args.csv` each; with a gate, judges it for promotion; with a target,
/// records the first version that reached it. Runs until a signal, or an error the gate
/// cannot go on from.
pub fn run(args: &Follow, config: &Config) -> Result<()> {
    use std::io::Write;
    escape_proto::service::init_logs();
    let scoring = args.scoring.clone();
    scoring.validate()?;
    let policy = escape_config::policy_for(config, args.method)?;
    let per = args.per_category;
    if per == 0 {
        bail!("--per-category must be at least 1");
    }
    let threads = escape_eval::run::threads_or_all(args.threads);
    let set = scoring.set_layout();
    if set && args.mcap.is_some() {
        bail!("--mcap logs the test set's episodes: not with --scenarios or --policy-mode sample");
    }
    let mut csv = open_csv(&args.csv, if set { SET_HEADER } else { TABLE_HEADER })?;
    let target_dir = args.csv.parent().unwrap_or(std::path::Path::new(".")).join(TARGET_DIR);
    if set {
        println!("| weights version | episodes | success | SPL | groups |\n|---|---|---|---|---|");
    } else {
        println!(
            "| weights version | simple | N | N+C | N+C+S | N+C+S+L | total | SPL |\n|---|---|---|---|---|---|---|---|"
        );
    }
    let stats = std::sync::Arc::new(FollowStats::default());
    if !scoring.target.is_empty()
        && let Some((v, t)) = target_reached(&target_dir)
    {
        tracing::info!(
            "target {:?}: reached by version {v} before this start ({})",
            scoring.target,
            target_dir.display()
        );
        stats.target_version.store(v, Ordering::Relaxed);
        stats.target_received.store(t, Ordering::Relaxed);
    }
    escape_proto::service::runtime()?.block_on(async move {
        let shutdown = escape_proto::service::Shutdown::new();
        shutdown.on_signals();
        if let Some(l) = &args.listen {
            let a = escape_proto::service::parse_listen(l).map_err(|e| anyhow::anyhow!("--listen: {e}"))?;
            let listener =
                tokio::net::TcpListener::bind(a).await.with_context(|| format!("--listen: binding {a}"))?;
            let s = std::sync::Arc::clone(&stats);
            escape_proto::service::spawn_health_status(
                listener,
                "evaluator",
                std::sync::Arc::new(move || s.counters()),
                shutdown.clone(),
            )
            .await;
            tracing::info!("evaluator: health and status on {a}");
        }
        // The gate starts once health answers (its set and the shipped checkpoint's baseline
        // take a minute or so the first time).
        let promoter = match &args.gate {
            Some(g) => Some(std::sync::Arc::new(tokio::task::block_in_place(|| {
                Promoter::start(g, config, threads, &stats)
            })?)),
            None => None,
        };
        let (tx, mut rx) = tokio::sync::watch::channel(None);
        let (url, stop) = (escape_proto::service::endpoint_url(&args.learner), shutdown.clone());
        tokio::spawn(async move {
            if let Some(why) = escape_proto::service::follow_weights(&url, (0, 0), &tx, &stop, |_| {}).await {
                tracing::error!("{why}");
                stop.trigger();
            }
        });
        let mut last = None;
        let mut started: Option<std::time::Instant> = None;
        loop {
            tokio::select! {
                r = rx.changed() => if r.is_err() { break },
                _ = shutdown.wait() => break,
            }
            // --every: the next evaluation starts no sooner than every_s after the last
            // one started, on the newest version by then.
            if let Some(t) = started {
                let wait = std::time::Duration::from_secs_f64(scoring.every_s).saturating_sub(t.elapsed());
                if !wait.is_zero() {
                    tokio::select! {
                        _ = tokio::time::sleep(wait) => {}
                        _ = shutdown.wait() => break,
                    }
                }
            }
            let Some(w) = rx.borrow_and_update().clone() else { continue };
            if last.is_some_and(|v| w.version <= v) {
                if last != Some(w.version) {
                    stats.weights_rejected.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(
                        "weights version {} is older than version {} evaluated already: skipped",
                        w.version,
                        last.unwrap_or(0)
                    );
                }
                continue;
            }
            started = Some(std::time::Instant::now());
            let received = escape_eval::gate::now();
            let (c, p, mcap, sc) = (config.clone(), policy.clone(), args.mcap.clone(), scoring.clone());
            let (keep, version) = (args.keep_mcap, w.version);
            let (gate, s) = (promoter.clone(), std::sync::Arc::clone(&stats));
            let (q, judged, w) = tokio::task::spawn_blocking(move || {
                let q = score(&c, &p, &w.data, per, threads, mcap.as_deref(), &sc);
                if let (Some(dir), true) = (mcap.as_deref(), keep > 0) {
                    prune_mcap(dir, keep);
                }
                // Weights that load are judged by the gate too.
                let judged = match (&gate, &q) {
                    (Some(g), Ok(_)) => Some(g.judge(&p, &w.data, threads, &s)),
                    _ => None,
                };
                (q, judged, w)
            })
            .await?;
            if let Some(Err(e)) = judged {
                // The gate folder cannot be written or was scored on another set: nothing
                // can be promoted, so the evaluator stops and says why.
                return Err(e.context(format!("gate: version {version}")));
            }
            let q = match q {
                Ok(q) => q,
                Err(e) => {
                    // Weights that do not load (corrupt, not finite): said, not evaluated, and
                    // the follower goes on with the next version.
                    tracing::error!("weights version {version} not evaluated: {e:#}");
                    stats.weights_rejected.fetch_add(1, Ordering::Relaxed);
                    continue;
                }
            };
            last = Some(version);
            stats.record(q.version, q.success, q.spl);
            println!("{}", q.line);
            if set {
                writeln!(csv, "{},{received},{},{}", escape_eval::gate::now(), q.version, q.row)?;
            } else {
                writeln!(csv, "{},{},{}", escape_eval::gate::now(), q.version, q.row)?;
            }
            csv.flush()?;
            if stats.target_version.load(Ordering::Relaxed) == 0 && scoring.reached(q.success, q.spl) {
                record_target(&target_dir, config, args.method, policy.clone(), &w.data, q.version, received, &q)?;
                stats.target_version.store(q.version, Ordering::Relaxed);
                stats.target_received.store(received, Ordering::Relaxed);
                tracing::info!(
                    "time to quality: version {} reached success {:.3} and SPL {:.3} on {} (--target {:?}); its weights arrived at unix {received}: {}",
                    q.version,
                    q.success,
                    q.spl,
                    scoring.describe(),
                    scoring.target,
                    target_dir.join("actor.weights").display()
                );
            }
        }
        Ok(())
    })
}

/// One version scored: on the test set (a Table I row) or on `scoring`'s set.
fn score(
    config: &Config,
    policy: &escape_policy::PolicyConfig,
    bytes: &[u8],
    per: usize,
    threads: usize,
    mcap: Option<&std::path::Path>,
    scoring: &Scoring,
) -> Result<Scored> {
    if !scoring.set_layout() {
        let q = eval_weights(config, policy, bytes, per, threads, mcap)?;
        let (version, total, spl) = (q.version, q.total(), q.spl.unwrap_or(f64::NAN));
        let cells: Vec<String> = q.rates.iter().map(|r| format!("{r:.3}")).collect();
        return Ok(Scored {
            version,
            success: total,
            spl,
            line: format!("| {version} | {} | **{total:.3}** | {spl:.3} |", cells.join(" | ")),
            row: format!("{},{total:.4},{spl:.4}", cells.join(",")),
        });
    }
    let q = escape_eval::policy::eval_set(
        config,
        policy,
        bytes,
        scoring.scenarios.as_deref(),
        per,
        scoring.temperature,
        threads,
    )?;
    let spl = q.spl.unwrap_or(f64::NAN);
    let groups: Vec<String> = q.groups.iter().map(|(g, r)| format!("{g}={r:.3}")).collect();
    Ok(Scored {
        version: q.version,
        success: q.success,
        spl,
        line: format!(
            "| {} | {} | **{:.3}** | {spl:.3} | {} |",
            q.version,
            q.episodes,
            q.success,
            groups.join(" ")
        ),
        row: escape_eval::periodic::set_columns(scoring.scenarios.as_deref(), scoring.temperature, &q),
    })
}

/// Writes the first version that reached `--target` into `dir` (its weights, the run's
/// config, `reached.txt`), the record last so that a crash leaves no half record.
#[allow(clippy::too_many_arguments)]
fn record_target(
    dir: &std::path::Path,
    config: &Config,
    method: escape_policy::Method,
    policy: escape_policy::PolicyConfig,
    bytes: &[u8],
    version: u64,
    received: u64,
    q: &Scored,
) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    escape_sim::files::write_atomic(&dir.join("actor.weights"), bytes)?;
    escape_sim::files::write_atomic(
        &dir.join("config.toml"),
        config.run_toml(method.name(), policy).as_bytes(),
    )?;
    let line = format!("version={version} received={received} success={:.4} spl={:.4}\n", q.success, q.spl);
    escape_sim::files::write_atomic(&dir.join("reached.txt"), line.as_bytes())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    /// The follower's MCAP folder keeps the newest N logs by version (not by name: v10 is
    /// newer than v9), and leaves other files alone.
    #[test]
    fn prune_mcap_keeps_the_newest_versions() {
        let dir = tempfile::tempdir().unwrap();
        for v in [3, 9, 10, 120, 7] {
            std::fs::write(dir.path().join(format!("v{v}.mcap")), b"x").unwrap();
        }
        std::fs::write(dir.path().join("follow.csv"), b"x").unwrap();
        super::prune_mcap(dir.path(), 3);
        let mut left: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        left.sort();
        assert_eq!(left, ["follow.csv", "v10.mcap", "v120.mcap", "v9.mcap"]);
    }
}
