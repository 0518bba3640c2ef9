//! The 2D lidar: `beams` rays evenly over 360 degrees from the robot centre, beam 0 along the
//! heading, counter-clockwise (as a ROS `sensor_msgs/LaserScan` with angle_min 0).
//!
//! A scan is an angular sweep rather than one ray cast per beam: each obstacle edge that
//! faces the sensor, and each disc, visits only the beams its angular span covers. That is
//! exact (the same ranges as casting every ray, see the tests against parry2d) and several
//! times faster than a bounding-volume ray cast.

use crate::config::LidarConfig;
use crate::geometry::{Pose, cross, fast_angle};
use crate::world::World;
use glam::Vec2;
use rand::Rng;
use rand_distr::Distribution;
use std::f32::consts::TAU;

/// A moving scan ([`Lidar::scan_along`]) holds the robot's pose for each this many parts
/// of the turn.
const MOVING_CHUNKS: usize = 16;
/// A depth edge for mixed pixels: neighbouring beams this far apart, metres.
pub const MIXED_PIXEL_EDGE: f32 = 0.05;

/// One lidar reading: a range per beam, metres, in `[range_min, range_max]`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Scan {
    pub ranges: Vec<f32>,
}

/// The lidar model: geometry of the beams and the range limits.
#[derive(Debug, Clone)]
pub struct Lidar {
    config: LidarConfig,
    /// Beam directions in the robot frame.
    dirs: Vec<Vec2>,
    increment: f32,
}

impl Lidar {
    pub fn new(config: &LidarConfig) -> Self {
        let n = config.beams;
        let increment = TAU / n as f32;
        let dirs = (0..n)
            .map(|j| {
                // In f64 so that beam 125 of 500 is exactly +y and not 1e-8 off.
                let a = j as f64 * std::f64::consts::TAU / n as f64;
                Vec2::new(a.cos() as f32, a.sin() as f32)
            })
            .collect();
        Self { config: config.clone(), dirs, increment }
    }

    pub fn beams(&self) -> usize {
        self.dirs.len()
    }

    /// Angle between neighbouring beams, radians.
    pub fn angle_increment(&self) -> f32 {
        self.increment
    }

    /// Direction of beam `j` in the robot frame.
    pub fn beam_direction(&self, j: usize) -> Vec2 {
        self.dirs[j]
    }

    pub fn config(&self) -> &LidarConfig {
        &self.config
    }

    /// The noise-free scan of `world` from `pose`, written into `out`.
    pub fn scan_exact(&self, world: &World, pose: &Pose, out: &mut Scan) {
        let n = self.dirs.len();
        out.ranges.clear();
        out.ranges.resize(n, self.config.range_max);
        self.scan_window(world, pose, 0, n, &mut out.ranges);
    }

