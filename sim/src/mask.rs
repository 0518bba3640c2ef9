//! The precomputed action mask (paper section "Efficient Action Mask", SPEC section 4).
//!
//! Once per robot and lidar configuration, for every action `a`, sub-step `k = 1..K` and
//! beam `j`, [`MaskTable`] stores the boundary distance `B[a][k][j]`: the farthest distance
//! along beam `j` at which the ray meets the footprint at any of the sub-step poses `1..=k`
//! (expressed in the robot's current frame), or 0 where it meets none of them. At run time an
//! action may run for `k` sub-steps when every beam reads farther than `B[a][k][j] + margin`.
//! No ray is cast: it is `A x K x beams` comparisons at most, and in practice one pass of
//! `A x beams` (the full-interval check) for the actions that are entirely safe.
//!
//! Why it is conservative: an obstacle point inside a swept footprint lies on some beam
//! (up to the angular gap between beams) nearer than that footprint's far boundary on that
//! beam, so the beam reads nearer than the boundary; occluded obstacles are behind a nearer
//! return. The margin covers corners that fall between two beams; obstacles thinner than the
//! beam spacing at their range (6 mm at 0.5 m with 500 beams) can slip between beams.

use crate::actions::ActionSet;
use crate::geometry::Pose;
use crate::lidar::{Lidar, Scan};
use crate::robot::Footprint;

/// The mask for one scan: for each action, how many of the K sub-steps are safe.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ActionMask {
    /// Largest safe sub-step per action, 0..=K.
    pub max_step: Vec<u8>,
    /// K.
    pub substeps: u8,
}

impl ActionMask {
    /// mask[a] = max_step[a] / K, in {0, 1/K, ..., 1}: the fraction of the interval that
    /// action `a` may run.
    pub fn fraction(&self, a: usize) -> f32 {
        self.max_step[a] as f32 / self.substeps as f32
    }

    /// All fractions, the network's "valid action distribution" input.
    pub fn fractions(&self) -> impl Iterator<Item = f32> + '_ {
        self.max_step.iter().map(|&m| m as f32 / self.substeps as f32)
    }

    pub fn is_valid(&self, a: usize) -> bool {
        self.max_step.get(a).is_some_and(|&m| m > 0)
    }

    pub fn valid_count(&self) -> usize {
        self.max_step.iter().filter(|&&m| m > 0).count()
    }

    /// True when no action can move at all: the episode ends as "stuck".
    pub fn all_invalid(&self) -> bool {
        self.max_step.iter().all(|&m| m == 0)
    }
}

/// The boundary distances of every action, sub-step and beam, plus the margin.
#[derive(Debug, Clone)]
pub struct MaskTable {
    actions: usize,
    substeps: usize,
    beams: usize,
    /// `B[a][k-1][j] + margin` where the ray meets the swept footprint, else 0 (no
    /// constraint), laid out `[a][k-1][j]`.
    thresholds: Vec<f32>,
}

impl MaskTable {
    /// Precomputes the table for this footprint, action set and lidar.
    pub fn new(footprint: &Footprint, actions: &ActionSet, lidar: &Lidar, margin: f32) -> Self {
        let (na, nk, nb) = (actions.len(), actions.substeps(), lidar.beams());
        let mut thresholds = vec![0.0f32; na * nk * nb];
        let mut boundary = vec![0.0f32; nb];
        for a in 0..na {
            let Some(action) = actions.get(a) else { continue };
            boundary.iter_mut().for_each(|b| *b = 0.0);
            for k in 1..=nk {
                let pose = actions.substep_pose(&Pose::default(), action, k);
                for (j, b) in boundary.iter_mut().enumerate() {
                    if let Some(t) = footprint.ray_far_exit(&pose, lidar.beam_direction(j)) {
                        *b = b.max(t);
                    }
                }
                let row = &mut thresholds[(a * nk + k - 1) * nb..][..nb];
                for (t, &b) in row.iter_mut().zip(&boundary) {
                    *t = if b > 0.0 { b + margin } else { 0.0 };
                }
            }
        }
        Self { actions: na, substeps: nk, beams: nb, thresholds }
    }

    pub fn substeps(&self) -> usize {
        self.substeps
    }

    pub fn actions(&self) -> usize {
        self.actions
    }

    pub fn beams(&self) -> usize {
        self.beams
    }

    /// Every threshold, laid out `[action][substep - 1][beam]`: the boundary distance plus
    /// the margin where the beam meets the footprint swept over sub-steps 1..=k, else 0 (no
    /// constraint). A sub-step k of action a is safe when every beam reads beyond its
    /// threshold (what `escape export onnx` writes into the mask model).
    pub fn thresholds(&self) -> &[f32] {
        &self.thresholds
    }

    /// The boundary distance `B[a][k][j]` (k in 1..=K), without the margin; 0 where the ray
    /// does not meet the swept footprint.
    pub fn boundary(&self, a: usize, k: usize, j: usize, margin: f32) -> f32 {
        let t = self.thresholds[(a * self.substeps + k - 1) * self.beams + j];
        if t > 0.0 { t - margin } else { 0.0 }
    }

