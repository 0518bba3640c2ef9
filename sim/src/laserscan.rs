//! A `sensor_msgs/LaserScan` from any lidar, into the simulator's beams: REP 117 readings,
//! any beam count, any start angle, either direction. One code path for every place a real
//! scan comes in (`escape serve`, a ROS 2 node).

use std::f32::consts::TAU;

/// Most beams a scan may carry.
pub const MAX_BEAMS: usize = 100_000;
/// Largest start angle accepted, radians: any real one is within a few turns; beyond, f32
/// loses the fraction of a turn that sets the beam.
pub const MAX_ANGLE: f32 = 100.0;

/// The fields of a LaserScan that place its readings (the times are unused).
#[derive(Debug, Clone, Copy)]
pub struct LaserScan<'a> {
    pub angle_min: f32,
    /// The last reading's angle (`angle_min + (n - 1) · angle_increment`; drivers that write
    /// `n · angle_increment` are accepted too). 0 reads as unset (proto3's default); any
    /// other value that contradicts the increment makes the scan blind ([`Reading::blind`]).
    pub angle_max: f32,
    pub angle_increment: f32,
    pub range_min: f32,
    pub range_max: f32,
    pub ranges: &'a [f32],
}

/// What was wrong with a scan: the field (`scan.<field>`) and why.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanError {
    pub field: &'static str,
    pub why: String,
}

impl std::fmt::Display for ScanError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.field, self.why)
    }
}

impl std::error::Error for ScanError {}

fn bad(field: &'static str, why: impl Into<String>) -> ScanError {
    ScanError { field, why: why.into() }
}

/// A scan read into the simulator's beams, twice: as the network saw scans in training, and
/// conservatively for the action mask, with how much of it was usable.
#[derive(Debug, Clone, PartialEq)]
pub struct Reading {
    /// `beams` values in [0, 1] (range / range_max) as the policy was trained on them: a
    /// beam with no usable reading reads as no return, like a dropout in training.
    pub network: Vec<f32>,
    /// `beams` ranges in metres for the action mask, conservative: a beam with no usable
    /// reading takes the nearest reading on either side within a few beams (the smaller),
    /// and reads `unknown` where there is none (outside the field of view, a long run of
    /// NaN): the caller's bound on what it may assume unseen space holds. The mask never
    /// takes "unknown" for free space.
    pub mask: Vec<f32>,
    /// Readings in the scan.
    pub readings: usize,
    /// Readings that carry information (REP 117): finite within the scan's own
    /// [range_min, range_max], +Inf (no return) and -Inf (too close). NaN and finite
    /// values outside the range are invalid.
    pub valid: usize,
    /// Set when `angle_max` contradicts `angle_min + (n - 1) · angle_increment`.
    pub angle_max_error: Option<String>,
}

/// When a scan is too broken to drive on (`escape serve`'s and the ROS 2 node's blind rule).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BlindRule {
    /// Fewest valid readings, as a fraction of the scan's readings.
    pub min_valid_fraction: f32,
    /// Fewest readings a scan may have.
    pub min_readings: usize,
}

impl Default for BlindRule {
    /// Half the readings valid, at least 180 readings (2 degrees apart over a turn: a
    /// 360- or 720-beam lidar passes, a single range finder does not).
    fn default() -> Self {
        Self { min_valid_fraction: 0.5, min_readings: 180 }
    }
}

impl Reading {
    /// Why this scan must not be driven on, if it must not: too few readings, too few valid
    /// ones, or an angle_max that contradicts the increment.
    pub fn blind(&self, rule: &BlindRule) -> Option<String> {
        if self.readings < rule.min_readings {
            return Some(format!(
                "{} readings in the scan, at least {} needed to see the robot's surroundings",
                self.readings, rule.min_readings
            ));
        }
        let fraction = self.valid as f32 / self.readings.max(1) as f32;
        if fraction.is_nan() || fraction < rule.min_valid_fraction {
            return Some(format!(
                "{} of {} readings valid ({:.0}%; NaN or outside [range_min, range_max] are invalid, REP 117), at least {:.0}% needed",
                self.valid,
                self.readings,
                100.0 * fraction,
                100.0 * rule.min_valid_fraction
            ));
        }
        self.angle_max_error.clone()
    }
}

