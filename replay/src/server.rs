//! The replay service: one table behind a lock, the rate limiter, validation on insert,
//! periodic checkpoints, and the escape.v1.Replay gRPC service over it.

pub use crate::codec::validate;
use crate::codec::{describe, foreign_layout};
use crate::limiter::{LimiterError, RateLimiter};
use crate::table::{Record, Sampler, Table, TableError};
use escape_proto::service::MAX_MESSAGE_BYTES;
use escape_proto::v1::replay_server::Replay;
use escape_proto::v1::{
    CheckpointRequest, CheckpointResponse, InfoRequest, InsertAck, InsertRequest, ReplayInfo, SampleBatch,
    SampleRequest, UpdatePrioritiesRequest, UpdatePrioritiesResponse,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};
use tokio::sync::{Notify, mpsc};
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

mod grpc;
pub use crate::options::{FieldBounds, ReplayOptions};
pub use grpc::ReplayService;

/// Per-actor counts are kept for this many actor ids; the rest are counted together.
const MAX_ACTORS_COUNTED: usize = 256;

#[derive(Debug, thiserror::Error)]
pub enum StartError {
    #[error(transparent)]
    Limiter(#[from] LimiterError),
    #[error("restoring {path}: {source}")]
    Restore { path: String, source: TableError },
    #[error(
        "write-ahead log {path}: {}; refusing to start with it (the file is left as it is). Start with \
         --salvage (or replay.salvage = true) to keep a copy of the file, skip the damaged bytes and restore \
         what is intact", .damage
    )]
    CorruptLog { path: String, damage: crate::wal::Damage },
}

/// Copies the damaged stretches of the log at `path` into `<log>.corrupt-<unix time>` beside
/// it, one after another, and returns that file's path.
fn keep_damage(path: &std::path::Path, damage: &[crate::wal::Damage]) -> std::io::Result<std::path::PathBuf> {
    use std::io::{Read, Seek, SeekFrom};
    let stamp = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let mut name = path.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(format!(".corrupt-{stamp}"));
    let copy = path.with_file_name(name);
    let mut src = std::fs::File::open(path)?;
    let mut out = Vec::new();
    for d in damage {
        src.seek(SeekFrom::Start(d.offset))?;
        let start = out.len();
        out.resize(start + d.bytes as usize, 0);
        src.read_exact(&mut out[start..])?;
    }
    escape_sim::files::write_atomic(&copy, &out)?;
    Ok(copy)
}

/// Why an insert was not acknowledged.
#[derive(Debug, thiserror::Error)]
pub enum InsertError {
    #[error("the replay is shutting down")]
    Closing,
    /// The write-ahead log could not take the batch (most often the disk is full): nothing
    /// of it was stored, the log is as it was before it.
    #[error("write-ahead log {path}: append failed: {source}; the batch is not stored and not acknowledged")]
    Log { path: String, source: std::io::Error },
}

impl InsertError {
    /// The status a client is answered with: RESOURCE_EXHAUSTED naming the disk when it is
    /// full, UNAVAILABLE otherwise (retry later, or elsewhere).
    pub fn status(&self) -> Status {
        match self {
            InsertError::Log { source, .. } if is_disk_full(source) => Status::resource_exhausted(format!(
                "{self}: the disk holding the replay's write-ahead log is full; make room there (or point \
                 replay.checkpoint at a larger disk) and the replay takes inserts again"
            )),
            _ => Status::unavailable(self.to_string()),
        }
    }
}

/// Whether `e` says the disk (ENOSPC) or a quota (EDQUOT) is full.
pub fn is_disk_full(e: &std::io::Error) -> bool {
    matches!(e.kind(), std::io::ErrorKind::StorageFull | std::io::ErrorKind::QuotaExceeded)
}