    /// Whether every beam clears sub-steps 1..=k of action a.
    #[inline]
    fn clears(&self, ranges: &[f32], a: usize, k: usize) -> bool {
        let row = &self.thresholds[(a * self.substeps + k - 1) * self.beams..][..self.beams];
        // A branch-free fold vectorises; an early-exit `all` does not.
        ranges.iter().zip(row).fold(true, |ok, (&r, &t)| ok & (r > t))
    }

    /// The mask for one scan, written into `out`.
    ///
    /// The boundaries grow with k (each is a union over sub-steps 1..=k), so the safe
    /// sub-steps of an action are a prefix: check the full interval first (most actions pass
    /// in open space), then the first sub-step, then bisect.
    pub fn evaluate(&self, scan: &Scan, out: &mut ActionMask) {
        assert_eq!(scan.ranges.len(), self.beams, "scan has the lidar's beam count");
        let k_max = self.substeps;
        out.substeps = k_max as u8;
        out.max_step.clear();
        out.max_step.extend(
            (0..self.actions)
                .map(|a| {
                    if self.clears(&scan.ranges, a, k_max) {
                        return k_max;
                    }
                    if !self.clears(&scan.ranges, a, 1) {
                        return 0;
                    }
                    // Invariant: lo clears, hi does not.
                    let (mut lo, mut hi) = (1, k_max);
                    while hi - lo > 1 {
                        let mid = (lo + hi) / 2;
                        if self.clears(&scan.ranges, a, mid) {
                            lo = mid;
                        } else {
                            hi = mid;
                        }
                    }
                    lo
                })
                .map(|k| k as u8),
        );
    }

    /// The mask of `scan` with `extra` metres more margin: every range shortened by it.
    pub fn mask_with_margin(&self, scan: &Scan, extra: f32) -> ActionMask {
        if extra.is_nan() || extra <= 0.0 {
            return self.mask(scan);
        }
        let shorter = Scan { ranges: scan.ranges.iter().map(|r| (r - extra).max(0.0)).collect() };
        self.mask(&shorter)
    }

    /// Convenience: a fresh mask for `scan`.
    pub fn mask(&self, scan: &Scan) -> ActionMask {
        let mut m = ActionMask::default();
        self.evaluate(scan, &mut m);
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;
    use glam::Vec2;

    #[test]
    fn boundaries_of_the_current_footprint_and_a_forward_move() {
        let c = SimConfig::default();
        let f = Footprint::from_config(&c.robot);
        let actions = ActionSet::new(&c.robot, &c.actions);
        let lidar = Lidar::new(&c.lidar);
        let table = MaskTable::new(&f, &actions, &lidar, 0.01);
        // Action 2 + 4*9 (r = 5.12 fwd-left) moves ~0.15 m forward over the interval: the
        // front boundary on beam 0 is about 0.175 + 0.15; behind, the farthest of the swept
        // rear faces is the first sub-step's, 0.175 - 0.015.
        let a = 2 + 4 * 9;
        let front = table.boundary(a, 10, 0, 0.01);
        assert!((front - 0.325).abs() < 2e-3, "{front}");
        let rear = table.boundary(a, 10, 250, 0.01);
        assert!((rear - 0.160).abs() < 2e-3, "{rear}");
        // Rotation in place: every beam's boundary is at most the circumradius, at least
        // the inscribed radius, and grows with k.
        for j in 0..500 {
            let b1 = table.boundary(0, 1, j, 0.01);
            let b10 = table.boundary(0, 10, j, 0.01);
            assert!(b1 >= 0.175 - 1e-4 && b10 <= 0.2475 + 1e-4 && b10 >= b1);
        }
    }

    #[test]
    fn open_space_allows_everything_and_a_wall_blocks_forward() {
        let c = SimConfig::default();
        let f = Footprint::from_config(&c.robot);
        let actions = ActionSet::new(&c.robot, &c.actions);
        let lidar = Lidar::new(&c.lidar);
        let table = MaskTable::new(&f, &actions, &lidar, 0.01);
        let open = Scan { ranges: vec![8.0; 500] };
        let m = table.mask(&open);
        assert!(m.max_step.iter().all(|&k| k == 10));
        // A wall 0.25 m ahead: the front face is at 0.175, so forward motion of more than
        // ~0.065 m is unsafe, reversing is fine, and turning in place sweeps the corners
        // (0.2475) into the wall at beams near 45 degrees only if they read < 0.2575.
        let world = crate::world::World::new(vec![crate::world::Obstacle::rect(
            Vec2::new(0.35, 0.0),
            Vec2::new(0.1, 2.0),
            0.0,
        )])
        .unwrap();
        let mut scan = Scan::default();
        lidar.scan_exact(&world, &Pose::default(), &mut scan);
        let m = table.mask(&scan);
        let straight_fwd = 2 + 4 * 9;
        let straight_rev = 2 + 4 * 9 + 2;
        assert!(m.max_step[straight_fwd] > 0 && m.max_step[straight_fwd] < 10, "{:?}", m.max_step);
        assert_eq!(m.max_step[straight_rev], 10);
        // 0.15 m per interval at v_max: the last safe sub-step is at most 0.065 / 0.015 = 4.
        assert!(m.max_step[straight_fwd] <= 4);
        assert!(!m.all_invalid());
    }
}
