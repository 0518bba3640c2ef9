//! From what a lidar reports to what the policy and the mask see: one path for the
//! simulator's own scans and for real ones (`escape serve`, the ROS 2 node).
//!
//! 1. **Reading.** Readings without information (a dropout reported as 0, NaN, ... per
//!    REP 117) go through [`crate::laserscan::read`], as a real scan does: the network sees
//!    no return, the mask the nearer of the neighbouring readings (or the `unknown` bound).
//!    A scan with only valid readings (the simulator's noise-free or Gaussian ones) skips it.
//! 2. **Noise filter for the mask** ([`MaskFilter`], `[mask] median` and `noise_k`): a
//!    running median over `median` neighbouring beams, then each beam shortened by
//!    `noise_k · σ(r)` of the lidar's profile ([`crate::config::NoiseModel`]). One beam that
//!    reads a few millimetres short no longer masks every action in a tight spot; one that
//!    reads long is covered by the k·σ margin. With no noise and `median = 1` the mask sees
//!    the readings as they are.
//! 0. **Fusion while still** ([`Fusion`], `[mask] fuse`): before all that, while the robot
//!    stands still the last `fuse` scans are averaged beam by beam (valid readings only), so
//!    the noise falls as 1/√n — the robot that stopped because noise masked everything
//!    looks again, and sees better, before it gives up. Only for a noisy lidar: a
//!    noise-free one reads the same every time.

use crate::config::{NoiseModel, SimConfig};
use crate::laserscan::{LaserScan, Reading, ScanError};
use crate::lidar::Scan;

/// The noise filter the mask reads through.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MaskFilter {
    /// Beams in the running median (odd; 1 = off).
    pub median: usize,
    /// Beams of the running minimum after it (odd; 1 = off).
    pub erode: usize,
    /// Each beam is shortened by this many of its σ(r).
    pub noise_k: f32,
    pub noise: NoiseModel,
}

impl MaskFilter {
    pub fn of(config: &SimConfig) -> Self {
        Self {
            median: config.mask.median,
            erode: config.mask.erode,
            noise_k: config.mask.noise_k,
            noise: config.lidar.noise(),
        }
    }

    /// The filter for the mean of `scans` fused scans: the noise margin falls as 1/√n.
    pub fn fused(mut self, scans: usize) -> Self {
        if scans > 1 {
            self.noise_k /= (scans as f32).sqrt();
        }
        self
    }

    /// Whether the lidar is noisy or drops beams: the filter applies only then (a
    /// noise-free scan is read as it is, so the ideal lidar's mask is the table's).
    fn noisy(&self) -> bool {
        self.noise.is_noisy() || self.noise.dropout > 0.0
    }

    /// Whether the filter leaves every reading as it is.
    pub fn is_identity(&self) -> bool {
        !self.noisy()
            || (self.median <= 1 && self.erode <= 1 && !(self.noise_k > 0.0 && self.noise.is_noisy()))
    }

    /// Filters `ranges` (metres, a full turn, beam 0 ahead) in place; `scratch` is reused.
    pub fn apply(&self, ranges: &mut [f32], scratch: &mut Vec<f32>) {
        if self.is_identity() {
            return;
        }
        let n = ranges.len();
        if self.median > 1 && n >= self.median {
            let h = self.median / 2;
            scratch.clear();
            scratch.extend_from_slice(ranges);
            let mut window = [0.0f32; 15];
            let w = (2 * h + 1).min(window.len());
            let h = w / 2;
            for (j, r) in ranges.iter_mut().enumerate() {
                for (i, slot) in window[..w].iter_mut().enumerate() {
                    *slot = scratch[(j + n + i - h) % n];
                }
                window[..w].sort_unstable_by(f32::total_cmp);
                *r = window[h];
            }
        }
        if self.erode > 1 && n >= self.erode {
            let h = self.erode.min(15) / 2;
            scratch.clear();
            scratch.extend_from_slice(ranges);
            for (j, r) in ranges.iter_mut().enumerate() {
                *r = (0..=2 * h).map(|i| scratch[(j + n + i - h) % n]).fold(f32::INFINITY, f32::min);
            }
        }
        if self.noise_k > 0.0 && self.noise.is_noisy() {
            for r in ranges.iter_mut() {
                *r = (*r - self.noise_k * self.noise.sigma_at(*r)).max(0.0);
            }
        }
    }
}