struct State {
    table: Table,
    limiter: RateLimiter,
    rng: ChaCha8Rng,
    rejected: u64,
    insert_blocked: Duration,
    sample_blocked: Duration,
    checkpoints: u64,
    last_checkpoint: String,
    /// Write-ahead log appends or syncs that failed (their batches not acknowledged).
    wal_errors: u64,
    /// Damaged log entries found at start (a whole last entry failing its checksum, or
    /// stretches a salvage skipped).
    wal_damaged: u64,
    /// Whether the last append failed because the disk is full (cleared by the next one
    /// that succeeds): inserts are refused with RESOURCE_EXHAUSTED meanwhile.
    disk_full: bool,
    /// Actors that said they refuse the learner's weights: id -> why.
    refusing: std::collections::BTreeMap<u32, String>,
    /// Refusal reports received.
    refusals: u64,
    /// Rejected transitions per actor id (at most [`MAX_ACTORS_COUNTED`] ids; the rest
    /// under u32::MAX).
    rejected_by_actor: std::collections::BTreeMap<u32, u64>,
    /// Insert streams open now (one per connected actor).
    streams: u64,
    /// Requests refused as a whole: undecodable or oversized insert messages, a layout
    /// that is not this replay's, sample requests over the bound.
    refused_requests: u64,
    /// Accepted transitions the guide chose, and those cut by the step limit.
    guided: u64,
    truncated: u64,
    /// A queue's items skipped because the table no longer held them (only after a restore
    /// whose sample count was older than the table's oldest item).
    queue_skipped: u64,
    /// (time, inserted, sampled) once a second, for recent rates.
    history: VecDeque<(Instant, u64, u64)>,
}

/// A replay checkpoint written: where, how many transitions, how many bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Checkpointed {
    pub path: String,
    pub items: u64,
    pub bytes: u64,
}

/// Why a replay checkpoint was not written.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// The replay was started without a checkpoint path: a caller's mistake, not a fault.
    #[error("this replay has no --checkpoint path")]
    NoPath,
    /// The table could not be written (the old checkpoint stays).
    #[error("{}: {error}", path.display())]
    Write { path: std::path::PathBuf, error: std::io::Error },
    /// Written, but the write-ahead log could not be emptied after it.
    #[error("{}: emptying after the checkpoint: {error}", path.display())]
    EmptyLog { path: std::path::PathBuf, error: std::io::Error },
}

/// The replay's shared state: what the gRPC service, the checkpointer and the metrics read.
pub struct ReplayCore {
    state: Mutex<State>,
    changed: Notify,
    /// Set on shutdown: no more inserts (and no more acknowledgements), so that the final
    /// checkpoint holds everything that was acknowledged.
    closing: std::sync::atomic::AtomicBool,
    /// Set while the actors of a composed trainer drain before shutdown (see
    /// [`ReplayCore::admit_all`]): inserts no longer wait for the rate limiter.
    unlimited: std::sync::atomic::AtomicBool,
    /// Insert batches take turns (tokio's mutex is first come, first served), so that when
    /// the rate limiter holds inserts back, every actor's batches go in in arrival order
    /// rather than one actor winning every wake-up and the others starving.
    insert_turn: tokio::sync::Mutex<()>,
    /// The write-ahead log (with a checkpoint path and `options.config.wal`).
    wal: Option<crate::wal::Wal>,
    pub options: ReplayOptions,
}