    /// The noise-free ranges of beams `lo..hi` from `pose`, written into `ranges` (one per
    /// beam; the others are left alone).
    fn scan_window(&self, world: &World, pose: &Pose, lo: usize, hi: usize, ranges: &mut [f32]) {
        let n = self.dirs.len();
        let max = self.config.range_max;
        ranges[lo..hi].iter_mut().for_each(|r| *r = max);
        let origin = pose.position();
        let (s, c) = pose.theta.sin_cos();
        // World -> robot frame.
        let to_robot = |p: Vec2| {
            let d = p - origin;
            Vec2::new(c * d.x + s * d.y, -s * d.x + c * d.y)
        };
        let inv_inc = 1.0 / self.increment;
        let ni = n as i64;

        // Beams whose angle lies in [a0, a0 + span] (robot frame, radians), with one beam of
        // slack on each side for the approximate angles; the exact tests reject the extras.
        let beam_span = |a0: f32, span: f32| -> (i64, i64) {
            let first = (a0 * inv_inc).floor() as i64 - 1;
            let last = ((a0 + span) * inv_inc).ceil() as i64 + 1;
            (first, last.min(first + ni - 1))
        };

        for &(start, len, centre, radius) in &world.outlines {
            if centre.distance(origin) - radius >= max {
                continue;
            }
            let vs = &world.vertices[start as usize..(start + len) as usize];
            let mut a = to_robot(vs[len as usize - 1]);
            let mut ang_a = fast_angle(a.y, a.x);
            for &v in vs {
                let b = to_robot(v);
                let ang_b = fast_angle(b.y, b.x);
                // Counter-clockwise outline: the edge a->b faces the sensor when the sensor
                // sees it turn clockwise (cross(a, b) < 0). Back faces are always hidden
                // behind front faces of the same convex outline.
                let ab = cross(a, b);
                if ab < 0.0 {
                    let e = b - a;
                    let mut span = ang_a - ang_b;
                    if span < 0.0 {
                        span += TAU;
                    }
                    let (first, last) = beam_span(ang_b, span);
                    let ae = cross(a, e);
                    for i in first..=last {
                        let j = i.rem_euclid(ni) as usize;
                        if j < lo || j >= hi {
                            continue;
                        }
                        let d = self.dirs[j];
                        let denom = cross(d, e);
                        if denom == 0.0 {
                            continue;
                        }
                        let t = ae / denom;
                        let u = cross(a, d) / denom;
                        if t > 0.0 && (0.0..=1.0).contains(&u) && t < ranges[j] {
                            ranges[j] = t;
                        }
                    }
                }
                a = b;
                ang_a = ang_b;
            }
        }

        for &(centre, radius) in &world.discs {
            let p = to_robot(centre);
            let dist = p.length();
            if dist - radius >= max {
                continue;
            }
            if dist <= radius {
                // Sensor inside the disc: every beam starts in it.
                ranges[lo..hi].iter_mut().for_each(|r| *r = 0.0);
                continue;
            }
            let half = (radius / dist).asin();
            let centre_angle = fast_angle(p.y, p.x);
            let mut a0 = centre_angle - half;
            if a0 < 0.0 {
                a0 += TAU;
            }
            let (first, last) = beam_span(a0, 2.0 * half);
            for i in first..=last {
                let j = i.rem_euclid(ni) as usize;
                if j < lo || j >= hi {
                    continue;
                }
                let d = self.dirs[j];
                let along = d.dot(p);
                // Distance of the centre from the beam line, from the cross product: the
                // textbook |p|^2 - along^2 cancels in f32 at a few metres.
                let perp = cross(d, p);
                let gap = (radius - perp.abs()) * (radius + perp.abs());
                if along > 0.0 && gap >= 0.0 {
                    let t = along - gap.sqrt();
                    if t > 0.0 && t < ranges[j] {
                        ranges[j] = t;
                    }
                }
            }
        }

        let min = self.config.range_min;
        for r in ranges[lo..hi].iter_mut() {
            *r = r.clamp(min, max);
        }
    }

    /// The scan from the lidar of a robot at `pose`: from its mount (`[lidar] mount`), its
    /// beams in its own frame, with the profile's mixed pixels, noise and dropouts drawn from
    /// `rng`, NaN outside its field of view (`fov_deg`).
    pub fn scan<R: Rng + ?Sized>(&self, world: &World, pose: &Pose, rng: &mut R, out: &mut Scan) {
        self.scan_along(world, &|_| *pose, rng, out);
    }

    /// As [`Self::scan`] for a robot that moves while the lidar turns (`[lidar] scan_time`):
    /// `path(τ)` is where the robot was τ seconds before the scan's last beam, and beam j
    /// is measured from there at τ = (beams − 1 − j) / beams · scan_time, in the lidar's
    /// frame then — the motion distortion a rotating scan has. The pose is held for each
    /// sixteenth of the turn (12.5 ms at 5 Hz). With `scan_time` 0, or a robot that did not move
    /// during the turn, this is [`Self::scan`] from `path(0)`.
    pub fn scan_along<R: Rng + ?Sized>(
        &self,
        world: &World,
        path: &dyn Fn(f32) -> Pose,
        rng: &mut R,
        out: &mut Scan,
    ) {
        let mount = self.config.is_mounted_off_centre().then(|| self.config.mount_pose());
        let at = |p: Pose| mount.map_or(p, |m| p.compose(&m));
        let noise = self.config.noise();
        let now = path(0.0);
        if noise.scan_time > 0.0 && path(noise.scan_time) != now {
            let n = self.dirs.len();
            out.ranges.clear();
            out.ranges.resize(n, self.config.range_max);
            for c in 0..MOVING_CHUNKS {
                let (lo, hi) = (c * n / MOVING_CHUNKS, (c + 1) * n / MOVING_CHUNKS);
                if lo == hi {
                    continue;
                }
                let mid = (lo + hi - 1) / 2;
                let tau = (n - 1 - mid) as f32 / n as f32 * noise.scan_time;
                self.scan_window(world, &at(path(tau)), lo, hi, &mut out.ranges);
            }
        } else {
            self.scan_exact(world, &at(now), out);
        }
        if noise.mixed_pixels > 0.0 {
            self.add_mixed_pixels(noise.mixed_pixels, rng, out);
        }
        self.add_noise(rng, out);
        if self.config.fov_deg < 360.0 {
            let half = 0.5 * self.config.fov_deg.to_radians() + 1e-6;
            for (j, r) in out.ranges.iter_mut().enumerate() {
                let a = crate::geometry::wrap_angle(j as f32 * self.increment);
                if a.abs() > half {
                    *r = f32::NAN;
                }
            }
        }
    }