/// The scan in `beams` beams of the simulator's lidar (beam 0 ahead, counter-clockwise),
/// divided by `range_max` (the simulator's, metres), as the network sees it: see [`read`].
pub fn resample(scan: &LaserScan<'_>, beams: usize, range_max: f32) -> Result<Vec<f32>, ScanError> {
    read(scan, beams, range_max, 0.0).map(|r| r.network)
}

/// The scan in `beams` beams of the simulator's lidar (beam 0 ahead, counter-clockwise),
/// following REP 117: +Inf = no return (free to range_max), -Inf = too close (0), NaN and
/// readings outside the scan's own [range_min, range_max] carry no information. Each
/// reading goes to the beam nearest its angle, keeping the nearest return; beams between
/// coarser readings take the nearest reading within one source step (for the network) or
/// the smaller of the two nearest (for the mask); what is left has no reading: no return
/// for the network, `unknown` metres for the mask ([`Reading`]; `escape serve` uses the
/// robot's circumscribed radius plus the mask margin, so that a robot may turn in place and
/// drive forward but never sweep into a sector it cannot see). Every output is finite; an
/// error names the field that makes the scan unusable at all.
pub fn read(scan: &LaserScan<'_>, beams: usize, range_max: f32, unknown: f32) -> Result<Reading, ScanError> {
    let unknown = if unknown.is_finite() { unknown.clamp(0.0, range_max.max(0.0)) } else { 0.0 };
    let n = scan.ranges.len();
    if n == 0 {
        return Err(bad("scan.ranges", "empty"));
    }
    if n > MAX_BEAMS {
        return Err(bad("scan.ranges", format!("{n} beams, at most {MAX_BEAMS}")));
    }
    if !(scan.angle_min.is_finite() && scan.angle_min.abs() <= MAX_ANGLE) {
        return Err(bad(
            "scan.angle_min",
            format!("{} must be finite and within +-{MAX_ANGLE} rad", scan.angle_min),
        ));
    }
    let inc = scan.angle_increment;
    if !(inc.is_finite() && inc != 0.0) || (n as f32 * inc.abs()) > TAU * 1.01 {
        return Err(bad(
            "scan.angle_increment",
            format!("{inc} must be finite, non-zero, and the scan at most one turn"),
        ));
    }
    if !(scan.range_min.is_finite() && scan.range_min >= 0.0) {
        return Err(bad("scan.range_min", format!("{} must be finite and >= 0", scan.range_min)));
    }
    if !(scan.range_max.is_finite() && scan.range_max > scan.range_min) {
        return Err(bad("scan.range_max", format!("{} must be finite and above range_min", scan.range_max)));
    }
    if beams == 0 || !(range_max.is_finite() && range_max > 0.0) {
        return Err(bad("lidar", format!("{beams} beams to {range_max} m: not a lidar")));
    }
    let angle_max_error = angle_max_error(scan);
    let max = range_max;
    let step = TAU / beams as f32;
    let mut bins = vec![f32::NAN; beams];
    let mut valid = 0usize;
    for (j, &r) in scan.ranges.iter().enumerate() {
        let d = if r == f32::INFINITY {
            max
        } else if r == f32::NEG_INFINITY {
            0.0
        } else if r.is_nan() || r < scan.range_min || r > scan.range_max {
            continue;
        } else {
            r.min(max)
        };
        valid += 1;
        let a = (scan.angle_min + j as f32 * inc).rem_euclid(TAU);
        let k = ((a / step).round() as usize) % beams;
        bins[k] = if bins[k].is_nan() { d } else { bins[k].min(d) };
    }
    let reach = ((inc.abs() / step).ceil() as usize).max(1);
    // The mask bridges a gap of a few beams (a dropout) with the nearer side's reading.
    let bridge = reach.max(beams / 100).max(1);
    let nearest = |k: usize, within: usize| -> (Option<f32>, Option<f32>) {
        let (mut left, mut right) = (None, None);
        for off in 1..=within.min(beams) {
            if left.is_none() && !bins[(k + off) % beams].is_nan() {
                left = Some(bins[(k + off) % beams]);
            }
            if right.is_none() && !bins[(k + beams - off % beams) % beams].is_nan() {
                right = Some(bins[(k + beams - off % beams) % beams]);
            }
            if left.is_some() && right.is_some() {
                break;
            }
        }
        (left, right)
    };
    let mut network = Vec::with_capacity(beams);
    let mut mask = Vec::with_capacity(beams);
    for k in 0..beams {
        if !bins[k].is_nan() {
            network.push(bins[k] / max);
            mask.push(bins[k]);
            continue;
        }
        // The network: the nearest reading within one source step, else no return.
        let mut near = None;
        'search: for off in 1..=reach {
            for kk in [(k + off) % beams, (k + beams - off % beams) % beams] {
                if !bins[kk].is_nan() {
                    near = Some(bins[kk]);
                    break 'search;
                }
            }
        }
        network.push(near.unwrap_or(max) / max);
        // The mask: the smaller of the nearest readings on both sides within the bridge,
        // else the caller's bound for unseen space.
        mask.push(match nearest(k, bridge) {
            (Some(a), Some(b)) => a.min(b),
            _ => unknown,
        });
    }
    Ok(Reading { network, mask, readings: n, valid, angle_max_error })
}