fn lock(m: &Mutex<State>) -> MutexGuard<'_, State> {
    // A panic elsewhere while holding the lock leaves a consistent table (every write is
    // a plain copy), so keep serving.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl ReplayCore {
    /// A fresh table, or the one in `options.checkpoint` if that file exists. Refuses a rate
    /// limiter that could deadlock.
    pub fn start(options: ReplayOptions) -> Result<Arc<Self>, StartError> {
        let mut limiter = RateLimiter::of(&options.config, options.batch)?;
        let sampler = Sampler::of(options.config.prioritized, options.config.priority_exponent);
        let mut rejected = 0;
        let table = match options.checkpoint.as_deref().filter(|p| p.exists()) {
            Some(path) => {
                let restore = |source| StartError::Restore { path: path.display().to_string(), source };
                let file = std::fs::File::open(path).map_err(|e| restore(e.into()))?;
                let (table, extra) = Table::read_from(
                    &mut std::io::BufReader::new(file),
                    options.layout,
                    options.config.table_slots(),
                    sampler,
                )
                .map_err(restore)?;
                for (k, v) in extra {
                    match k.as_str() {
                        "limiter_inserts" => limiter.inserts = v as u64,
                        "limiter_samples" => limiter.samples = v as u64,
                        "rejected" => rejected = v as u64,
                        _ => {}
                    }
                }
                tracing::info!(
                    "restored {} transitions ({} inserted in all) from {}",
                    table.len(),
                    table.inserted(),
                    path.display()
                );
                table
            }
            None => Table::new(options.layout, options.config.table_slots(), sampler),
        };
        let mut table = table;
        let mut salvaged = false;
        let mut damaged_entries = 0u64;
        let wal = match options.checkpoint.as_deref().filter(|_| options.config.wal) {
            Some(ckpt) => {
                let path = wal_path(ckpt);
                let restore = |source| StartError::Restore { path: path.display().to_string(), source };
                let (layout, mut replayed, mut skipped) = (options.layout, 0u64, 0u64);
                let (mut next_key, mut out_of_order) = (None::<u64>, 0u64);
                let size = crate::table::record_size(layout);
                let found = crate::wal::read(&path, layout, options.config.salvage, |first, count, bytes| {
                    // Entries are appended in key order, each starting where the last ended.
                    if next_key.is_some_and(|k| first != k) {
                        out_of_order += 1;
                        if out_of_order == 1 {
                            tracing::warn!(
                                "write-ahead log {}: an entry starts at key {first}, the one before it ended at {}: \
                                 entries out of order (restored as they stand)",
                                path.display(),
                                next_key.unwrap_or(0)
                            );
                        }
                    }
                    next_key = Some(first + count as u64);
                    for j in 0..count {
                        // Keys the checkpoint already holds are skipped.
                        if first + (j as u64) < table.inserted() {
                            skipped += 1;
                            continue;
                        }
                        crate::table::decode_record(&bytes[j * size..(j + 1) * size], layout, |r| {
                            table.push(r);
                        });
                        replayed += 1;
                    }
                })
                .map_err(|e| restore(e.into()))?
                .map_err(|damage| StartError::CorruptLog { path: path.display().to_string(), damage })?;
                limiter.inserts += replayed;
                if found.entries > 0 || found.dropped_bytes > 0 {
                    tracing::info!(
                        "write-ahead log {}: {} entries, {replayed} transitions replayed after the checkpoint ({skipped} already in it), {} torn bytes at the end dropped",
                        path.display(),
                        found.entries,
                        found.dropped_bytes
                    );
                }
                if out_of_order > 1 {
                    tracing::warn!("write-ahead log {}: {out_of_order} entries out of order", path.display());
                }
                if let Some(d) = &found.damaged_tail {
                    let copy = keep_damage(&path, std::slice::from_ref(d)).map_err(|e| restore(e.into()))?;
                    tracing::error!(
                        "write-ahead log {}: its last entry is whole but fails its checksum (bytes changed on \
                         disk, not a write cut short): {} transitions dropped, which may have been acknowledged; \
                         its bytes are kept in {}",
                        path.display(),
                        d.transitions_after,
                        copy.display()
                    );
                    damaged_entries += 1;
                }
                if !found.salvaged.is_empty() {
                    // Keep the evidence: the damaged stretches, as they were (not the whole
                    // file: a salvage must work on a disk without room for a second copy).
                    let copy = keep_damage(&path, &found.salvaged).map_err(|e| restore(e.into()))?;
                    damaged_entries += found.salvaged.len() as u64;
                    for d in &found.salvaged {
                        tracing::warn!("write-ahead log {}: salvaged past damage: {d}", path.display());
                    }
                    tracing::warn!(
                        "write-ahead log {}: {} damaged stretches skipped, the intact entries restored; the damaged bytes are kept in {}",
                        path.display(),
                        found.salvaged.len(),
                        copy.display()
                    );
                    salvaged = true;
                }
                Some(crate::wal::Wal::open(&path, found.valid_bytes, layout).map_err(|e| restore(e.into()))?)
            }
            None => None,
        };
        // Samples are not logged: the last count written beside the checkpoint (every second)
        // is the best known, kept within the band the limiter never leaves, so that after a
        // restart neither side waits on samples or inserts that were made before it.
        if let Some(ckpt) = options.checkpoint.as_deref() {
            if let Some(samples) = read_limiter_mark(&limiter_path(ckpt)) {
                limiter.samples = limiter.samples.max(samples);
            }
            let before = limiter;
            limiter.settle();
            if limiter != before {
                tracing::info!(
                    "rate limiter after restore: {} inserts, samples {} -> {} (kept within its band)",
                    limiter.inserts,
                    before.samples,
                    limiter.samples
                );
            }
        }
        let core = Arc::new(Self {
            state: Mutex::new(State {
                table,
                limiter,
                rng: ChaCha8Rng::seed_from_u64(options.seed),
                rejected,
                insert_blocked: Duration::ZERO,
                sample_blocked: Duration::ZERO,
                checkpoints: 0,
                last_checkpoint: String::new(),
                wal_errors: 0,
                wal_damaged: damaged_entries,
                disk_full: false,
                refusing: Default::default(),
                refusals: 0,
                rejected_by_actor: Default::default(),
                streams: 0,
                refused_requests: 0,
                guided: 0,
                truncated: 0,
                queue_skipped: 0,
                history: VecDeque::new(),
            }),
            changed: Notify::new(),
            closing: Default::default(),
            unlimited: Default::default(),
            insert_turn: tokio::sync::Mutex::new(()),
            wal,
            options,
        });
        if salvaged {
            // The log held damage: a checkpoint of what was restored empties it.
            match core.checkpoint() {
                Ok(Checkpointed { path, items, .. }) => {
                    tracing::info!("checkpoint after the salvage: {items} transitions in {path}")
                }
                Err(e) => tracing::error!("checkpoint after the salvage failed: {e}"),
            }
        }
        Ok(core)
    }

    /// Stops inserts (for shutdown): waiting inserts return unfinished.
    pub fn close(&self) {
        self.closing.store(true, std::sync::atomic::Ordering::SeqCst);
        self.changed.notify_waiters();
    }

    /// From now on inserts go in without waiting for the rate limiter (still counted by
    /// it): a composed trainer calls this before stopping its actors, so that the batches
    /// they hold are acknowledged rather than dropped at the flush deadline.
    pub fn admit_all(&self) {
        self.unlimited.store(true, std::sync::atomic::Ordering::SeqCst);
        self.changed.notify_waiters();
    }

    fn unlimited(&self) -> bool {
        self.unlimited.load(std::sync::atomic::Ordering::SeqCst)
    }

    pub fn is_closing(&self) -> bool {
        self.closing.load(std::sync::atomic::Ordering::SeqCst)
    }

    /// Inserts `records` in order and makes them durable (the write-ahead log synced, when
    /// there is one): returns how long it waited for the rate limiter, or None if the replay
    /// closed (or the log failed) before all were in (they are then not acknowledged).
    pub async fn insert(&self, records: &[Record<'_>]) -> Option<Duration> {
        let (waited, position) = self.insert_unsynced(records).await.ok()?;
        self.sync(position).await.ok().map(|()| waited)
    }

    /// Notes what an insert request says of its actor: `refusing` non-empty, that it refuses
    /// the learner's weights (logged once, shown as `actors_refusing`); an actor that sends
    /// transitions again is no longer refusing.
    pub fn note_actor(&self, actor: u32, refusing: &str) {
        let mut s = lock(&self.state);
        if !refusing.is_empty() {
            s.refusals += 1;
            let why = clip(refusing);
            tracing::warn!("actor {actor} refuses the learner's weights and stops: {why}");
            if s.refusing.len() < MAX_ACTORS_COUNTED || s.refusing.contains_key(&actor) {
                s.refusing.insert(actor, why);
            }
        } else if !s.refusing.is_empty() && s.refusing.remove(&actor).is_some() {
            tracing::info!("actor {actor} is inserting again");
        }
    }

    /// Makes everything the log holds up to `position` durable (group commit). An error if
    /// the log failed (logged and counted).
    pub async fn sync(&self, position: u64) -> Result<(), InsertError> {
        let Some(wal) = &self.wal else { return Ok(()) };
        wal.sync_through(position).await.map_err(|source| {
            let e = InsertError::Log { path: wal.path().display().to_string(), source };
            tracing::error!("{e} (the sync failed)");
            lock(&self.state).wal_errors += 1;
            e
        })
    }

    /// As [`ReplayCore::insert`], without waiting for the log's sync: returns the wait and
    /// the log position to pass to [`ReplayCore::sync`] before acknowledging.
    pub async fn insert_unsynced(&self, records: &[Record<'_>]) -> Result<(Duration, u64), InsertError> {
        let _turn = self.insert_turn.lock().await;
        let mut done = 0;
        let mut waited = Duration::ZERO;
        let mut position = 0;
        loop {
            let before = done;
            {
                let mut s = lock(&self.state);
                if self.is_closing() {
                    return Err(InsertError::Closing);
                }
                let free = self.unlimited();
                let first_key = s.table.inserted();
                let mut take = 0;
                while done + take < records.len() && (free || s.limiter.can_insert()) {
                    s.limiter.inserts += 1;
                    take += 1;
                }
                // Into the log first, then the table: a batch the log could not take is never
                // sampled (nor evicts anything).
                if let Some(wal) = &self.wal
                    && take > 0
                {
                    match wal.append(first_key, &records[done..done + take]) {
                        Ok(p) => {
                            position = p;
                            s.disk_full = false;
                        }
                        Err(source) => {
                            s.limiter.inserts -= take as u64;
                            s.wal_errors += 1;
                            s.disk_full = is_disk_full(&source);
                            let e = InsertError::Log { path: wal.path().display().to_string(), source };
                            tracing::error!("{e}");
                            return Err(e);
                        }
                    }
                }
                for r in &records[done..done + take] {
                    s.table.push(r);
                }
                done += take;
            }
            if done > before {
                self.changed.notify_waiters();
            }
            if done == records.len() {
                break;
            }
            // Register for a wake-up, then look again, so that no sample is missed.
            let notified = self.changed.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            if lock(&self.state).limiter.can_insert() || self.is_closing() || self.unlimited() {
                continue;
            }
            let t = Instant::now();
            let _ = tokio::time::timeout(Duration::from_millis(100), notified).await;
            waited += t.elapsed();
        }
        if !waited.is_zero() {
            lock(&self.state).insert_blocked += waited;
        }
        Ok((waited, position))
    }

    /// Samples `n` transitions once the limiter allows, or fails after `timeout`.
    pub async fn sample(&self, n: usize, timeout: Duration) -> Result<(crate::table::Columns, u64), Status> {
        let start = Instant::now();
        let try_sample = || {
            let mut s = lock(&self.state);
            let size = s.table.len() as u64;
            if s.limiter.can_sample(n as u64, size) {
                let st = &mut *s;
                let c = if st.limiter.queue > 0 {
                    // A queue: the oldest waiting items, each once. The oldest waiting one
                    // is always there (at most capacity wait, in twice as many slots); a
                    // restored sample count from before the table's oldest item is moved
                    // up to it, the gap said.
                    let oldest = st.table.oldest_key();
                    if st.limiter.samples < oldest {
                        tracing::warn!(
                            "queue: items {}..{oldest} are no longer in the table (a sample count restored \
                             from before them); serving from {oldest}",
                            st.limiter.samples
                        );
                        st.queue_skipped += oldest - st.limiter.samples;
                        st.limiter.samples = oldest;
                        if !st.limiter.can_sample(n as u64, size) {
                            return Err((st.limiter, size));
                        }
                    }
                    st.table.take(st.limiter.samples, n)
                } else {
                    st.table.sample(n, &mut st.rng)
                };
                st.limiter.samples += n as u64;
                st.sample_blocked += start.elapsed();
                Ok((c, size))
            } else {
                Err((s.limiter, size))
            }
        };
        loop {
            if let Ok(r) = try_sample() {
                self.changed.notify_waiters();
                return Ok(r);
            }
            let notified = self.changed.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            match try_sample() {
                Ok(r) => {
                    self.changed.notify_waiters();
                    return Ok(r);
                }
                Err((l, size)) if start.elapsed() >= timeout => {
                    lock(&self.state).sample_blocked += start.elapsed();
                    if l.queue > 0 {
                        return Err(Status::deadline_exceeded(format!(
                            "no batch of {n} within {:.1} s: the queue holds {} waiting items \
                             (inserted {}, sampled {}): the actors are behind",
                            timeout.as_secs_f64(),
                            l.waiting(),
                            l.inserts,
                            l.samples
                        )));
                    }
                    return Err(Status::deadline_exceeded(format!(
                        "no batch of {n} within {:.1} s: the table holds {size} of min_size {} transitions; \
                         inserted {}, sampled {} (samples_per_insert {}, error_buffer {}): the actors are behind",
                        timeout.as_secs_f64(),
                        l.min_size,
                        l.inserts,
                        l.samples,
                        l.samples_per_insert,
                        l.error_buffer
                    )));
                }
                Err(_) => {}
            }
            let left = timeout.saturating_sub(start.elapsed()).min(Duration::from_millis(100));
            let _ = tokio::time::timeout(left, notified).await;
        }
    }

    pub fn update_priorities(&self, keys: &[u64], priorities: &[f32]) -> usize {
        lock(&self.state).table.update_priorities(keys, priorities)
    }

    fn note_rejected(&self, actor: u32, n: u64) {
        let mut s = lock(&self.state);
        s.rejected += n;
        let known =
            s.rejected_by_actor.len() < MAX_ACTORS_COUNTED || s.rejected_by_actor.contains_key(&actor);
        *s.rejected_by_actor.entry(if known { actor } else { u32::MAX }).or_default() += n;
    }

    fn note_refused(&self) {
        lock(&self.state).refused_requests += 1;
    }

    fn note_stream(&self, open: bool) {
        let mut s = lock(&self.state);
        if open {
            s.streams += 1;
        } else {
            s.streams = s.streams.saturating_sub(1);
        }
    }

    /// Records the counters once; called every second by [`ReplayCore::tick`]. Returns the
    /// sample count to write beside the checkpoint.
    fn tick_once(&self) -> u64 {
        let mut s = lock(&self.state);
        let entry = (Instant::now(), s.table.inserted(), s.limiter.samples);
        s.history.push_back(entry);
        while s.history.len() > 11 {
            s.history.pop_front();
        }
        s.limiter.samples
    }

    /// Every second: the counters for recent rates; every `checkpoint_every`: a checkpoint.
    pub async fn tick(self: Arc<Self>, shutdown: escape_proto::service::Shutdown) {
        let mut last_ckpt = Instant::now();
        loop {
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_secs(1)) => {}
                _ = shutdown.wait() => return,
            }
            let samples = self.tick_once();
            if let Some(ckpt) = self.options.checkpoint.clone() {
                let r =
                    tokio::task::spawn_blocking(move || write_limiter_mark(&limiter_path(&ckpt), samples))
                        .await;
                if let Ok(Err(e)) = r {
                    tracing::warn!("rate limiter mark beside the checkpoint: {e}");
                }
            }
            if self.options.checkpoint.is_some()
                && last_ckpt.elapsed() >= self.options.config.checkpoint_every()
            {
                last_ckpt = Instant::now();
                let me = Arc::clone(&self);
                match tokio::task::spawn_blocking(move || me.checkpoint()).await {
                    Ok(Ok(Checkpointed { path, items, bytes })) => {
                        tracing::info!("checkpoint: {items} transitions, {bytes} bytes, {path}")
                    }
                    Ok(Err(e)) => tracing::error!("checkpoint failed: {e}"),
                    Err(e) => tracing::error!("checkpoint task failed: {e}"),
                }
            }
        }
    }

    /// Writes the table to the checkpoint path atomically (a temporary file, fsync, rename).
    /// Inserts and samples wait while it writes.
    pub fn checkpoint(&self) -> Result<Checkpointed, CheckpointError> {
        let path = self.options.checkpoint.as_deref().ok_or(CheckpointError::NoPath)?;
        let mut s = lock(&self.state);
        let (items, bytes) = write_checkpoint(path, &s)
            .map_err(|error| CheckpointError::Write { path: path.to_path_buf(), error })?;
        // The checkpoint (synced, renamed) holds everything the log does: empty it, with
        // the lock still held so that no insert lands in between.
        if let Some(wal) = &self.wal {
            wal.truncate()
                .map_err(|error| CheckpointError::EmptyLog { path: wal.path().to_path_buf(), error })?;
        }
        s.checkpoints += 1;
        s.last_checkpoint = path.display().to_string();
        Ok(Checkpointed { path: path.display().to_string(), items, bytes })
    }

    pub fn info(&self) -> ReplayInfo {
        let s = lock(&self.state);
        let (ips, sps) = match (s.history.front(), s.history.back()) {
            (Some(a), Some(b)) if b.0 > a.0 => {
                let dt = (b.0 - a.0).as_secs_f64();
                ((b.1 - a.1) as f64 / dt, (b.2 - a.2) as f64 / dt)
            }
            _ => (0.0, 0.0),
        };
        let o = &self.options;
        let queue = s.limiter.queue > 0;
        ReplayInfo {
            // A queue: its bound and the items waiting in it (the table keeps twice as many).
            capacity: if queue { s.limiter.queue } else { s.table.capacity() as u64 },
            size: if queue { s.limiter.waiting() } else { s.table.len() as u64 },
            inserted: s.table.inserted(),
            sampled: s.limiter.samples,
            evicted: s.table.evicted(),
            rejected: s.rejected,
            inserts_per_second: ips,
            samples_per_second: sps,
            insert_blocked_seconds: s.insert_blocked.as_secs_f64(),
            sample_blocked_seconds: s.sample_blocked.as_secs_f64(),
            samples_per_insert: o.config.samples_per_insert,
            min_size: o.config.min_size,
            error_buffer: o.config.error_buffer,
            prioritized: o.config.prioritized,
            beams: o.layout.beams as u64,
            actions: o.layout.actions as u64,
            checkpoints: s.checkpoints,
            last_checkpoint: s.last_checkpoint.clone(),
            evicted_early: s.table.evicted_early(),
            observations_stored: s.table.observations().0,
            guided_inserted: s.guided,
            truncated_inserted: s.truncated,
        }
    }

    /// The counters for the status RPC and Prometheus.
    pub fn counters(&self) -> Vec<(String, f64)> {
        let i = self.info();
        // One lock, taken and released here (a guard in the vec! below would live to its end).
        let (wal_errors, wal_damaged, disk_full, refusing, refusals, streams, refused, by_actor, skipped) = {
            let s = lock(&self.state);
            (
                s.wal_errors,
                s.wal_damaged,
                s.disk_full,
                s.refusing.len(),
                s.refusals,
                s.streams,
                s.refused_requests,
                s.rejected_by_actor.clone(),
                s.queue_skipped,
            )
        };
        let mut out = vec![
            ("capacity".into(), i.capacity as f64),
            ("size".into(), i.size as f64),
            ("inserted".into(), i.inserted as f64),
            ("sampled".into(), i.sampled as f64),
            ("evicted".into(), i.evicted as f64),
            ("evicted_early".into(), i.evicted_early as f64),
            ("queue".into(), (self.options.config.queue as u8).into()),
            ("queue_skipped".into(), skipped as f64),
            ("guided_inserted".into(), i.guided_inserted as f64),
            ("truncated_inserted".into(), i.truncated_inserted as f64),
            ("observations_stored".into(), i.observations_stored as f64),
            ("rejected".into(), i.rejected as f64),
            ("refused_requests".into(), refused as f64),
            ("actors_connected".into(), streams as f64),
            ("inserts_per_second".into(), i.inserts_per_second),
            ("samples_per_second".into(), i.samples_per_second),
            ("insert_blocked_seconds".into(), i.insert_blocked_seconds),
            ("sample_blocked_seconds".into(), i.sample_blocked_seconds),
            ("checkpoints".into(), i.checkpoints as f64),
            ("wal_enabled".into(), self.wal.is_some() as u8 as f64),
            (
                "wal_syncs".into(),
                self.wal.as_ref().map_or(0, |w| w.syncs.load(std::sync::atomic::Ordering::Relaxed)) as f64,
            ),
            (
                "wal_entries".into(),
                self.wal.as_ref().map_or(0, |w| w.entries.load(std::sync::atomic::Ordering::Relaxed)) as f64,
            ),
            ("wal_bytes".into(), self.wal.as_ref().map_or(0, |w| w.len()) as f64),
            ("wal_errors".into(), wal_errors as f64),
            ("wal_damaged_entries".into(), wal_damaged as f64),
            ("wal_disk_full".into(), disk_full as u8 as f64),
            ("actors_refusing".into(), refusing as f64),
            ("refusals_reported".into(), refusals as f64),
            ("undecodable_requests".into(), escape_proto::codec::undecodable_total() as f64),
            (
                "insert_seconds_p50".into(),
                escape_proto::service::REPLAY_INSERT_SECONDS.quantile(0.5).unwrap_or(0.0),
            ),
            (
                "sample_seconds_p50".into(),
                escape_proto::service::REPLAY_SAMPLE_SECONDS.quantile(0.5).unwrap_or(0.0),
            ),
        ];
        for (actor, n) in by_actor {
            let id = if actor == u32::MAX { "other".to_string() } else { actor.to_string() };
            out.push((format!("rejected_by_actor{{actor=\"{id}\"}}"), n as f64));
        }
        out
    }
}