    /// Mixed pixels: at each depth edge (neighbouring beams more than [`MIXED_PIXEL_EDGE`]
    /// apart, both with a return), with probability `p` one of the two beams reads a range
    /// drawn uniformly between the two surfaces — the spot straddled the edge and the
    /// sensor averaged them (the "veil" points laser_filters' shadow filter removes, and
    /// the edge of an obstacle read too far).
    fn add_mixed_pixels<R: Rng + ?Sized>(&self, p: f32, rng: &mut R, out: &mut Scan) {
        let r = &mut out.ranges;
        let n = r.len();
        if n < 2 {
            return;
        }
        let max = self.config.range_max;
        let first = r[0];
        // `a`: beam j's reading before this pass changed it.
        let mut a = first;
        for j in 0..n {
            let k = (j + 1) % n;
            let b = if k == 0 { first } else { r[k] };
            if a < max && b < max && (a - b).abs() > MIXED_PIXEL_EDGE && rng.random::<f32>() < p {
                let u: f32 = rng.random();
                let mixed = a.min(b) + u * (a - b).abs();
                if rng.random::<bool>() {
                    r[j] = mixed;
                } else {
                    r[k] = mixed;
                }
            }
            a = b;
        }
    }

    fn add_noise<R: Rng + ?Sized>(&self, rng: &mut R, out: &mut Scan) {
        let noise = self.config.noise();
        let dropout = noise.dropout;
        if !noise.is_noisy() && dropout <= 0.0 {
            return;
        }
        let (min, max) = (self.config.range_min, self.config.range_max);
        let invalid = noise.invalid.value(max);
        let noisy = noise.is_noisy();
        for r in out.ranges.iter_mut() {
            if dropout > 0.0 && rng.random::<f32>() < dropout {
                *r = invalid;
            } else if noisy && *r < max {
                // sigma * N(0, 1) is what Normal::new(0, sigma) draws, bit for bit.
                let z: f32 = rand_distr::StandardNormal.sample(rng);
                *r = (*r + noise.sigma_at(*r) * z).clamp(min, max);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::Obstacle;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// A closed rectangular room [-hx, hx] x [-hy, hy] with 0.1 m thick walls.
    fn room(hx: f32, hy: f32) -> Vec<Obstacle> {
        crate::clutter::walls(Vec2::new(hx, hy))
    }

    #[test]
    fn ranges_in_a_rectangular_room() {
        let lidar = Lidar::new(&LidarConfig::default());
        let world = World::new(room(2.0, 1.0)).unwrap();
        let mut scan = Scan::default();
        // At (0.5, 0.2) facing +x: front wall 1.5 away, left 0.8, back 2.5, right 1.2.
        lidar.scan_exact(&world, &Pose::new(0.5, 0.2, 0.0), &mut scan);
        assert_eq!(scan.ranges.len(), 500);
        let close = |a: f32, b: f32| (a - b).abs() < 1e-4;
        assert!(close(scan.ranges[0], 1.5), "{}", scan.ranges[0]);
        assert!(close(scan.ranges[125], 0.8), "{}", scan.ranges[125]);
        assert!(close(scan.ranges[250], 2.5), "{}", scan.ranges[250]);
        assert!(close(scan.ranges[375], 1.2), "{}", scan.ranges[375]);
        // Every beam against the analytic distance to the rectangle from inside.
        for (j, &r) in scan.ranges.iter().enumerate() {
            let a = j as f32 * TAU / 500.0;
            let (dx, dy) = (a.cos(), a.sin());
            let tx = if dx > 1e-9 {
                (2.0 - 0.5) / dx
            } else if dx < -1e-9 {
                (-2.0 - 0.5) / dx
            } else {
                f32::INFINITY
            };
            let ty = if dy > 1e-9 {
                (1.0 - 0.2) / dy
            } else if dy < -1e-9 {
                (-1.0 - 0.2) / dy
            } else {
                f32::INFINITY
            };
            assert!((r - tx.min(ty)).abs() < 1e-3, "beam {j}: {r} vs {}", tx.min(ty));
        }
        // Turned to face +y, beam 0 now reads the left wall: the scan is in the robot frame.
        lidar.scan_exact(&world, &Pose::new(0.5, 0.2, std::f32::consts::FRAC_PI_2), &mut scan);
        assert!(close(scan.ranges[0], 0.8) && close(scan.ranges[125], 2.5));
    }

    #[test]
    fn disc_at_a_known_distance() {
        let lidar = Lidar::new(&LidarConfig::default());
        // Disc of radius 0.1 at 1 m, 36 degrees to the left (beam 50 of 500).
        let a = 50.0 * TAU / 500.0;
        let world = World::new(vec![Obstacle::disc(Vec2::new(a.cos(), a.sin()), 0.1)]).unwrap();
        let mut scan = Scan::default();
        lidar.scan_exact(&world, &Pose::default(), &mut scan);
        assert!((scan.ranges[50] - 0.9).abs() < 1e-5, "{}", scan.ranges[50]);
        // Half-angle asin(0.1) = 5.74 degrees = 7.97 beams: beams 43..=57 hit, others miss.
        for j in 0..500 {
            let hit = scan.ranges[j] < 8.0;
            assert_eq!(hit, (43..=57).contains(&j), "beam {j}: {}", scan.ranges[j]);
        }
        // Range limits: nothing reads beyond range_max or below range_min.
        let far = World::new(vec![Obstacle::disc(Vec2::new(9.0, 0.0), 0.5)]).unwrap();
        lidar.scan_exact(&far, &Pose::default(), &mut scan);
        assert!(scan.ranges.iter().all(|&r| r == 8.0));
    }

    #[test]
    fn sweep_equals_ray_casting() {
        let lidar = Lidar::new(&LidarConfig::default());
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut scan = Scan::default();
        let (mut beams, mut grazing) = (0usize, 0usize);
        for _ in 0..30 {
            let mut obstacles = room(3.0, 2.5);
            for _ in 0..25 {
                let c = Vec2::new(rng.random_range(-3.0..3.0), rng.random_range(-2.5..2.5));
                match rng.random_range(0..3) {
                    0 => obstacles.push(Obstacle::rect(
                        c,
                        Vec2::new(rng.random_range(0.01..0.4), rng.random_range(0.01..0.4)),
                        rng.random_range(-3.2..3.2),
                    )),
                    1 => obstacles.push(Obstacle::disc(c, rng.random_range(0.01..0.2))),
                    _ => {
                        let k = rng.random_range(3..7);
                        let r = rng.random_range(0.05..0.3);
                        let vertices = (0..k)
                            .map(|i| {
                                let a = i as f32 * TAU / k as f32;
                                [c.x + r * a.cos(), c.y + r * a.sin()]
                            })
                            .collect();
                        obstacles.push(Obstacle::Polygon { vertices });
                    }
                }
            }
            let world = World::new(obstacles).unwrap();
            for _ in 0..10 {
                let pose = Pose::new(
                    rng.random_range(-2.9..2.9),
                    rng.random_range(-2.4..2.4),
                    rng.random_range(-3.2..3.2),
                );
                if world.obstacles().iter().any(|o| inside(o, pose.position())) {
                    continue;
                }
                lidar.scan_exact(&world, &pose, &mut scan);
                for j in 0..500 {
                    let cast = |da: f32| {
                        let a = pose.theta + j as f32 * lidar.angle_increment() + da;
                        world
                            .cast_ray_reference(pose.position(), Vec2::new(a.cos(), a.sin()), 8.0)
                            .unwrap_or(8.0)
                            .clamp(0.05, 8.0)
                    };
                    beams += 1;
                    let diff = (scan.ranges[j] - cast(0.0)).abs();
                    if diff > 1e-3 {
                        // A beam that grazes a corner or a disc's edge is decided by f32
                        // rounding (in parry2d as much as here): accept it when a beam
                        // 2e-5 rad to either side agrees with the sweep.
                        let agrees =
                            [-2e-5, 2e-5].iter().any(|&da| (scan.ranges[j] - cast(da)).abs() <= 1e-3);
                        assert!(
                            agrees,
                            "pose {pose:?} beam {j}: sweep {} parry {}",
                            scan.ranges[j],
                            cast(0.0)
                        );
                        grazing += 1;
                    }
                }
            }
        }
        assert!(beams > 100_000);
        assert!(grazing * 10_000 < beams, "{grazing} grazing beams of {beams}");
    }

    fn inside(o: &Obstacle, p: Vec2) -> bool {
        match o {
            Obstacle::Disc { center, radius } => Vec2::from(*center).distance(p) <= *radius,
            _ => {
                let v = o.outline().unwrap();
                (0..v.len()).all(|i| cross(v[(i + 1) % v.len()] - v[i], p - v[i]) >= 0.0)
            }
        }
    }

    #[test]
    fn noise_and_dropout_are_seeded() {
        let cfg = LidarConfig { noise_sigma: 0.02, dropout: 0.1, ..LidarConfig::default() };
        let lidar = Lidar::new(&cfg);
        let world = World::new(room(2.0, 1.0)).unwrap();
        let pose = Pose::new(0.1, 0.1, 0.3);
        let (mut a, mut b, mut exact) = (Scan::default(), Scan::default(), Scan::default());
        lidar.scan(&world, &pose, &mut ChaCha8Rng::seed_from_u64(1), &mut a);
        lidar.scan(&world, &pose, &mut ChaCha8Rng::seed_from_u64(1), &mut b);
        lidar.scan_exact(&world, &pose, &mut exact);
        assert_eq!(a, b);
        let dropped = a.ranges.iter().filter(|&&r| r == 8.0).count();
        assert!((20..=80).contains(&dropped), "dropped {dropped} of 500 at p = 0.1");
        let diffs: Vec<f32> =
            a.ranges.iter().zip(&exact.ranges).filter(|(r, _)| **r < 8.0).map(|(r, e)| r - e).collect();
        let sd = (diffs.iter().map(|d| d * d).sum::<f32>() / diffs.len() as f32).sqrt();
        assert!((0.015..0.025).contains(&sd), "noise sd {sd}");
    }

    /// The scan of a robot that moved while its lidar turned, and
    /// [`crate::laserscan::recentre`] with [`crate::laserscan::Deskew`] undoing it.
    fn moving_scan(v: f32, w: f32) -> (Scan, Scan, Vec<f32>) {
        let cfg = LidarConfig { scan_time: 0.2, ..LidarConfig::default() };
        let lidar = Lidar::new(&cfg);
        let world = World::new(room(1.0, 1.5)).unwrap();
        let now = Pose::new(0.4, -0.2, 0.3);
        let origin = Pose::default();
        // Where the robot was tau seconds ago, on its arc.
        let path = |tau: f32| now.compose(&crate::robot::arc(&origin, w, v, -tau));
        let (mut moving, mut still) = (Scan::default(), Scan::default());
        lidar.scan_along(&world, &path, &mut ChaCha8Rng::seed_from_u64(1), &mut moving);
        lidar.scan_exact(&world, &now, &mut still);
        let scan = crate::laserscan::LaserScan {
            angle_min: 0.0,
            angle_max: 0.0,
            angle_increment: lidar.angle_increment(),
            range_min: cfg.range_min,
            range_max: cfg.range_max,
            ranges: &moving.ranges,
        };
        let deskew = crate::laserscan::Deskew::of(v, w, 0.2 / 500.0, 500).unwrap();
        let body = crate::robot::Footprint::rectangle(Vec2::new(0.175, 0.175));
        let fixed = crate::laserscan::recentre(&scan, Pose::default(), &body, 500, deskew);
        (moving, still, fixed)
    }

    #[test]
    fn a_rotating_scan_is_distorted_by_the_motion_and_the_twist_undoes_it() {
        // Driving at 0.3 m/s towards the wall ahead: beam 0, the oldest, was measured 0.19 s
        // ago and reads about 6 cm long; the newest beam (499, just right of ahead) reads
        // where the robot is.
        let (moving, still, fixed) = moving_scan(0.3, 0.0);
        let long = moving.ranges[0] - still.ranges[0];
        assert!((0.05..0.065).contains(&long), "beam 0 reads {long} long");
        assert!((moving.ranges[499] - still.ranges[499]).abs() < 0.005);
        // Corrected with the twist: beam 0 within the 12.5 ms the simulator holds each pose
        // for; the rest within re-binning's error (each reading moved to between two beams
        // is binned to the nearer, off by up to half a beam: 1 % of the range at 45° to a wall).
        assert!(
            (fixed[0] - still.ranges[0]).abs() < 0.004,
            "beam 0 deskewed: {} vs {}",
            fixed[0],
            still.ranges[0]
        );
        // The relative error of the q-quantile beam.
        let off = |a: &[f32], still: &[f32], q: f32| {
            let mut d: Vec<f32> =
                a.iter().zip(still).filter(|(r, _)| r.is_finite()).map(|(r, e)| (r - e).abs() / e).collect();
            d.sort_by(f32::total_cmp);
            d[((d.len() - 1) as f32 * q) as usize]
        };
        let (before, after) = (off(&moving.ranges, &still.ranges, 0.9), off(&fixed, &still.ranges, 0.9));
        assert!(before > 0.02 && after < 0.006, "p90 relative error: distorted {before}, deskewed {after}");
        // Turning at 1 rad/s: the oldest beams are 11 degrees off, the corrected ones not.
        let (moving, still, fixed) = moving_scan(0.1, 1.0);
        let (before, after) = (off(&moving.ranges, &still.ranges, 0.9), off(&fixed, &still.ranges, 0.9));
        assert!(before > 0.05 && after < 0.01, "p90 relative error: distorted {before}, deskewed {after}");
        // A robot at rest: one scan, as the instantaneous lidar takes it.
        let lidar = Lidar::new(&LidarConfig { scan_time: 0.2, ..LidarConfig::default() });
        let world = World::new(room(1.0, 1.5)).unwrap();
        let (mut a, mut b) = (Scan::default(), Scan::default());
        let p = Pose::new(0.1, 0.0, 0.0);
        lidar.scan_along(&world, &|_| p, &mut ChaCha8Rng::seed_from_u64(1), &mut a);
        lidar.scan_exact(&world, &p, &mut b);
        assert_eq!(a, b);
    }

    #[test]
    fn mixed_pixels_fall_between_the_surfaces_of_an_edge() {
        // A leg at 0.5 m in front of a wall 1.5 m ahead: two depth edges.
        let world = World::new(
            room(1.5, 1.5).into_iter().chain([Obstacle::disc(Vec2::new(0.5, 0.0), 0.03)]).collect(),
        )
        .unwrap();
        let pose = Pose::default();
        let clean = Lidar::new(&LidarConfig::default());
        let mut exact = Scan::default();
        clean.scan_exact(&world, &pose, &mut exact);
        let lidar = Lidar::new(&LidarConfig { mixed_pixels: 1.0, ..LidarConfig::default() });
        let (mut a, mut b) = (Scan::default(), Scan::default());
        lidar.scan(&world, &pose, &mut ChaCha8Rng::seed_from_u64(3), &mut a);
        lidar.scan(&world, &pose, &mut ChaCha8Rng::seed_from_u64(3), &mut b);
        assert_eq!(a, b, "seeded");
        let changed: Vec<usize> = (0..500).filter(|&j| a.ranges[j] != exact.ranges[j]).collect();
        assert_eq!(changed.len(), 2, "one mixed pixel at each edge of the leg: {changed:?}");
        for &j in &changed {
            let (lo, hi) = (exact.ranges[j].min(exact.ranges[(j + 1) % 500]), 1.5);
            let lo = lo.min(exact.ranges[(j + 499) % 500]);
            assert!(a.ranges[j] > lo && a.ranges[j] < hi, "beam {j}: {} not in ({lo}, {hi})", a.ranges[j]);
        }
        // Off: the scan is exact.
        clean.scan(&world, &pose, &mut ChaCha8Rng::seed_from_u64(3), &mut b);
        assert_eq!(b, exact);
    }
}