/// How the robot moved while a rotating lidar took its scan: odometry's twist and the time
/// between two readings (`sensor_msgs/LaserScan.time_increment`, seconds; reading j is taken
/// `j · time_increment` after the first). [`recentre`] moves each reading to where the
/// robot is at the scan's last reading, assuming the twist held for the scan (as
/// laser_geometry does with a fixed frame): the scan's motion distortion corrected.
///
/// While the robot turns against the lidar's sense of rotation, the turn covers less than a
/// full circle: a wedge as wide as the robot's rotation during the scan (|w|·scan time) next
/// to the first reading is seen by no reading ([`unseen_wedge`]); [`read_recentred`] reads
/// it as unseen space, never bridged with its neighbours (docs/SENSORS.md says what that
/// leaves open).
///
/// A base that ramps ([`Ramp`]) was, while it had not reached the command in force, further
/// from it a moment earlier: with one, the twist is followed back along that ramp (at the
/// base's limits) instead of held.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Deskew {
    /// Linear velocity, m/s.
    pub v: f32,
    /// Angular velocity, rad/s.
    pub w: f32,
    pub time_increment: f32,
    pub ramp: Option<Ramp>,
}

/// The command a base was ramping towards during a scan, its limits and its top speeds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ramp {
    pub toward: crate::actions::Action,
    pub limits: crate::base::Limits,
    pub max: crate::actions::Action,
}

/// One axis a step `h` back in time: where it was before moving towards `target` at its
/// rates (held once it has reached it), within `[-max, max]`.
fn back(x: f32, target: f32, accel: f32, decel: f32, max: f32, h: f32) -> f32 {
    if x == target || !accel.is_finite() || !decel.is_finite() {
        return x;
    }
    let speeding_up = x * target >= 0.0 && target.abs() > x.abs();
    let rate = if speeding_up { accel } else { decel };
    (x - (target - x).signum() * rate * h).clamp(-max, max)
}

impl Ramp {
    /// A base of `robot`'s limits and top speeds, ramping towards `toward`.
    pub fn of(robot: &crate::config::RobotConfig, toward: crate::actions::Action) -> Self {
        Self {
            toward,
            limits: crate::base::Limits::from_config(robot),
            max: crate::actions::Action { v: robot.v_max, w: robot.w_max },
        }
    }
}

impl Deskew {
    /// Where the robot was τ = k·`h` seconds before the scan's end, in its frame then, for
    /// k in 0..=`steps`: along the held twist, or back along its ramp.
    fn trail(&self, h: f32, steps: usize) -> Vec<crate::geometry::Pose> {
        let mut pose = crate::geometry::Pose::default();
        let mut out = Vec::with_capacity(steps + 1);
        out.push(pose);
        let (mut v, mut w) = (self.v, self.w);
        for _ in 0..steps {
            let (pv, pw) = match self.ramp {
                Some(r) => (
                    back(v, r.toward.v, r.limits.accel_v, r.limits.decel_v, r.max.v, h),
                    back(w, r.toward.w, r.limits.accel_w, r.limits.decel_w, r.max.w, h),
                ),
                None => (v, w),
            };
            // The step's mean velocity, driven backwards.
            pose = crate::robot::arc(&pose, 0.5 * (w + pw), 0.5 * (v + pv), -h);
            out.push(pose);
            (v, w) = (pv, pw);
        }
        out
    }

