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
//! Reading stops at a torn tail: a last entry that the file ends inside. Such a tail was
//! never acknowledged (its sync never returned); the file is cut back to the last good entry
//! before new appends, and the reader says how many bytes it dropped. A last entry that is
//! whole (its frame ends exactly where the file does) but fails its checksum is not a write
//! cut short: it is dropped the same way, but as damage, reported at ERROR with the
//! transitions it held and a copy of its bytes kept ([`Recovered::damaged_tail`]). An append
//! that fails (the disk full) is cut back at once, so it leaves no torn entry behind.
//!
//! An entry that fails its checksum with intact
//! entries after it is not a torn write but damage on disk: the replay refuses to start
//! (naming the file, the offset and what is at stake) unless told to salvage, and then keeps
//! a copy of the file, skips the damaged bytes and restores the intact entries.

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
    /// Length of the good prefix (where appends go on; with a salvage, the whole file).
    pub valid_bytes: u64,
    /// Bytes after it (a torn or corrupt tail), dropped.
    pub dropped_bytes: u64,
    /// With a salvage: the damaged stretches skipped (entries after them were restored).
    pub salvaged: Vec<Damage>,
    /// A last entry that is whole (its frame ends where the file ends) but fails its
    /// checksum: not a write cut short, so bytes changed on disk, and its transitions may
    /// have been acknowledged. Dropped like a torn tail, but reported loudly.
    pub damaged_tail: Option<Damage>,
}

/// A stretch of the log that fails its checks with intact entries after it: not a torn
/// tail (a write cut short by a crash is always the last entry), but bytes changed on disk.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "{bytes} bytes from offset {offset} fail their checksum (or framing), with {entries_after} intact \
     entries ({transitions_after} acknowledged transitions) after them"
)]
pub struct Damage {
    pub offset: u64,
    pub bytes: u64,
    pub entries_after: u64,
    pub transitions_after: u64,
}

fn lock(m: &Mutex<File>) -> std::sync::MutexGuard<'_, File> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// The frame header at `at`, if its magic is there: (payload length, stored CRC32C).
fn frame_at(bytes: &[u8], at: usize) -> Option<(usize, u32)> {
    let header = bytes.get(at..at.checked_add(HEADER)?)?;
    if &header[..4] != MAGIC {
        return None;
    }
    let len = u32::from_le_bytes(header[4..8].try_into().ok()?) as usize;
    Some((len, u32::from_le_bytes(header[8..12].try_into().ok()?)))
}

/// The entry at `at`, if it is whole and intact: (first key, count, records, its length).
fn entry_at(bytes: &[u8], at: usize, size: usize) -> Option<(u64, usize, &[u8], usize)> {
    let (len, crc) = frame_at(bytes, at)?;
    let payload = bytes.get(at + HEADER..(at + HEADER).checked_add(len)?)?;
    if payload.len() < 12 || crc32c::crc32c(payload) != crc {
        return None;
    }
    let first = u64::from_le_bytes(payload[..8].try_into().ok()?);
    let count = u32::from_le_bytes(payload[8..12].try_into().ok()?) as usize;
    if payload.len() != 12 + count.checked_mul(size)? {
        return None;
    }
    Some((first, count, &payload[12..], HEADER + len))
}

/// The bytes from `at` to the end when they are one whole entry frame (magic, a length that
/// ends exactly at the end of the file, a count that fits it) that fails only its checksum:
/// a write cut short never leaves that, damage on disk does. The damage names the
/// transitions the entry held.
fn whole_frame(bytes: &[u8], at: usize, size: usize) -> Option<Damage> {
    let (len, _) = frame_at(bytes, at)?;
    let payload = bytes.get(at + HEADER..)?;
    if payload.len() != len || len < 12 {
        return None;
    }
    let count = u32::from_le_bytes(payload[8..12].try_into().ok()?) as u64;
    let fits = 12u64.checked_add(count.checked_mul(size as u64)?)? == len as u64;
    Some(Damage {
        offset: at as u64,
        bytes: (HEADER + len) as u64,
        entries_after: 0,
        transitions_after: if fits { count } else { 0 },
    })
}

/// The next intact entry at or after `from`.
fn next_entry(bytes: &[u8], from: usize, size: usize) -> Option<usize> {
    (from..bytes.len().saturating_sub(HEADER - 1))
        .filter(|&i| &bytes[i..i + 4] == MAGIC)
        .find(|&i| entry_at(bytes, i, size).is_some())
}

/// The entries and transitions intact from `from` on, skipping damage.
#[expect(clippy::expect_used, reason = "the entry was found intact by the scan above")]
fn intact_after(bytes: &[u8], mut from: usize, size: usize) -> (u64, u64) {
    let (mut entries, mut transitions) = (0, 0);
    while let Some(i) = next_entry(bytes, from, size) {
        let (_, count, _, len) = entry_at(bytes, i, size).expect("found intact");
        entries += 1;
        transitions += count as u64;
        from = i + len;
    }
    (entries, transitions)
}

