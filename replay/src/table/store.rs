//! The observation ring: each observation stored once, shared by the transition that
//! ends at it and the one that starts from it.

use super::*;

/// No transition references this observation slot.
pub(super) const NO_OWNER: u64 = u64::MAX;

/// How many recent next observations are remembered as candidates for sharing (a few
/// batches of every environment of every actor).
pub(super) const RECENT: usize = 65_536;

/// Observations, each stored once, in a ring of slots.
pub(super) struct ObservationStore {
    pub(super) layout: Layout,
    pub(super) slots: usize,
    pub(super) lidar: Vec<u8>,
    pub(super) target: Vec<f32>,
    pub(super) mask: Vec<u8>,
    /// Allocations ever made; allocation `n` is in slot `n % slots`.
    pub(super) allocated: u64,
    /// Per slot: the newest key of a transition that refers to it.
    pub(super) owner: Vec<u64>,
    /// Recently stored next observations: checksum -> allocation.
    pub(super) recent: std::collections::HashMap<u32, u64>,
    pub(super) order: std::collections::VecDeque<(u32, u64)>,
}

/// An observation as a transition carries it.
#[derive(Clone, Copy)]
pub(super) struct Obs<'a> {
    pub(super) lidar: &'a [u8],
    pub(super) target: &'a [f32],
    pub(super) mask: &'a [u8],
}

impl Obs<'_> {
    pub(super) fn checksum(&self) -> u32 {
        let mut c = crc32c::crc32c(self.lidar);
        for x in self.target {
            c = crc32c::crc32c_append(c, &x.to_le_bytes());
        }
        crc32c::crc32c_append(c, self.mask)
    }
    pub(super) fn same(&self, o: &Obs) -> bool {
        self.lidar == o.lidar
            && self.mask == o.mask
            && self.target.iter().zip(o.target).all(|(a, b)| a.to_bits() == b.to_bits())
    }
}

impl ObservationStore {
    /// Slots for a table of `capacity` transitions: two per transition for small tables
    /// (sharing never needed), else capacity + 1/16 + 1024.
    pub(super) fn slots_for(capacity: usize) -> usize {
        (2 * capacity).min(capacity + capacity / 16 + 1024)
    }

    pub(super) fn new(layout: Layout, capacity: usize) -> Self {
        let slots = Self::slots_for(capacity);
        Self {
            layout,
            slots,
            lidar: vec![0; slots * 2 * layout.beams],
            target: vec![0.0; slots * TARGET_LEN],
            mask: vec![0; slots * layout.actions],
            allocated: 0,
            owner: vec![NO_OWNER; slots],
            recent: std::collections::HashMap::new(),
            order: std::collections::VecDeque::new(),
        }
    }

    pub(super) fn get(&self, i: usize) -> Obs<'_> {
        let (b, a) = (self.layout.beams, self.layout.actions);
        Obs {
            lidar: &self.lidar[i * 2 * b..(i + 1) * 2 * b],
            target: &self.target[i * TARGET_LEN..(i + 1) * TARGET_LEN],
            mask: &self.mask[i * a..(i + 1) * a],
        }
    }

    /// The slot of a recently stored next observation equal to `o`, if it is still there
    /// and survives the allocation after it.
    pub(super) fn find(&self, o: &Obs, sum: u32) -> Option<usize> {
        let &n = self.recent.get(&sum)?;
        if n + self.slots as u64 <= self.allocated {
            return None;
        }
        let i = (n % self.slots as u64) as usize;
        self.get(i).same(o).then_some(i)
    }

    /// Remembers slot allocation `n` (a next observation) as a candidate for sharing.
    pub(super) fn remember(&mut self, sum: u32, n: u64) {
        self.recent.insert(sum, n);
        self.order.push_back((sum, n));
        if self.order.len() > RECENT
            && let Some((s, old)) = self.order.pop_front()
            && self.recent.get(&s) == Some(&old)
        {
            self.recent.remove(&s);
        }
    }

    /// The slot the next allocation overwrites, and the newest key that still refers to it.
    pub(super) fn next_slot(&self) -> (usize, u64) {
        let i = (self.allocated % self.slots as u64) as usize;
        (i, self.owner[i])
    }

    /// Writes `o` into the next slot (its old transitions must be gone) for `key`.
    pub(super) fn write(&mut self, o: &Obs, key: u64) -> (usize, u64) {
        let (b, a) = (self.layout.beams, self.layout.actions);
        let (i, _) = self.next_slot();
        self.lidar[i * 2 * b..(i + 1) * 2 * b].copy_from_slice(o.lidar);
        self.target[i * TARGET_LEN..(i + 1) * TARGET_LEN].copy_from_slice(o.target);
        self.mask[i * a..(i + 1) * a].copy_from_slice(o.mask);
        self.owner[i] = key;
        let n = self.allocated;
        self.allocated += 1;
        (i, n)
    }
}