    /// The same, followed back along `ramp`.
    pub fn ramping(self, ramp: Ramp) -> Self {
        Self { ramp: Some(ramp), ..self }
    }

    /// Longest a scan may take for its readings to be moved, seconds: a real lidar turns at
    /// 5 Hz or faster; beyond, the twist is not the motion of the scan.
    pub const MAX_SCAN_TIME: f32 = 1.0;

    /// The correction for a scan of `readings` readings, if it changes anything: the robot
    /// moves and the lidar reports its time increment. A time increment that is not finite,
    /// negative, or makes the scan longer than [`Self::MAX_SCAN_TIME`] is an error naming
    /// `scan.time_increment`.
    pub fn of(v: f32, w: f32, time_increment: f32, readings: usize) -> Result<Option<Self>, ScanError> {
        let total = time_increment * readings as f32;
        if !(time_increment.is_finite() && time_increment >= 0.0 && total <= Self::MAX_SCAN_TIME) {
            return Err(bad(
                "scan.time_increment",
                format!(
                    "{time_increment} s x {readings} readings = {total} s: must be finite, >= 0 and the scan at most {} s",
                    Self::MAX_SCAN_TIME
                ),
            ));
        }
        let moving = v.is_finite() && w.is_finite() && (v != 0.0 || w != 0.0);
        Ok((moving && time_increment > 0.0 && readings > 1).then_some(Self {
            v,
            w,
            time_increment,
            ramp: None,
        }))
    }
}

/// A moving robot's trail back through a scan of `n` readings: where it was at each
/// reading, in its frame at the last one, in 32 steps.
struct Trail {
    poses: Vec<crate::geometry::Pose>,
    /// Seconds per step of the trail, and between two readings.
    h: f32,
    time_increment: f32,
}

impl Trail {
    const STEPS: usize = 32;

    fn of(motion: Option<Deskew>, n: usize) -> Option<Self> {
        let m = motion?;
        let h = n.saturating_sub(1) as f32 * m.time_increment / Self::STEPS as f32;
        (h > 0.0).then(|| Self { poses: m.trail(h, Self::STEPS), h, time_increment: m.time_increment })
    }

    /// Where the robot was at reading `j` of `n`.
    fn at(&self, j: usize, n: usize) -> crate::geometry::Pose {
        let x = (n - 1 - j) as f32 * self.time_increment / self.h;
        let i = (x.floor() as usize).min(Self::STEPS - 1);
        let (a, b) = (self.poses[i], self.poses[i + 1]);
        a.lerp(&b, x - i as f32)
    }

    /// The robot's heading at the first reading, relative to now.
    fn turn(&self) -> f32 {
        self.poses[Self::STEPS].theta
    }
}

/// A scan of a lidar mounted at `mount` on the robot (its pose from the rotation centre), as
/// a lidar at the rotation centre would read it: `beams` ranges over a turn from angle 0
/// (counter-clockwise), each the nearest point of the scan in that direction from the
/// centre. Readings inside the footprint (`body`; the robot's own posts
/// and covers, as laser_filters' box filter drops them) are dropped; a beam where only
/// no-return readings fall reads +inf; one where nothing falls NaN. Feed the result to
/// [`read`] as a scan from angle 0 with range_min 0: it bridges the gaps as it does a real
/// scan's, and the network and the mask see the centred scan they were made for. (What the
/// lidar could not see from its mount — behind a leg, say — reads as the nearest point it
/// did see in that direction.) With `motion`, each reading is first moved to where the
/// robot is at the last reading ([`Deskew`]); the body test is made where the robot was
/// when the reading was taken.
pub fn recentre(
    scan: &LaserScan<'_>,
    mount: crate::geometry::Pose,
    body: &crate::robot::Footprint,
    beams: usize,
    motion: Option<Deskew>,
) -> Vec<f32> {
    recentre_on(scan, mount, body, beams, Trail::of(motion, scan.ranges.len()).as_ref())
}

