//! The prioritised sampler's sum tree.

/// A sum tree over `n` leaves: O(log n) update and proportional search.
#[derive(Debug, Clone)]
pub(super) struct SumTree {
    pub(super) leaves: usize,
    pub(super) tree: Vec<f64>,
}

impl SumTree {
    pub(super) fn new(n: usize) -> Self {
        let leaves = n.next_power_of_two();
        Self { leaves, tree: vec![0.0; 2 * leaves] }
    }
    pub(super) fn set(&mut self, i: usize, v: f64) {
        let mut j = i + self.leaves;
        self.tree[j] = v;
        while j > 1 {
            j /= 2;
            self.tree[j] = self.tree[2 * j] + self.tree[2 * j + 1];
        }
    }
    pub(super) fn get(&self, i: usize) -> f64 {
        self.tree[i + self.leaves]
    }
    pub(super) fn total(&self) -> f64 {
        self.tree[1]
    }
    /// The leaf where the running sum passes `u` (0 <= u < total).
    pub(super) fn find(&self, mut u: f64) -> usize {
        let mut j = 1;
        while j < self.leaves {
            let left = self.tree[2 * j];
            if u < left || self.tree[2 * j + 1] <= 0.0 {
                j *= 2;
            } else {
                u -= left;
                j = 2 * j + 1;
            }
        }
        j - self.leaves
    }
}
