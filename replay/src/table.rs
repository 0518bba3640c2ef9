//! The replay table: fixed-size records in flat ring arrays (FIFO eviction), uniform or
//! prioritised sampling (a sum tree over p^exponent), and a byte format for checkpoints.
//!
//! A record is stored as it travels on the wire: lidar as u16 fractions of range_max, the
//! mask as one byte per action (fraction x 250), so inserting and sampling copy bytes and
//! never convert. Each item has a key, its insertion number; an item lives in slot
//! `key % capacity` until `capacity` newer items have been inserted.
//!
//! Each observation is stored once. The observations live in a ring of their own
//! ([`ObservationStore`]); a transition holds the indices of its observation and of its
//! next one. An episode's transitions arrive one after another (from each environment of
//! each actor, interleaved), and the observation of step t+1 is the next observation of
//! step t: an arriving observation whose bytes equal a recently stored next observation
//! takes that slot instead of a new one (found by CRC32C, confirmed byte for byte). So a
//! transition costs one observation, not two, plus its scalars: about half the memory, as
//! Reverb's trajectories share their steps. The ring has `capacity + capacity/16 + 1024`
//! slots, enough for episodes of 16 steps or more; when observations are not shared (short
//! episodes, unrelated transitions) the ring fills first and the oldest transitions are
//! evicted early, counted in [`Table::evicted_early`]. Checkpoints and the write-ahead log
//! keep whole records, so their formats do not depend on the sharing.

pub use crate::codec::{decode_record, encode_record, record_size};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::io::{Read, Write};

mod store;
mod sumtree;
use store::{NO_OWNER, Obs, ObservationStore};
use sumtree::SumTree;

/// The highest priority an item may have: a larger one (an |TD error| no learner of this
/// project produces, or a hostile client) is stored as this. With the default exponent 0.6,
/// one item at the bound against items at 1 is drawn about 250x as often, not always.
pub const MAX_PRIORITY: f32 = 1.0e4;
/// The lowest: priorities below it are stored as it, so that every item can still be drawn.
pub const MIN_PRIORITY: f32 = 1.0e-6;

/// Length of the target encoding.
pub const TARGET_LEN: usize = escape_sim::observation::TARGET_LEN;

/// What every record holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    pub beams: usize,
    pub actions: usize,
}

/// One transition, borrowed from wherever it was decoded.
#[derive(Debug, Clone, Copy)]
pub struct Record<'a> {
    pub lidar_q16: &'a [u8],
    pub target: &'a [f32],
    pub mask_q8: &'a [u8],
    pub action: u8,
    pub reward: f32,
    pub terminated: bool,
    pub next_lidar_q16: &'a [u8],
    pub next_target: &'a [f32],
    pub next_mask_q8: &'a [u8],
    pub weights_version: u64,
    /// Initial priority (0 or less: the table's current maximum).
    pub priority: f32,
}

/// A sampled batch, by column.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Columns {
    pub size: usize,
    pub lidar_q16: Vec<u8>,
    pub target: Vec<f32>,
    pub mask_q8: Vec<u8>,
    pub action: Vec<u8>,
    pub reward: Vec<f32>,
    pub terminated: Vec<u8>,
    pub next_lidar_q16: Vec<u8>,
    pub next_target: Vec<f32>,
    pub next_mask_q8: Vec<u8>,
    pub weights_version: Vec<u64>,
    pub keys: Vec<u64>,
    pub probability: Vec<f64>,
}

/// How items are drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sampler {
    Uniform,
    /// Proportional to priority^exponent (Schaul et al. 2016).
    Prioritized {
        exponent: f64,
    },
}