fn recentre_on(
    scan: &LaserScan<'_>,
    mount: crate::geometry::Pose,
    body: &crate::robot::Footprint,
    beams: usize,
    trail: Option<&Trail>,
) -> Vec<f32> {
    let mut out = vec![f32::NAN; beams.max(1)];
    let step = TAU / beams.max(1) as f32;
    let bin = |p: glam::Vec2| ((p.y.atan2(p.x).rem_euclid(TAU) / step).round() as usize) % beams.max(1);
    let far = scan.range_max.max(0.0);
    let n = scan.ranges.len();
    // Where the robot was at reading j, in its frame at the last reading.
    let then = |j: usize| trail.map_or(crate::geometry::Pose::default(), |t| t.at(j, n));
    for (j, &r) in scan.ranges.iter().enumerate() {
        let a = scan.angle_min + j as f32 * scan.angle_increment;
        let dir = glam::Vec2::new(a.cos(), a.sin());
        if r == f32::INFINITY {
            let k = bin(then(j).transform_point(mount.transform_point(dir * far)));
            if out[k].is_nan() {
                out[k] = f32::INFINITY;
            }
            continue;
        }
        let d = if r == f32::NEG_INFINITY {
            scan.range_min
        } else if r.is_nan() || r < scan.range_min || r > scan.range_max {
            continue;
        } else {
            r
        };
        let q = mount.transform_point(dir * d);
        if body.contains(q, 0.0) {
            continue;
        }
        let p = if trail.is_some() { then(j).transform_point(q) } else { q };
        let k = bin(p);
        let l = p.length();
        if out[k].is_nan() || out[k] == f32::INFINITY || l < out[k] {
            out[k] = l;
        }
    }
    out
}

/// The scan of a lidar at `mount`, moved by `motion`, as a centred lidar's in `beams` beams
/// ([`recentre`]), then read ([`read`]) with the mask's `unknown` bound in the wedge a
/// turning robot's scan missed ([`unseen_wedge`]). The counts of readings are the
/// re-binned scan's; the caller keeps the scan's own where it reports them.
pub fn read_recentred(
    scan: &LaserScan<'_>,
    mount: crate::geometry::Pose,
    body: &crate::robot::Footprint,
    beams: usize,
    motion: Option<Deskew>,
    range_max: f32,
    unknown: f32,
) -> Result<Reading, ScanError> {
    let trail = Trail::of(motion, scan.ranges.len());
    let centred = recentre_on(scan, mount, body, beams, trail.as_ref());
    let c = LaserScan {
        angle_min: 0.0,
        angle_max: 0.0,
        angle_increment: TAU / beams.max(1) as f32,
        range_min: 0.0,
        range_max: 2.0 * range_max.max(scan.range_max),
        ranges: &centred,
    };
    let mut r = read(&c, beams, range_max, unknown)?;
    for k in wedge_on(scan, mount, beams, trail.as_ref()) {
        r.mask[k] = r.mask[k].min(unknown);
    }
    Ok(r)
}

/// The beams (of `beams` over a turn, from angle 0) that no reading of a moving robot's scan
/// looked along: while the robot turns against the lidar's rotation, the scan covers less
/// than a turn, and after [`recentre`] moves its readings, a wedge as wide as the robot's
/// turn during the scan lies between the newest reading and the oldest, one bin wider on
/// each side. Empty for a robot that does not turn that way, and for a scan of less than
/// a turn (its unseen sector is read as such anyway). The mask must read these as unseen,
/// never bridge them with their neighbours: a chair leg may stand in the wedge.
pub fn unseen_wedge(
    scan: &LaserScan<'_>,
    mount: crate::geometry::Pose,
    beams: usize,
    motion: Option<Deskew>,
) -> Vec<usize> {
    wedge_on(scan, mount, beams, Trail::of(motion, scan.ranges.len()).as_ref())
}