/// The last scans of a robot standing still, averaged (`[mask] fuse`).
#[derive(Debug, Clone, Default)]
pub struct Fusion {
    history: std::collections::VecDeque<Vec<f32>>,
}

impl Fusion {
    /// Whether `[mask] fuse` applies to this config: more than one scan, a noisy lidar.
    pub fn applies(config: &SimConfig) -> bool {
        let n = config.lidar.noise();
        config.mask.fuse > 1 && (n.is_noisy() || n.dropout > 0.0)
    }

    pub fn reset(&mut self) {
        self.history.clear();
    }

    /// Scans in the average now.
    pub fn scans(&self) -> usize {
        self.history.len()
    }

    /// Adds a scan (`still`: taken from where the last one was, the robot at rest; else
    /// the average starts again) and writes the average of the last `limit` into `out`:
    /// per beam, the mean of its valid readings (finite, within [range_min, range_max)),
    /// or the newest reading as it is where none is valid. The same arithmetic in the same
    /// order wherever it runs (the simulator, the ROS 2 node).
    pub fn add(
        &mut self,
        ranges: &[f32],
        range_min: f32,
        range_max: f32,
        still: bool,
        limit: usize,
        out: &mut Vec<f32>,
    ) {
        if !still || self.history.front().is_some_and(|h| h.len() != ranges.len()) {
            self.history.clear();
        }
        while self.history.len() >= limit.max(1) {
            self.history.pop_front();
        }
        self.history.push_back(ranges.to_vec());
        out.clear();
        out.extend(ranges.iter().enumerate().map(|(j, &newest)| {
            let (mut sum, mut n) = (0.0f32, 0u32);
            for h in &self.history {
                let r = h[j];
                if r.is_finite() && r >= range_min && r < range_max {
                    sum += r;
                    n += 1;
                }
            }
            if n == 0 { newest } else { sum / n as f32 }
        }));
    }
}

/// The range the mask assumes where nothing is known (outside the field of view, a long
/// run of invalid readings): the circumscribed radius plus the margin and 5 mm, so that the
/// robot may turn in place and drive where it sees, never sweep into where it does not.
pub fn unknown_range(config: &SimConfig) -> f32 {
    config.circumscribed_radius() + config.mask.margin + 0.005
}

/// What the policy and the mask take from one scan of the simulator's own lidar.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Perceived {
    /// Ranges / range_max, in [0, 1]: the network's lidar input.
    pub network: Vec<f32>,
    /// Metres, for the mask: read conservatively and filtered.
    pub mask: Scan,
}

