//! A `sensor_msgs/LaserScan` from any lidar, into the simulator's beams: REP 117 readings,
//! any beam count, any start angle, either direction. One code path for every place a real
//! scan comes in (`escape serve`, a ROS 2 node).

use std::f32::consts::TAU;

/// Most beams a scan may carry.
pub const MAX_BEAMS: usize = 100_000;
/// Largest start angle accepted, radians: any real one is within a few turns; beyond, f32
/// loses the fraction of a turn that sets the beam.
pub const MAX_ANGLE: f32 = 100.0;

/// The fields of a LaserScan that place its readings (angle_max and the times are implied or
/// unused).
#[derive(Debug, Clone, Copy)]
pub struct LaserScan<'a> {
    pub angle_min: f32,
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

/// The scan in `beams` beams of the simulator's lidar (beam 0 ahead, counter-clockwise),
/// divided by `range_max` (the simulator's, metres), following REP 117: +Inf = no return
/// (free to range_max), -Inf = too close (0), NaN and readings outside the scan's own
/// [range_min, range_max] carry no information (like a dropout in training: no return).
/// Each reading goes to the beam nearest its angle, keeping the nearest return; beams between
/// coarser readings take the nearest reading within one source step; the rest (outside the
/// field of view) read as no return. Every output is finite, in [0, 1].
pub fn resample(scan: &LaserScan<'_>, beams: usize, range_max: f32) -> Result<Vec<f32>, ScanError> {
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
    let max = range_max;
    let step = TAU / beams as f32;
    let mut bins = vec![f32::NAN; beams];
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
        let a = (scan.angle_min + j as f32 * inc).rem_euclid(TAU);
        let k = ((a / step).round() as usize) % beams;
        bins[k] = if bins[k].is_nan() { d } else { bins[k].min(d) };
    }
    let reach = ((inc.abs() / step).ceil() as usize).max(1);
    let filled = (0..beams).map(|k| {
        if !bins[k].is_nan() {
            return bins[k];
        }
        for off in 1..=reach {
            for kk in [(k + off) % beams, (k + beams - off % beams) % beams] {
                if !bins[kk].is_nan() {
                    return bins[kk];
                }
            }
        }
        max
    });
    Ok(filled.map(|d| d / max).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scan(angle_min: f32, inc: f32, ranges: &[f32]) -> LaserScan<'_> {
        LaserScan { angle_min, angle_increment: inc, range_min: 0.05, range_max: 10.0, ranges }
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
}