fn wedge_on(
    scan: &LaserScan<'_>,
    mount: crate::geometry::Pose,
    beams: usize,
    trail: Option<&Trail>,
) -> Vec<usize> {
    let n = scan.ranges.len();
    let inc = scan.angle_increment;
    let Some(trail) = trail else { return Vec::new() };
    if n < 2 || beams == 0 || !inc.is_finite() || (n as f32 * inc.abs()) < TAU - 1.5 * inc.abs() {
        return Vec::new();
    }
    let turn = trail.turn();
    let s = inc.signum();
    // What the readings cover, from the first to the newest, in the scan's direction.
    let covered = (n - 1) as f32 * inc.abs() - s * turn;
    let missing = TAU - covered - inc.abs();
    let step = TAU / beams as f32;
    if missing <= 0.25 * step {
        return Vec::new();
    }
    let newest = scan.angle_min + (n - 1) as f32 * inc + mount.theta;
    let mut out = Vec::new();
    for k in 0..beams {
        // How far past the newest reading, in the scan's direction, bin k lies.
        let past = (s * (k as f32 * step - newest)).rem_euclid(TAU);
        if past < missing + inc.abs() + step || past > TAU - step {
            out.push(k);
        }
    }
    out
}

/// Why `angle_max` contradicts the scan's other fields, if it does (0 = unset).
fn angle_max_error(scan: &LaserScan<'_>) -> Option<String> {
    let n = scan.ranges.len();
    if scan.angle_max == 0.0 || n < 2 {
        return None;
    }
    let inc = scan.angle_increment;
    let last = scan.angle_min + (n - 1) as f32 * inc;
    let tolerance = 1.5 * inc.abs() + 1e-3;
    if !scan.angle_max.is_finite() || (scan.angle_max - last).abs() > tolerance {
        return Some(format!(
            "angle_max {} contradicts angle_min {} + ({n} - 1) x angle_increment {inc} = {last}: the readings' angles are unknown",
            scan.angle_max, scan.angle_min
        ));
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scan(angle_min: f32, inc: f32, ranges: &[f32]) -> LaserScan<'_> {
        LaserScan {
            angle_min,
            angle_max: 0.0,
            angle_increment: inc,
            range_min: 0.05,
            range_max: 10.0,
            ranges,
        }
    }

    #[test]
    fn a_scan_of_the_simulators_own_beams_comes_back_unchanged() {
        let r: Vec<f32> = (0..500).map(|i| 0.5 + (i % 17) as f32 * 0.1).collect();
        let out = resample(&scan(0.0, TAU / 500.0, &r), 500, 10.0).unwrap();
        for (a, b) in out.iter().zip(&r) {
            assert!((a * 10.0 - b).abs() < 1e-5);
        }
    }

    #[test]
    fn clockwise_half_scans_rep117_values_and_bad_fields() {
        // A clockwise scan starting ahead: its second reading is to the right (beam 499).
        let out = resample(&scan(0.0, -TAU / 500.0, &[1.0, 2.0]), 500, 10.0).unwrap();
        assert_eq!((out[0], out[499]), (0.1, 0.2));
        // Behind the robot there is nothing: no return.
        assert_eq!(out[250], 1.0);
        let out = resample(&scan(0.0, TAU / 500.0, &[f32::NEG_INFINITY, f32::INFINITY, f32::NAN]), 500, 10.0)
            .unwrap();
        assert_eq!((out[0], out[1], out[2]), (0.0, 1.0, 1.0));
        assert!(out.iter().all(|x| x.is_finite() && (0.0..=1.0).contains(x)));
        assert_eq!(resample(&scan(0.0, 0.0, &[1.0]), 500, 10.0).unwrap_err().field, "scan.angle_increment");
        assert_eq!(resample(&scan(1e30, 0.01, &[1.0]), 500, 10.0).unwrap_err().field, "scan.angle_min");
        assert_eq!(resample(&scan(0.0, 0.01, &[]), 500, 10.0).unwrap_err().field, "scan.ranges");
    }

    /// REP 117 for the mask: an unknown beam is never free space; a dropout of a few beams
    /// takes its neighbours' smaller reading.
    #[test]
    fn the_mask_reads_unknown_beams_as_blocked_and_bridges_dropouts() {
        let mut r: Vec<f32> = vec![3.0; 500];
        r[10] = f32::NAN;
        r[11] = 2.0;
        r[9] = 4.0;
        for x in &mut r[100..200] {
            *x = f32::NAN;
        }
        let got = read(&scan(0.0, TAU / 500.0, &r), 500, 10.0, 0.0).unwrap();
        assert_eq!(got.readings, 500);
        assert_eq!(got.valid, 399);
        assert_eq!(got.mask[10], 2.0, "a one-beam dropout takes the smaller neighbour");
        assert_eq!(got.mask[150], 0.0, "a long run of NaN is unknown: blocked");
        assert_eq!(got.network[150], 1.0, "the network sees no return, as in training");
        assert!(got.blind(&BlindRule::default()).is_none());
        // A half scan: behind the robot the mask sees nothing, so nothing may drive there.
        let half: Vec<f32> = vec![3.0; 250];
        let got = read(&scan(0.0, TAU / 500.0, &half), 500, 10.0, 0.26).unwrap();
        assert_eq!(got.mask[375], 0.26, "unseen: only the caller's bound");
        assert_eq!(got.network[375], 1.0);
    }

    #[test]
    fn blind_scans_are_named() {
        let rule = BlindRule::default();
        let nan = vec![f32::NAN; 500];
        let why = read(&scan(0.0, TAU / 500.0, &nan), 500, 10.0, 0.0).unwrap().blind(&rule).unwrap();
        assert!(why.contains("0 of 500 readings valid"), "{why}");
        for v in [0.0, -1.0, 20.0] {
            let r = vec![v; 500];
            assert!(read(&scan(0.0, TAU / 500.0, &r), 500, 10.0, 0.0).unwrap().blind(&rule).is_some(), "{v}");
        }
        let one = read(&scan(0.0, 0.01, &[1.0]), 500, 10.0, 0.0).unwrap().blind(&rule).unwrap();
        assert!(one.contains("1 readings"), "{one}");
        // +Inf is no return and -Inf too close: both valid readings.
        let inf = vec![f32::INFINITY; 360];
        assert!(read(&scan(0.0, TAU / 360.0, &inf), 500, 10.0, 0.0).unwrap().blind(&rule).is_none());
        // angle_max: the last reading's angle (or one increment past it) is fine, others not.
        let r = vec![2.0; 360];
        let inc = TAU / 360.0;
        let mut s = scan(-std::f32::consts::PI, inc, &r);
        for (angle_max, ok) in [
            (s.angle_min + 359.0 * inc, true),
            (s.angle_min + 360.0 * inc, true),
            (0.5, false),
            (f32::NAN, false),
        ] {
            s.angle_max = angle_max;
            let b = read(&s, 500, 10.0, 0.0).unwrap().blind(&rule);
            assert_eq!(b.is_none(), ok, "angle_max {angle_max}: {b:?}");
        }
    }

    #[test]
    fn a_scan_from_a_lidar_ahead_of_the_centre_is_read_as_from_the_centre_without_the_robots_body() {
        // A lidar 5 cm ahead of the centre, a wall 1 m ahead of the centre (0.95 m from the
        // lidar) and a post of the robot's own 0.1 m behind the lidar.
        let n = 360;
        let inc = TAU / n as f32;
        let ranges: Vec<f32> = (0..n)
            .map(|j| {
                let a = j as f32 * inc;
                if j == 180 {
                    0.1
                } else if a.cos() > 0.1 {
                    0.95 / a.cos()
                } else {
                    f32::INFINITY
                }
            })
            .collect();
        let scan = LaserScan {
            angle_min: 0.0,
            angle_max: 0.0,
            angle_increment: inc,
            range_min: 0.05,
            range_max: 8.0,
            ranges: &ranges,
        };
        let mount = crate::geometry::Pose::new(0.05, 0.0, 0.0);
        let out = recentre(
            &scan,
            mount,
            &crate::robot::Footprint::rectangle(glam::Vec2::new(0.175, 0.175)),
            500,
            None,
        );
        assert!((out[0] - 1.0).abs() < 1e-4, "ahead of the centre: {}", out[0]);
        // 30 degrees from the centre, the wall is at 1 / cos 30.
        let k = 500 / 12;
        assert!((out[k] - 1.0 / (k as f32 * TAU / 500.0).cos()).abs() < 5e-3, "{}", out[k]);
        // The post inside the footprint is gone: behind reads no return (or nothing, a gap
        // `read` bridges), never 0.15 m.
        assert!(out[250].is_nan() || out[250] == f32::INFINITY, "{}", out[250]);
        assert!(out[245..256].iter().all(|r| r.is_nan() || *r >= 8.0), "{:?}", &out[245..256]);
    }

    #[test]
    fn a_scans_time_increment_is_checked_and_applies_only_while_moving() {
        assert_eq!(Deskew::of(0.0, 0.0, 0.0004, 500), Ok(None), "at rest");
        assert_eq!(Deskew::of(0.2, 0.0, 0.0, 500), Ok(None), "no time increment");
        let d = Deskew::of(0.2, -0.5, 0.0004, 500).unwrap().unwrap();
        assert_eq!((d.v, d.w, d.time_increment), (0.2, -0.5, 0.0004));
        for bad in [f32::NAN, -0.001, 0.01] {
            let e = Deskew::of(0.2, 0.0, bad, 500).unwrap_err();
            assert_eq!(e.field, "scan.time_increment", "{e}");
        }
        // Driving 0.5 m/s straight at a wall 1 m ahead with a 0.2 s scan, the wall read by
        // the first beam (measured 0.2 s before the last) is 10 cm nearer now.
        let ranges = [1.0f32, 1.0];
        let s = LaserScan { angle_increment: 0.001, ..scan(0.0, 0.001, &ranges) };
        let body = crate::robot::Footprint::rectangle(glam::Vec2::new(0.175, 0.175));
        let out =
            recentre(&s, crate::geometry::Pose::default(), &body, 500, Deskew::of(0.5, 0.0, 0.2, 2).unwrap());
        assert!((out[0] - 0.9).abs() < 1e-4, "{}", out[0]);
    }

    #[test]
    fn a_robot_turning_against_the_lidar_leaves_a_wedge_no_reading_saw() {
        let ranges = vec![1.0f32; 500];
        let s = LaserScan { angle_max: 0.0, ..scan(0.0, TAU / 500.0, &ranges) };
        let ti = 0.2 / 500.0;
        let pose = crate::geometry::Pose::default();
        // Turning clockwise at 1 rad/s against a counter-clockwise lidar: 0.2 rad unseen,
        // just before beam 0 (the first reading, taken 0.2 s ago from 0.2 rad further left).
        let wedge = unseen_wedge(&s, pose, 500, Deskew::of(0.0, -1.0, ti, 500).unwrap());
        let width = wedge.len() as f32 * TAU / 500.0;
        assert!((0.2..0.3).contains(&width), "{} bins", wedge.len());
        assert!(
            wedge.contains(&0) && wedge.contains(&10) && !wedge.contains(&40) && !wedge.contains(&480),
            "{wedge:?}"
        );
        // Turning with it, the scan overlaps itself: nothing unseen. At rest, nothing.
        assert!(unseen_wedge(&s, pose, 500, Deskew::of(0.0, 1.0, ti, 500).unwrap()).is_empty());
        assert!(unseen_wedge(&s, pose, 500, None).is_empty());
        // A clockwise lidar: the other way round.
        let cw = LaserScan { ..scan(0.0, -TAU / 500.0, &ranges) };
        assert!(unseen_wedge(&cw, pose, 500, Deskew::of(0.0, -1.0, ti, 500).unwrap()).is_empty());
        assert!(!unseen_wedge(&cw, pose, 500, Deskew::of(0.0, 1.0, ti, 500).unwrap()).is_empty());
        // A 270-degree lidar has its own unseen sector.
        let part = vec![1.0f32; 375];
        let s = scan(-2.356, TAU / 500.0, &part);
        assert!(unseen_wedge(&s, pose, 500, Deskew::of(0.0, -1.0, ti, 375).unwrap()).is_empty());
    }
}
