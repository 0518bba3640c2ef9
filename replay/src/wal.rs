//! The replay's write-ahead log: an insert is acknowledged only once its transitions are in
//! an append-only, checksummed file on disk, so a crash (kill -9, power loss) loses nothing
//! that was acknowledged. A restart reads the last checkpoint, then replays the log's
//! entries after it; a checkpoint empties the log.
//!
//! # Format
//!
//! A sequence of entries, each: magic `b"EWAL"`, payload length (u32), CRC32C of the payload
//! (u32), then the payload: the key of its first transition (u64: the table's insert count
//! before it), the number of transitions (u32), and the transitions in the checkpoint's
//! record encoding ([`crate::table::encode_record`]). Little-endian.
//!
//! # Group commit
//!
//! Appends are plain writes (made under the table's lock, in key order); [`Wal::sync_through`]
//! makes them durable with one `fdatasync` for every append that arrived before it, so
//! batches that arrive together — from one actor's pipelined stream or from several
//! actors — share one sync.
//!
//! # Recovery
//!
//! Reading stops at the first entry that is torn (the file ends inside it) or fails its
//! checksum; such a tail was never acknowledged (its sync never returned). The file is cut
//! back to the last good entry before new appends, and the reader says how many bytes it
//! dropped.

use crate::table::{Layout, Record, encode_record, record_size};
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

const MAGIC: &[u8; 4] = b"EWAL";
const HEADER: usize = 12;

/// The open log.
pub struct Wal {
    path: PathBuf,
    /// Bytes of one record ([`record_size`] of the table's layout).
    record: usize,
    file: Mutex<File>,
    /// Bytes ever appended (monotonic: not reset when the log is emptied).
    appended: AtomicU64,
    /// Of those, bytes known durable (synced, or covered by a checkpoint).
    durable: AtomicU64,
    sync_turn: tokio::sync::Mutex<()>,
    /// fdatasync calls made.
    pub syncs: AtomicU64,
    /// Entries appended.
    pub entries: AtomicU64,
}

/// What [`read`] found.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Recovered {
    pub entries: u64,
    pub transitions: u64,
    /// Length of the good prefix.
    pub valid_bytes: u64,
    /// Bytes after it (a torn or corrupt tail), dropped.
    pub dropped_bytes: u64,
}

fn lock(m: &Mutex<File>) -> std::sync::MutexGuard<'_, File> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Reads the log at `path` (a missing file is an empty log), handing each entry's first key
/// and its record bytes (`count` records of [`record_size`]) to `f`.
pub fn read(path: &Path, layout: Layout, mut f: impl FnMut(u64, usize, &[u8])) -> std::io::Result<Recovered> {
    let mut bytes = Vec::new();
    match File::open(path) {
        Ok(mut file) => {
            file.read_to_end(&mut bytes)?;
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Recovered::default()),
        Err(e) => return Err(e),
    }
    let size = record_size(layout);
    let mut at = 0usize;
    let mut out = Recovered::default();
    while at + HEADER <= bytes.len() {
        if &bytes[at..at + 4] != MAGIC {
            break;
        }
        let len = u32::from_le_bytes(bytes[at + 4..at + 8].try_into().expect("4 bytes")) as usize;
        let crc = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().expect("4 bytes"));
        let Some(payload) = bytes.get(at + HEADER..at + HEADER + len) else { break };
        if crc32c::crc32c(payload) != crc || payload.len() < 12 {
            break;
        }
        let first = u64::from_le_bytes(payload[..8].try_into().expect("8 bytes"));
        let count = u32::from_le_bytes(payload[8..12].try_into().expect("4 bytes")) as usize;
        if payload.len() != 12 + count * size {
            break;
        }
        f(first, count, &payload[12..]);
        out.entries += 1;
        out.transitions += count as u64;
        at += HEADER + len;
    }
    out.valid_bytes = at as u64;
    out.dropped_bytes = (bytes.len() - at) as u64;
    Ok(out)
}

impl Wal {
    /// Opens the log of a table of `layout` for appending after its first `valid_bytes`
    /// (what [`read`] found good; the rest is cut off).
    pub fn open(path: &Path, valid_bytes: u64, layout: Layout) -> std::io::Result<Self> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        let mut file = OpenOptions::new().create(true).truncate(false).read(true).write(true).open(path)?;
        file.set_len(valid_bytes)?;
        file.seek(SeekFrom::Start(valid_bytes))?;
        file.sync_all()?;
        Ok(Self {
            path: path.to_path_buf(),
            record: record_size(layout),
            file: Mutex::new(file),
            appended: AtomicU64::new(0),
            durable: AtomicU64::new(0),
            sync_turn: tokio::sync::Mutex::new(()),
            syncs: AtomicU64::new(0),
            entries: AtomicU64::new(0),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one entry (the transitions whose keys start at `first_key`); returns the
    /// position to pass to [`Wal::sync_through`]. Not yet durable.
    pub fn append(&self, first_key: u64, records: &[Record]) -> std::io::Result<u64> {
        let mut payload = Vec::with_capacity(12 + records.len() * self.record);
        payload.extend_from_slice(&first_key.to_le_bytes());
        payload.extend_from_slice(&(records.len() as u32).to_le_bytes());
        for r in records {
            encode_record(r, &mut payload);
        }
        let mut entry = Vec::with_capacity(HEADER + payload.len());
        entry.extend_from_slice(MAGIC);
        entry.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        entry.extend_from_slice(&crc32c::crc32c(&payload).to_le_bytes());
        entry.extend_from_slice(&payload);
        lock(&self.file).write_all(&entry)?;
        self.entries.fetch_add(1, Ordering::Relaxed);
        Ok(self.appended.fetch_add(entry.len() as u64, Ordering::SeqCst) + entry.len() as u64)
    }

    /// Returns once everything appended up to `position` is on disk: one fdatasync covers
    /// every append made before it started (group commit).
    pub async fn sync_through(&self, position: u64) -> std::io::Result<()> {
        loop {
            if self.durable.load(Ordering::SeqCst) >= position {
                return Ok(());
            }
            let _turn = self.sync_turn.lock().await;
            if self.durable.load(Ordering::SeqCst) >= position {
                return Ok(());
            }
            let upto = self.appended.load(Ordering::SeqCst);
            let file = lock(&self.file).try_clone()?;
            tokio::task::spawn_blocking(move || file.sync_data())
                .await
                .map_err(|e| std::io::Error::other(format!("the sync task failed: {e}")))??;
            self.syncs.fetch_add(1, Ordering::Relaxed);
            self.durable.fetch_max(upto, Ordering::SeqCst);
        }
    }

    /// Empties the log: call after a checkpoint that holds everything appended so far has
    /// been written and synced (with the table's lock held, so that nothing is appended in
    /// between). Everything appended counts as durable from then on.
    pub fn truncate(&self) -> std::io::Result<()> {
        let mut f = lock(&self.file);
        f.set_len(0)?;
        f.seek(SeekFrom::Start(0))?;
        f.sync_all()?;
        self.durable.fetch_max(self.appended.load(Ordering::SeqCst), Ordering::SeqCst);
        Ok(())
    }

    /// Bytes in the file now.
    pub fn len(&self) -> u64 {
        lock(&self.file).metadata().map_or(0, |m| m.len())
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}