/// The rate limiter's sample count beside a checkpoint: `<checkpoint>.limiter`.
pub fn limiter_path(checkpoint: &Path) -> PathBuf {
    let mut name = checkpoint.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(".limiter");
    checkpoint.with_file_name(name)
}

fn read_limiter_mark(path: &Path) -> Option<u64> {
    let text = std::fs::read_to_string(path).ok()?;
    text.lines().find_map(|l| l.strip_prefix("samples="))?.trim().parse().ok()
}

/// Writes the mark atomically (a temporary file, fsync, rename).
fn write_limiter_mark(path: &Path, samples: u64) -> std::io::Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    escape_sim::files::write_atomic(path, format!("samples={samples}\n").as_bytes())
}

/// The write-ahead log beside a checkpoint: `<checkpoint>.wal`.
pub fn wal_path(checkpoint: &Path) -> PathBuf {
    let mut name = checkpoint.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(".wal");
    checkpoint.with_file_name(name)
}

fn write_checkpoint(path: &Path, s: &State) -> std::io::Result<(u64, u64)> {
    let bytes = escape_sim::files::write_atomic_with(path, false, |w| {
        s.table.write_to(
            w,
            &[
                ("limiter_inserts", s.limiter.inserts as f64),
                ("limiter_samples", s.limiter.samples as f64),
                ("rejected", s.rejected as f64),
            ],
        )?;
        std::io::Seek::stream_position(w)
    })?;
    Ok((s.table.len() as u64, bytes))
}

/// Closes an insert stream's count when its task ends.
struct StreamGuard(Arc<ReplayCore>);

impl Drop for StreamGuard {
    fn drop(&mut self) {
        self.0.note_stream(false);
    }
}

/// Client text bound for a log line: at most 200 characters, control characters escaped.
pub fn clip(text: &str) -> String {
    let mut out: String = text.chars().take(200).flat_map(char::escape_debug).collect();
    if text.chars().count() > 200 {
        out.push_str("...");
    }
    out
}