/// Reads `raw` (the simulator's lidar: `config.lidar.beams` beams over a turn, or the
/// average of `fused` of them) of a robot of footprint `body` into `out`; `velocity` is the
/// base's (odometry's twist) and `commanded` the command it was ramping towards, for a
/// rotating lidar's motion distortion ([`crate::laserscan::Deskew`]).
pub fn perceive(
    config: &SimConfig,
    body: &crate::robot::Footprint,
    raw: &Scan,
    fused: usize,
    (velocity, commanded): (crate::actions::Action, crate::actions::Action),
    out: &mut Perceived,
    scratch: &mut Vec<f32>,
) {
    let max = config.lidar.range_max;
    let noise = config.lidar.noise();
    let n = raw.ranges.len();
    let inc = std::f32::consts::TAU / n.max(1) as f32;
    // A moving robot's rotating scan, moved to where the robot is at its last beam.
    let motion = if fused > 1 || !config.lidar.deskew {
        None
    } else {
        crate::laserscan::Deskew::of(velocity.v, velocity.w, noise.scan_time / n.max(1) as f32, n)
            .ok()
            .flatten()
            .map(|d| d.ramping(crate::laserscan::Ramp::of(&config.robot, commanded)))
    };
    let scan = LaserScan {
        angle_min: 0.0,
        angle_max: 0.0,
        angle_increment: inc,
        range_min: config.lidar.range_min,
        range_max: max,
        ranges: &raw.ranges,
    };
    let unknown = unknown_range(config);
    // Off the centre or moving: the scan as a centred lidar at rest would read it (its
    // points re-binned by their direction from the rotation centre, the robot's own body
    // dropped); else read as it is where it has invalid readings.
    let reading = if config.lidar.is_mounted_off_centre() || motion.is_some() {
        Some(crate::laserscan::read_recentred(
            &scan,
            config.lidar.mount_pose(),
            body,
            n,
            motion,
            max,
            unknown,
        ))
    } else if noise.has_invalid() || raw.ranges.iter().any(|r| !r.is_finite()) {
        Some(crate::laserscan::read(&scan, n, max, unknown))
    } else {
        None
    };
    match reading {
        Some(Ok(Reading { network, mask, .. })) => {
            out.network = network;
            out.mask.ranges = mask;
        }
        // The simulator's own geometry is always readable; a failure leaves the mask
        // blind-safe (everything at 0) rather than free.
        Some(Err(ScanError { .. })) => {
            out.network = vec![0.0; n];
            out.mask.ranges = vec![0.0; n];
        }
        None => {
            out.network.clear();
            out.network.extend(raw.ranges.iter().map(|r| r / max));
            out.mask.ranges.clear();
            out.mask.ranges.extend_from_slice(&raw.ranges);
        }
    }
    MaskFilter::of(config).fused(fused).apply(&mut out.mask.ranges, scratch);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{InvalidReport, LidarProfile};

    #[test]
    fn a_median_removes_one_short_beam_and_keeps_a_three_beam_obstacle() {
        let mut c = SimConfig::default();
        c.mask.median = 3;
        // Noise-free: read as it is.
        assert!(MaskFilter::of(&c).is_identity());
        c.lidar.noise_sigma = 0.001;
        c.mask.noise_k = 0.0;
        let f = MaskFilter::of(&c);
        let mut r = vec![1.0f32; 20];
        r[5] = 0.2; // one beam short: noise
        r[10] = 0.3;
        r[11] = 0.3;
        r[12] = 0.3; // a leg three beams wide
        let mut scratch = Vec::new();
        f.apply(&mut r, &mut scratch);
        assert_eq!(r[5], 1.0);
        assert_eq!(r[11], 0.3);
        assert!(r[10] == 0.3 && r[12] == 0.3, "{r:?}");
        // Eroded by one beam on each side (`[mask] erode = 3`), and no further.
        assert!(r[9] == 0.3 && r[13] == 0.3 && r[8] == 1.0 && r[14] == 1.0, "{r:?}");
        // A mixed pixel at the leg's edge (read half way to the wall) does not trim it.
        let mut r = vec![1.0f32; 20];
        r[10..13].iter_mut().for_each(|x| *x = 0.3);
        r[12] = 0.65;
        f.apply(&mut r, &mut scratch);
        assert!(r[12] <= 0.3 && r[11] == 0.3, "{r:?}");
        c.mask.erode = 1;
        let mut r = vec![1.0f32; 20];
        r[10..13].iter_mut().for_each(|x| *x = 0.3);
        MaskFilter::of(&c).apply(&mut r, &mut scratch);
        assert_eq!((r[9], r[13]), (1.0, 1.0), "erode = 1 is off");
    }

    #[test]
    fn fusion_averages_valid_readings_while_still_and_starts_again_on_a_move() {
        let mut f = Fusion::default();
        let mut out = Vec::new();
        f.add(&[1.0, 0.0, 8.0, 0.5], 0.05, 8.0, false, 3, &mut out);
        assert_eq!(out, vec![1.0, 0.0, 8.0, 0.5]);
        f.add(&[1.2, 0.4, 8.0, f32::NAN], 0.05, 8.0, true, 3, &mut out);
        // Means of the valid ones; a beam never valid keeps the newest reading.
        assert!((out[0] - 1.1).abs() < 1e-6 && out[1] == 0.4 && out[2] == 8.0 && out[3] == 0.5, "{out:?}");
        f.add(&[1.4, 0.4, 8.0, 0.5], 0.05, 8.0, true, 3, &mut out);
        f.add(&[1.6, 0.4, 8.0, 0.5], 0.05, 8.0, true, 3, &mut out);
        assert_eq!(f.scans(), 3, "at most `limit`");
        assert!((out[0] - 1.4).abs() < 1e-6, "the last three: {out:?}");
        f.add(&[2.0, 0.4, 8.0, 0.5], 0.05, 8.0, false, 3, &mut out);
        assert_eq!((f.scans(), out[0]), (1, 2.0), "a move starts again");
    }

    #[test]
    fn the_noise_margin_follows_the_profile() {
        let mut c = SimConfig::default();
        c.lidar.profile = LidarProfile::Lds02;
        c.mask.noise_k = 2.0;
        let f = MaskFilter::of(&c);
        let mut r = vec![0.2f32, 1.0];
        f.apply(&mut r, &mut Vec::new());
        assert!((r[0] - (0.2 - 0.01)).abs() < 1e-6, "{r:?}");
        assert!((r[1] - (1.0 - 0.03)).abs() < 1e-6, "{r:?}");
        // The ideal lidar leaves the readings alone.
        c.lidar.profile = LidarProfile::Ideal;
        assert!(MaskFilter::of(&c).is_identity());
    }

    #[test]
    fn dropouts_reported_as_zero_are_read_as_a_real_scan_is_never_as_an_obstacle_at_the_lidar() {
        let mut c = SimConfig::default();
        c.lidar.dropout = 0.01;
        c.lidar.invalid = InvalidReport::Zero;
        let mut raw = Scan { ranges: vec![0.5f32; 500] };
        raw.ranges[100] = 0.0;
        raw.ranges[200..208].iter_mut().for_each(|r| *r = 0.0);
        raw.ranges[300..320].iter_mut().for_each(|r| *r = 0.0);
        // The reading alone (the erosion after it would spread the unseen bins by one).
        c.mask.erode = 1;
        let mut out = Perceived::default();
        let body = crate::robot::Footprint::from_config(&c.robot);
        let rest = (crate::actions::Action { w: 0.0, v: 0.0 }, crate::actions::Action { w: 0.0, v: 0.0 });
        perceive(&c, &body, &raw, 1, rest, &mut out, &mut Vec::new());
        // One missing beam: its neighbour's reading, for the network and the mask.
        assert_eq!((out.network[100], out.mask.ranges[100]), (0.5 / 8.0, 0.5));
        // A run of eight: no return for the network in its middle; the mask bridges it
        // with the nearer side (laserscan::read's rule), never reads 0 or range_max.
        assert_eq!(out.network[204], 1.0);
        assert_eq!(out.mask.ranges[204], 0.5);
        // A run of twenty is unseen: just outside the turning circle.
        assert_eq!(out.mask.ranges[310], unknown_range(&c));
        // The same scan with dropouts at range_max (the old convention) is free space.
        c.lidar.invalid = InvalidReport::Max;
        raw.ranges.iter_mut().filter(|r| **r == 0.0).for_each(|r| *r = 8.0);
        perceive(&c, &body, &raw, 1, rest, &mut out, &mut Vec::new());
        assert_eq!(out.mask.ranges[310], 8.0);
    }
}