/// Reads the log at `path` (a missing file is an empty log), handing each entry's first key
/// and its record bytes (`count` records of [`record_size`]) to `f`.
///
/// An entry that fails its checks with nothing intact after it is a torn tail (its write
/// never finished, so it was never acknowledged): reading stops there. One with intact
/// entries after it is damage: without `salvage` the read fails with a [`Damage`] (and
/// hands nothing to `f`); with it, the damaged bytes are skipped and the rest restored.
#[expect(clippy::expect_used, reason = "the entry was found intact by the scan above")]
pub fn read(
    path: &Path,
    layout: Layout,
    salvage: bool,
    mut f: impl FnMut(u64, usize, &[u8]),
) -> std::io::Result<Result<Recovered, Damage>> {
    let mut bytes = Vec::new();
    match File::open(path) {
        Ok(mut file) => {
            file.read_to_end(&mut bytes)?;
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Ok(Recovered::default())),
        Err(e) => return Err(e),
    }
    let size = record_size(layout);
    // First pass: find damage before handing anything over.
    let mut at = 0usize;
    let mut good: Vec<(usize, usize)> = Vec::new();
    let mut salvaged = Vec::new();
    let mut damaged_tail = None;
    loop {
        if let Some((_, _, _, len)) = entry_at(&bytes, at, size) {
            good.push((at, len));
            at += len;
            continue;
        }
        if at >= bytes.len() {
            break;
        }
        match next_entry(&bytes, at + 1, size) {
            None => {
                damaged_tail = whole_frame(&bytes, at, size);
                break; // a torn tail, or a damaged last entry
            }
            Some(next) => {
                let (entries_after, transitions_after) = intact_after(&bytes, next, size);
                let damage =
                    Damage { offset: at as u64, bytes: (next - at) as u64, entries_after, transitions_after };
                if !salvage {
                    return Ok(Err(damage));
                }
                salvaged.push(damage);
                at = next;
            }
        }
    }
    let mut out = Recovered::default();
    for (i, _) in &good {
        let (first, count, records, _) = entry_at(&bytes, *i, size).expect("checked");
        f(first, count, records);
        out.entries += 1;
        out.transitions += count as u64;
    }
    out.valid_bytes = at as u64;
    out.dropped_bytes = (bytes.len() - at) as u64;
    out.salvaged = salvaged;
    out.damaged_tail = damaged_tail;
    Ok(Ok(out))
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
        let mut file = lock(&self.file);
        let start = file.stream_position()?;
        if let Err(e) = file.write_all(&entry) {
            // A write that failed part way (the disk full) would leave a torn entry in the
            // middle of the log once later appends succeed: cut the file back to where the
            // entry began, so the log stays as it was and the replay restarts without a
            // salvage once there is room.
            let back = file.set_len(start).and_then(|()| file.seek(SeekFrom::Start(start)).map(|_| ()));
            if let Err(b) = back {
                tracing::error!(
                    "write-ahead log {}: could not cut a failed append back to {start} bytes: {b}",
                    self.path.display()
                );
            }
            return Err(e);
        }
        drop(file);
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

#[cfg(test)]
mod tests {
    use super::*;

    const LAYOUT: Layout = Layout { beams: 4, actions: 3 };

    fn record<'a>(lidar: &'a [u8], target: &'a [f32], mask: &'a [u8]) -> Record<'a> {
        Record {
            lidar_q16: lidar,
            target,
            mask_q8: mask,
            action: 1,
            reward: 0.5,
            terminated: false,
            next_lidar_q16: lidar,
            next_target: target,
            next_mask_q8: mask,
            weights_version: 3,
            priority: 0.0,
        }
    }

    /// Two entries of 2 and 3 transitions.
    fn log(dir: &Path) -> PathBuf {
        let (lidar, target, mask) = ([9u8; 8], [0.1f32, 0.2, 0.3, 0.4, 0.5], [250u8; 3]);
        let r = record(&lidar, &target, &mask);
        let path = dir.join("t.wal");
        let wal = Wal::open(&path, 0, LAYOUT).unwrap();
        wal.append(0, &[r, r]).unwrap();
        wal.append(2, &[r, r, r]).unwrap();
        path
    }

    #[test]
    fn a_whole_last_entry_that_fails_its_checksum_is_damage_not_a_torn_write() {
        let dir = tempfile::tempdir().unwrap();
        let path = log(dir.path());
        let whole = std::fs::read(&path).unwrap();
        let clean = read(&path, LAYOUT, false, |_, _, _| {}).unwrap().unwrap();
        assert_eq!((clean.entries, clean.transitions, clean.damaged_tail), (2, 5, None));
        // A flipped byte inside the last entry's records: its frame is whole.
        let mut bytes = whole.clone();
        let n = bytes.len();
        bytes[n - 10] ^= 0x40;
        std::fs::write(&path, &bytes).unwrap();
        let found = read(&path, LAYOUT, false, |_, _, _| {}).unwrap().unwrap();
        assert_eq!((found.entries, found.transitions), (1, 2));
        let d = found.damaged_tail.expect("reported as damage");
        assert_eq!(d.transitions_after, 3, "it names the transitions the entry held: {d:?}");
        // A write cut short (the file ends inside the entry) is a torn tail, not damage.
        std::fs::write(&path, &whole[..n - 10]).unwrap();
        let torn = read(&path, LAYOUT, false, |_, _, _| {}).unwrap().unwrap();
        assert_eq!((torn.entries, torn.damaged_tail), (1, None));
        assert!(torn.dropped_bytes > 0);
    }
}