impl Sampler {
    /// The sampler `[replay]` asks for: prioritised with `exponent` when `prioritized`.
    pub fn of(prioritized: bool, exponent: f64) -> Self {
        if prioritized { Sampler::Prioritized { exponent } } else { Sampler::Uniform }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum TableError {
    #[error("checkpoint {0}")]
    Format(String),
    #[error("checkpoint was written for {what} {found}, this table has {want}")]
    Mismatch { what: &'static str, found: u64, want: u64 },
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

pub struct Table {
    layout: Layout,
    capacity: usize,
    sampler: Sampler,
    /// Key of the next insert (= items ever inserted).
    next_key: u64,
    len: usize,
    obs: ObservationStore,
    /// Per transition slot: the observation slots of its observation and next observation.
    obs_at: Vec<u32>,
    next_at: Vec<u32>,
    action: Vec<u8>,
    reward: Vec<f32>,
    terminated: Vec<u8>,
    version: Vec<u64>,
    priority: Vec<f32>,
    tree: Option<SumTree>,
    max_priority: f32,
    /// Transitions evicted before `capacity` newer ones came (their observations' slots
    /// were needed: observations not shared).
    evicted_early: u64,
}

impl Table {
    pub fn new(layout: Layout, capacity: usize, sampler: Sampler) -> Self {
        let capacity = capacity.max(1);
        Self {
            layout,
            capacity,
            sampler,
            next_key: 0,
            len: 0,
            obs: ObservationStore::new(layout, capacity),
            obs_at: vec![0; capacity],
            next_at: vec![0; capacity],
            action: vec![0; capacity],
            reward: vec![0.0; capacity],
            terminated: vec![0; capacity],
            version: vec![0; capacity],
            priority: vec![0.0; capacity],
            tree: matches!(sampler, Sampler::Prioritized { .. }).then(|| SumTree::new(capacity)),
            max_priority: 1.0,
            evicted_early: 0,
        }
    }

    pub fn layout(&self) -> Layout {
        self.layout
    }
    pub fn capacity(&self) -> usize {
        self.capacity
    }
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// Items ever inserted (the next key).
    pub fn inserted(&self) -> u64 {
        self.next_key
    }
    /// Items evicted so far.
    pub fn evicted(&self) -> u64 {
        self.next_key - self.len as u64
    }
    /// Transitions evicted before `capacity` newer ones were inserted, to free the slots of
    /// their observations (observations not shared by consecutive transitions).
    pub fn evicted_early(&self) -> u64 {
        self.evicted_early
    }
    /// Observations stored (slots written) so far, and the observation slots of the ring.
    pub fn observations(&self) -> (u64, usize) {
        (self.obs.allocated, self.obs.slots)
    }
    /// Bytes the table takes in memory per transition of its capacity (observations and
    /// scalars; the prioritised sampler's tree not counted).
    pub fn record_bytes(&self) -> usize {
        table_bytes(self.layout, self.capacity).div_ceil(self.capacity)
    }

    /// Evicts the oldest items through key `through`.
    fn evict_through(&mut self, through: u64) {
        while self.len > 0 {
            let oldest = self.next_key - self.len as u64;
            if oldest > through {
                break;
            }
            if oldest + (self.capacity as u64) > self.next_key {
                self.evicted_early += 1;
            }
            let i = (oldest % self.capacity as u64) as usize;
            if let Some(tree) = self.tree.as_mut() {
                tree.set(i, 0.0);
            }
            self.len -= 1;
        }
    }

    /// Stores `o` for transition `key` in a new slot, evicting what still refers to that slot.
    fn store(&mut self, o: &Obs, key: u64) -> (usize, u64) {
        let (_, owner) = self.obs.next_slot();
        if owner != NO_OWNER {
            self.evict_through(owner);
        }
        self.obs.write(o, key)
    }

    /// Inserts one record (its lengths must match the layout: the server validates first),
    /// evicting the oldest when full. Returns its key.
    pub fn push(&mut self, r: &Record) -> u64 {
        let (b, a) = (self.layout.beams, self.layout.actions);
        debug_assert_eq!(r.lidar_q16.len(), 2 * b);
        debug_assert_eq!(r.mask_q8.len(), a);
        let key = self.next_key;
        let i = (key % self.capacity as u64) as usize;
        if self.len == self.capacity {
            // The item in slot i goes (and with it what it held of the observation ring).
            self.evict_through(key - self.capacity as u64);
        }
        let o = Obs { lidar: r.lidar_q16, target: r.target, mask: r.mask_q8 };
        let next = Obs { lidar: r.next_lidar_q16, target: r.next_target, mask: r.next_mask_q8 };
        let at = match self.obs.find(&o, o.checksum()) {
            Some(j) => {
                self.obs.owner[j] = key;
                j
            }
            None => self.store(&o, key).0,
        };
        let next_at = if next.same(&o) {
            at
        } else {
            let sum = next.checksum();
            let (j, n) = self.store(&next, key);
            self.obs.remember(sum, n);
            j
        };
        // Storing the next observation may have evicted what referred to `at`'s old
        // contents, never `at` itself (find refuses a slot the next allocation overwrites).
        self.obs_at[i] = at as u32;
        self.next_at[i] = next_at as u32;
        self.action[i] = r.action;
        self.reward[i] = r.reward;
        self.terminated[i] = r.terminated as u8;
        self.version[i] = r.weights_version;
        let p = if r.priority > 0.0 && r.priority.is_finite() { r.priority } else { self.max_priority };
        self.set_priority_slot(i, p);
        self.next_key += 1;
        self.len += 1;
        key
    }

    fn set_priority_slot(&mut self, i: usize, p: f32) {
        // Bounded: one item of priority 3e38 would otherwise take every sample from then on
        // (and its sum tree's totals overflow to infinity).
        let p = p.clamp(MIN_PRIORITY, MAX_PRIORITY);
        self.priority[i] = p;
        self.max_priority = self.max_priority.max(p);
        if let (Some(tree), Sampler::Prioritized { exponent }) = (self.tree.as_mut(), self.sampler) {
            tree.set(i, (p as f64).powf(exponent));
        }
    }

    /// The slot of `key` if that item is still in the table.
    fn slot(&self, key: u64) -> Option<usize> {
        (key < self.next_key && key >= self.next_key - self.len as u64)
            .then(|| (key % self.capacity as u64) as usize)
    }

    /// Sets the priorities of items still in the table; returns how many keys were gone.
    pub fn update_priorities(&mut self, keys: &[u64], priorities: &[f32]) -> usize {
        let mut missing = 0;
        for (&k, &p) in keys.iter().zip(priorities) {
            match self.slot(k) {
                Some(i) if p.is_finite() && p > 0.0 => self.set_priority_slot(i, p),
                Some(_) => {}
                None => missing += 1,
            }
        }
        missing
    }

    /// Columns with room for `n` rows.
    fn columns(&self, n: usize) -> Columns {
        let (b, a) = (self.layout.beams, self.layout.actions);
        Columns {
            size: n,
            lidar_q16: Vec::with_capacity(n * 2 * b),
            next_lidar_q16: Vec::with_capacity(n * 2 * b),
            mask_q8: Vec::with_capacity(n * a),
            next_mask_q8: Vec::with_capacity(n * a),
            target: Vec::with_capacity(n * TARGET_LEN),
            next_target: Vec::with_capacity(n * TARGET_LEN),
            ..Columns::default()
        }
    }

    /// Appends the item in slot `i` (key `key`, drawn with probability `prob`) to `c`.
    fn row(&self, c: &mut Columns, i: usize, key: u64, prob: f64) {
        let (o, n) = (self.obs.get(self.obs_at[i] as usize), self.obs.get(self.next_at[i] as usize));
        c.lidar_q16.extend_from_slice(o.lidar);
        c.next_lidar_q16.extend_from_slice(n.lidar);
        c.target.extend_from_slice(o.target);
        c.next_target.extend_from_slice(n.target);
        c.mask_q8.extend_from_slice(o.mask);
        c.next_mask_q8.extend_from_slice(n.mask);
        c.action.push(self.action[i]);
        c.reward.push(self.reward[i]);
        c.terminated.push(self.terminated[i]);
        c.weights_version.push(self.version[i]);
        c.keys.push(key);
        c.probability.push(prob);
    }

    /// Draws `n` items (with replacement). The table must not be empty.
    pub fn sample(&self, n: usize, rng: &mut ChaCha8Rng) -> Columns {
        assert!(self.len > 0, "sampling an empty table");
        let mut c = self.columns(n);
        let oldest = self.next_key - self.len as u64;
        for _ in 0..n {
            let (i, prob) = match &self.tree {
                Some(tree) if tree.total() > 0.0 => {
                    let total = tree.total();
                    let mut i = tree.find(rng.random::<f64>() * total).min(self.capacity - 1);
                    if tree.get(i) <= 0.0 {
                        // Rounding at a boundary: the newest item instead.
                        i = ((self.next_key - 1) % self.capacity as u64) as usize;
                    }
                    (i, tree.get(i) / total)
                }
                _ => {
                    let k = oldest + rng.random_range(0..self.len as u64);
                    ((k % self.capacity as u64) as usize, 1.0 / self.len as f64)
                }
            };
            // The key of the item in slot i: the newest key congruent to i.
            let newest = self.next_key - 1;
            let back =
                (newest % self.capacity as u64 + self.capacity as u64 - i as u64) % self.capacity as u64;
            self.row(&mut c, i, newest - back, prob);
        }
        c
    }

    /// The key of the oldest item still in the table (= [`Table::inserted`] when empty).
    pub fn oldest_key(&self) -> u64 {
        self.next_key - self.len as u64
    }

    /// A queue's sample: the items of keys `from..from + n` that are in the table, in key
    /// order (probability 1 each); fewer rows where some are not (gone, or not yet inserted).
    pub fn take(&self, from: u64, n: usize) -> Columns {
        let keys = from.max(self.oldest_key())..(from + n as u64).min(self.next_key);
        let mut c = self.columns(keys.clone().count());
        for k in keys {
            self.row(&mut c, (k % self.capacity as u64) as usize, k, 1.0);
        }
        c
    }

    /// The items in key order (oldest first), as records, for checkpoints and tests.
    fn for_each(&self, mut f: impl FnMut(u64, Record)) {
        for k in self.next_key - self.len as u64..self.next_key {
            let i = (k % self.capacity as u64) as usize;
            let (o, n) = (self.obs.get(self.obs_at[i] as usize), self.obs.get(self.next_at[i] as usize));
            f(
                k,
                Record {
                    lidar_q16: o.lidar,
                    target: o.target,
                    mask_q8: o.mask,
                    action: self.action[i],
                    reward: self.reward[i],
                    terminated: self.terminated[i] != 0,
                    next_lidar_q16: n.lidar,
                    next_target: n.target,
                    next_mask_q8: n.mask,
                    weights_version: self.version[i],
                    priority: self.priority[i],
                },
            )
        }
    }

    /// Writes the table, with `extra` counters (the rate limiter's), in the checkpoint
    /// format: `b"ESCR"`, format 2 (u32), beams, actions, next key, items (u64 each), the
    /// extra counters (count u32, then name length u16, name, value f64), then the items
    /// oldest first, each field little-endian ([`encode_record`]), then the CRC32C of every
    /// byte before it (u32). Format 1 (round 1) had no checksum.
    pub fn write_to(&self, w: &mut impl Write, extra: &[(&str, f64)]) -> std::io::Result<()> {
        let mut w = Crc32cWriter { inner: w, crc: 0 };
        self.write_body(&mut w, extra)?;
        let crc = w.crc;
        w.inner.write_all(&crc.to_le_bytes())
    }

    fn write_body(&self, w: &mut impl Write, extra: &[(&str, f64)]) -> std::io::Result<()> {
        w.write_all(b"ESCR")?;
        w.write_all(&CHECKPOINT_FORMAT.to_le_bytes())?;
        for v in [self.layout.beams as u64, self.layout.actions as u64, self.next_key, self.len as u64] {
            w.write_all(&v.to_le_bytes())?;
        }
        w.write_all(&(extra.len() as u32).to_le_bytes())?;
        for (name, v) in extra {
            w.write_all(&(name.len() as u16).to_le_bytes())?;
            w.write_all(name.as_bytes())?;
            w.write_all(&v.to_le_bytes())?;
        }
        let mut result = Ok(());
        let mut buf = Vec::with_capacity(record_size(self.layout));
        self.for_each(|_, r| {
            if result.is_err() {
                return;
            }
            buf.clear();
            encode_record(&r, &mut buf);
            result = w.write_all(&buf);
        });
        result
    }

    /// Reads a checkpoint into a new table of `capacity` and `sampler` (the capacity may
    /// differ from the writer's: the newest items that fit are kept). Returns the table and
    /// the extra counters.
    pub fn read_from(
        r: &mut impl Read,
        layout: Layout,
        capacity: usize,
        sampler: Sampler,
    ) -> Result<(Self, Vec<(String, f64)>), TableError> {
        let mut r = Crc32cReader { inner: r, crc: 0 };
        let (t, extra, format) = Self::read_body(&mut r, layout, capacity, sampler)?;
        if format >= 2 {
            let computed = r.crc;
            let mut b = [0u8; 4];
            r.inner
                .read_exact(&mut b)
                .map_err(|_| TableError::Format("is truncated (no checksum at the end)".into()))?;
            let stored = u32::from_le_bytes(b);
            if stored != computed {
                return Err(TableError::Format(format!(
                    "is corrupt: the CRC32C of its items is {computed:08x}, the file says {stored:08x}; refusing to load it"
                )));
            }
        }
        Ok((t, extra))
    }

    fn read_body(
        r: &mut impl Read,
        layout: Layout,
        capacity: usize,
        sampler: Sampler,
    ) -> Result<(Self, Extra, u32), TableError> {
        let mut magic = [0u8; 4];
        r.read_exact(&mut magic).map_err(|_| TableError::Format("is empty or truncated".into()))?;
        if &magic != b"ESCR" {
            return Err(TableError::Format("is not an escape replay checkpoint (no ESCR magic)".into()));
        }
        let u32_ = |r: &mut dyn Read| -> Result<u32, TableError> {
            let mut b = [0u8; 4];
            r.read_exact(&mut b).map_err(|_| TableError::Format("is truncated".into()))?;
            Ok(u32::from_le_bytes(b))
        };
        let u64_ = |r: &mut dyn Read| -> Result<u64, TableError> {
            let mut b = [0u8; 8];
            r.read_exact(&mut b).map_err(|_| TableError::Format("is truncated".into()))?;
            Ok(u64::from_le_bytes(b))
        };
        let format = u32_(r)?;
        if format != 1 && format != CHECKPOINT_FORMAT {
            return Err(TableError::Format(format!(
                "has format {format}; this build reads formats 1 and {CHECKPOINT_FORMAT}"
            )));
        }
        let (beams, actions) = (u64_(r)?, u64_(r)?);
        if beams != layout.beams as u64 {
            return Err(TableError::Mismatch {
                what: "lidar beams",
                found: beams,
                want: layout.beams as u64,
            });
        }
        if actions != layout.actions as u64 {
            return Err(TableError::Mismatch {
                what: "actions",
                found: actions,
                want: layout.actions as u64,
            });
        }
        let (next_key, items) = (u64_(r)?, u64_(r)?);
        if items > next_key {
            return Err(TableError::Format(format!("holds {items} items but only {next_key} were inserted")));
        }
        let n_extra = u32_(r)?;
        let mut extra = Vec::new();
        for _ in 0..n_extra.min(1024) {
            let mut l = [0u8; 2];
            r.read_exact(&mut l).map_err(|_| TableError::Format("is truncated".into()))?;
            let mut name = vec![0u8; u16::from_le_bytes(l) as usize];
            r.read_exact(&mut name).map_err(|_| TableError::Format("is truncated".into()))?;
            let v = f64::from_bits(u64_(r)?);
            extra.push((String::from_utf8_lossy(&name).into_owned(), v));
        }
        let mut t = Table::new(layout, capacity, sampler);
        // Keys continue from the writer's: the first item read gets key next_key - items.
        t.next_key = next_key - items;
        let mut buf = vec![0u8; record_size(layout)];
        for n in 0..items {
            r.read_exact(&mut buf)
                .map_err(|_| TableError::Format(format!("is truncated at item {n} of {items}")))?;
            decode_record(&buf, layout, |rec| {
                t.push(rec);
            });
        }
        Ok((t, extra, format))
    }
}

/// The extra counters of a checkpoint, by name.
pub type Extra = Vec<(String, f64)>;

/// Bytes a table of `capacity` transitions of `layout` takes in memory: its observation
/// ring and its per-transition scalars (the prioritised sampler's tree not counted).
pub fn table_bytes(layout: Layout, capacity: usize) -> usize {
    let capacity = capacity.max(1);
    let obs =
        ObservationStore::slots_for(capacity) * (2 * layout.beams + 4 * TARGET_LEN + layout.actions + 8);
    obs + capacity * (4 + 4 + 1 + 4 + 1 + 8 + 4)
}

/// The checkpoint format this build writes.
pub const CHECKPOINT_FORMAT: u32 = 2;

/// A writer that keeps the CRC32C of what went through it.
struct Crc32cWriter<'a, W: Write> {
    inner: &'a mut W,
    crc: u32,
}

impl<W: Write> Write for Crc32cWriter<'_, W> {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(b)?;
        self.crc = crc32c::crc32c_append(self.crc, &b[..n]);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

/// A reader that keeps the CRC32C of what went through it.
struct Crc32cReader<'a, R: Read> {
    inner: &'a mut R,
    crc: u32,
}

impl<R: Read> Read for Crc32cReader<'_, R> {
    fn read(&mut self, b: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(b)?;
        self.crc = crc32c::crc32c_append(self.crc, &b[..n]);
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    const L: Layout = Layout { beams: 4, actions: 3 };

    fn push(t: &mut Table, v: u8, priority: f32) -> u64 {
        let lidar = [v; 8];
        let target = [v as f32; 5];
        let mask = [v; 3];
        t.push(&Record {
            lidar_q16: &lidar,
            target: &target,
            mask_q8: &mask,
            action: v,
            reward: v as f32,
            terminated: v.is_multiple_of(2),
            next_lidar_q16: &lidar,
            next_target: &target,
            next_mask_q8: &mask,
            weights_version: v as u64 * 10,
            priority,
        })
    }

    #[test]
    fn fifo_eviction_keeps_the_newest() {
        let mut t = Table::new(L, 3, Sampler::Uniform);
        for v in 0..5 {
            assert_eq!(push(&mut t, v, 0.0), v as u64);
        }
        assert_eq!((t.len(), t.inserted(), t.evicted()), (3, 5, 2));
        let c = t.sample(300, &mut ChaCha8Rng::seed_from_u64(1));
        let mut seen: Vec<u8> = c.action.clone();
        seen.sort();
        seen.dedup();
        assert_eq!(seen, vec![2, 3, 4], "only the three newest items are drawn");
        for j in 0..c.size {
            assert_eq!(c.keys[j], c.action[j] as u64, "each sample reports its item's key");
            assert_eq!(c.lidar_q16[j * 8], c.action[j]);
            assert_eq!(c.target[j * 5], c.action[j] as f32);
            assert_eq!(c.weights_version[j], c.action[j] as u64 * 10);
            assert!((c.probability[j] - 1.0 / 3.0).abs() < 1e-12);
        }
    }

    #[test]
    fn prioritised_sampling_follows_the_priorities() {
        // A priority past the bound is stored at the bound: it does not take every sample.
        let mut huge = Table::new(L, 64, Sampler::Prioritized { exponent: 0.6 });
        for v in 0..40 {
            push(&mut huge, v, 1.0);
        }
        push(&mut huge, 200, 3.0e38);
        let c = huge.sample(20_000, &mut ChaCha8Rng::seed_from_u64(4));
        let share = c.action.iter().filter(|&&a| a == 200).count() as f64 / 20_000.0;
        let bound = (MAX_PRIORITY as f64).powf(0.6);
        assert!((share - bound / (bound + 40.0)).abs() < 0.02, "the 3e38 item drew {share}");
        assert!(share < 0.9, "one item of priority 3e38 takes {share} of the samples");

        let mut t = Table::new(L, 8, Sampler::Prioritized { exponent: 1.0 });
        push(&mut t, 0, 1.0);
        push(&mut t, 1, 3.0);
        let c = t.sample(20_000, &mut ChaCha8Rng::seed_from_u64(2));
        let ones = c.action.iter().filter(|&&a| a == 1).count() as f64 / 20_000.0;
        assert!((ones - 0.75).abs() < 0.02, "item 1 has 3/4 of the priority mass, drawn {ones}");
        // Priority updates move the mass; evicted keys are reported missing.
        assert_eq!(t.update_priorities(&[0, 1, 99], &[3.0, 1.0, 1.0]), 1);
        let c = t.sample(20_000, &mut ChaCha8Rng::seed_from_u64(3));
        let zeros = c.action.iter().filter(|&&a| a == 0).count() as f64 / 20_000.0;
        assert!((zeros - 0.75).abs() < 0.02, "{zeros}");
        let j = c.action.iter().position(|&a| a == 0).unwrap();
        assert!((c.probability[j] - 0.75).abs() < 1e-9);
        // New items take the maximum priority so far.
        push(&mut t, 2, 0.0);
        let c = t.sample(30_000, &mut ChaCha8Rng::seed_from_u64(4));
        let twos = c.action.iter().filter(|&&a| a == 2).count() as f64 / 30_000.0;
        assert!((twos - 3.0 / 7.0).abs() < 0.02, "{twos}");
    }

    #[test]
    fn checkpoint_round_trip_keeps_items_keys_and_counters() {
        let mut t = Table::new(L, 4, Sampler::Uniform);
        for v in 0..6 {
            push(&mut t, v, 0.0);
        }
        let mut bytes = Vec::new();
        t.write_to(&mut bytes, &[("samples", 1234.0)]).unwrap();
        let (r, extra) = Table::read_from(&mut bytes.as_slice(), L, 4, Sampler::Uniform).unwrap();
        assert_eq!(extra, vec![("samples".to_string(), 1234.0)]);
        assert_eq!((r.len(), r.inserted()), (4, 6));
        let mut a = Vec::new();
        let mut b = Vec::new();
        t.for_each(|k, r| a.push((k, r.action, r.reward, r.lidar_q16.to_vec(), r.weights_version)));
        r.for_each(|k, r| b.push((k, r.action, r.reward, r.lidar_q16.to_vec(), r.weights_version)));
        assert_eq!(a, b);
        // A smaller table keeps the newest items.
        let (small, _) = Table::read_from(&mut bytes.as_slice(), L, 2, Sampler::Uniform).unwrap();
        let mut c = Vec::new();
        small.for_each(|k, r| c.push((k, r.action)));
        assert_eq!(c, vec![(4, 4), (5, 5)]);
        // Wrong layout, truncation and garbage are refused with what was wrong.
        let e = Table::read_from(&mut bytes.as_slice(), Layout { beams: 5, actions: 3 }, 4, Sampler::Uniform)
            .err()
            .unwrap();
        assert!(e.to_string().contains("lidar beams 4"), "{e}");
        let e = Table::read_from(&mut &bytes[..bytes.len() - 7], L, 4, Sampler::Uniform).err().unwrap();
        assert!(e.to_string().contains("truncated at item 3 of 4"), "{e}");
        let e = Table::read_from(&mut &bytes[..bytes.len() - 2], L, 4, Sampler::Uniform).err().unwrap();
        assert!(e.to_string().contains("no checksum"), "{e}");
        // One flipped bit anywhere in the items is caught by the checksum.
        let mut flipped = bytes.clone();
        let at = flipped.len() - 20;
        flipped[at] ^= 0x10;
        let e = Table::read_from(&mut flipped.as_slice(), L, 4, Sampler::Uniform).err().unwrap();
        assert!(e.to_string().contains("corrupt") && e.to_string().contains("CRC32C"), "{e}");
        let e = Table::read_from(&mut &b"nope"[..], L, 4, Sampler::Uniform).err().unwrap();
        assert!(e.to_string().contains("ESCR"), "{e}");
    }

    /// Transitions of `envs` interleaved episodes: observation (e, t), next (e, t + 1),
    /// each tagged in its lidar bytes.
    fn tagged(e: u8, t: u32) -> [u8; 8] {
        let b = t.to_le_bytes();
        [e, b[0], b[1], b[2], b[3], 7, 7, 7]
    }

    fn push_step(t: &mut Table, e: u8, step: u32, next: [u8; 8]) -> u64 {
        let (obs, target, mask) = (tagged(e, step), [e as f32, 0.0, 0.0, 1.0, 0.0], [1u8, 2, 3]);
        t.push(&Record {
            lidar_q16: &obs,
            target: &target,
            mask_q8: &mask,
            action: e,
            reward: step as f32,
            terminated: false,
            next_lidar_q16: &next,
            next_target: &target,
            next_mask_q8: &mask,
            weights_version: step as u64,
            priority: 0.0,
        })
    }

    #[test]
    fn consecutive_transitions_share_their_observations() {
        let (cap, envs) = (20_000usize, 8u8);
        let mut t = Table::new(L, cap, Sampler::Uniform);
        let steps = 3 * cap as u32 / envs as u32;
        for step in 0..steps {
            for e in 0..envs {
                push_step(&mut t, e, step, tagged(e, step + 1));
            }
        }
        // One observation per transition (plus each episode's first): the capacity holds.
        let (stored, slots) = t.observations();
        assert_eq!(stored, steps as u64 * envs as u64 + envs as u64);
        assert!(slots < cap + cap / 8, "{slots} slots");
        assert_eq!((t.len(), t.evicted_early()), (cap, 0));
        // At SPEC's layout and capacity: one observation a transition, under 600 MB (two
        // copies each took 1,071 MB).
        let spec = table_bytes(Layout { beams: 500, actions: 42 }, 500_000);
        assert!(spec < 600_000_000 && spec / 500_000 < 1_200, "{spec} bytes");
        // Every live item still has its own observation and next observation.
        let mut n = 0;
        t.for_each(|_, r| {
            let step = r.weights_version as u32;
            assert_eq!(r.lidar_q16, tagged(r.action, step), "observation of item {step}");
            assert_eq!(r.next_lidar_q16, tagged(r.action, step + 1), "next observation of item {step}");
            n += 1;
        });
        assert_eq!(n, cap);
        let c = t.sample(1000, &mut ChaCha8Rng::seed_from_u64(5));
        for j in 0..c.size {
            let step = c.weights_version[j] as u32;
            assert_eq!(&c.lidar_q16[j * 8..(j + 1) * 8], tagged(c.action[j], step));
            assert_eq!(&c.next_lidar_q16[j * 8..(j + 1) * 8], tagged(c.action[j], step + 1));
        }
        // The checkpoint keeps whole records and reads back into the same sharing.
        let mut bytes = Vec::new();
        t.write_to(&mut bytes, &[]).unwrap();
        let (r, _) = Table::read_from(&mut bytes.as_slice(), L, cap, Sampler::Uniform).unwrap();
        assert_eq!((r.len(), r.observations().0), (cap, cap as u64 + envs as u64));
    }

    #[test]
    fn taking_in_key_order_gives_each_item_once_and_skips_what_is_gone() {
        let mut t = Table::new(L, 4, Sampler::Uniform);
        for v in 0..6u8 {
            push(&mut t, v, 1.0);
        }
        // Keys 0 and 1 were evicted (capacity 4): the take starts at the oldest there is.
        assert_eq!(t.oldest_key(), 2);
        let c = t.take(0, 3);
        assert_eq!(c.keys, vec![2]);
        let c = t.take(3, 2);
        assert_eq!((c.size, c.keys.clone(), c.action.clone()), (2, vec![3, 4], vec![3, 4]));
        assert!(c.probability.iter().all(|&p| p == 1.0));
        // Past the newest key: only what is there.
        assert_eq!(t.take(5, 10).keys, vec![5]);
        assert_eq!(t.take(6, 10).size, 0);
    }

    #[test]
    fn unshared_observations_evict_early_and_say_so() {
        let cap = 4000usize;
        let mut t = Table::new(L, cap, Sampler::Prioritized { exponent: 1.0 });
        // Every observation new: two slots a transition.
        for step in 0..3 * cap as u32 {
            push_step(&mut t, 1, 2 * step, tagged(1, 2 * step + 1));
        }
        let (_, slots) = t.observations();
        assert!(t.len() <= slots / 2 + 1 && t.len() >= slots / 2 - 1, "{} items in {slots} slots", t.len());
        assert!(t.evicted_early() > 0);
        assert_eq!(t.evicted(), t.inserted() - t.len() as u64);
        // What is left is whole and the newest; evicted items are never drawn.
        let oldest = t.inserted() - t.len() as u64;
        let c = t.sample(2000, &mut ChaCha8Rng::seed_from_u64(6));
        for j in 0..c.size {
            assert!(c.keys[j] >= oldest, "drew evicted item {}", c.keys[j]);
            let step = c.weights_version[j] as u32;
            assert_eq!(&c.lidar_q16[j * 8..(j + 1) * 8], tagged(1, step));
            assert_eq!(&c.next_lidar_q16[j * 8..(j + 1) * 8], tagged(1, step + 1));
        }
    }
}
