//! Import of ROS map_server / Nav2 maps: a YAML file (`image`, `resolution`, `origin`,
//! `negate`, `occupied_thresh`, `free_thresh`, `mode`) and its PGM occupancy image, plus a
//! start and a target given by the user, become a scenario.
//!
//! A pixel is an obstacle when its occupancy probability (`(255 - value) / 255`, or
//! `value / 255` with `negate: 1`) is above `occupied_thresh`, as map_server reads it.
//! Unknown pixels (between the thresholds) are free: in saved maps they lie outside the
//! walls. Occupied pixels are merged into rectangles (runs along rows, then equal runs down
//! the columns), so a map of walls becomes a few hundred boxes.

use super::{Bounds, Scenario, Walk};
use crate::config::{RobotConfig, ScenarioConfig};
use crate::geometry::Pose;
use crate::world::{Obstacle, World};
use glam::Vec2;
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// What can go wrong reading a map.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: {problem}")]
    Yaml { path: String, problem: String },
    #[error("{path}: field `{field}`: {problem}")]
    Field { path: String, field: &'static str, problem: String },
    #[error("{path}: not a PGM image: {problem}")]
    Pgm { path: String, problem: String },
    #[error("{what}: {problem}")]
    Scenario { what: &'static str, problem: String },
}

#[derive(Debug, Deserialize)]
struct MapYaml {
    image: String,
    resolution: f64,
    origin: Vec<f64>,
    #[serde(default)]
    negate: serde_yaml_ng::Value,
    #[serde(default = "default_occupied")]
    occupied_thresh: f64,
    #[serde(default = "default_free")]
    free_thresh: f64,
    #[serde(default)]
    #[allow(dead_code)] // read so that a map with it parses; every mode reads occupied the same
    mode: Option<String>,
}

fn default_occupied() -> f64 {
    0.65
}
fn default_free() -> f64 {
    0.196
}

/// A greyscale image.
struct Pgm {
    width: usize,
    height: usize,
    max: u32,
    pixels: Vec<u32>,
}

fn read_pgm(path: &Path) -> Result<Pgm, MapError> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| MapError::Io { path: p.clone(), source })?;
    let bad = |problem: &str| MapError::Pgm { path: p.clone(), problem: problem.to_string() };
    // Header: magic, width, height, maxval, separated by whitespace, with # comments.
    let mut pos = 0;
    let mut token = |bytes: &[u8]| -> Option<String> {
        loop {
            while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
                pos += 1;
            }
            if pos < bytes.len() && bytes[pos] == b'#' {
                while pos < bytes.len() && bytes[pos] != b'\n' {
                    pos += 1;
                }
                continue;
            }
            break;
        }
        let start = pos;
        while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        (pos > start).then(|| String::from_utf8_lossy(&bytes[start..pos]).into_owned())
    };
    let magic = token(&bytes).ok_or_else(|| bad("empty file"))?;
    if magic != "P5" && magic != "P2" {
        return Err(bad(&format!("magic number {magic:?} (expected P5 or P2)")));
    }
    let num = |t: Option<String>, what: &str| -> Result<usize, MapError> {
        t.and_then(|t| t.parse().ok()).ok_or_else(|| bad(&format!("bad or missing {what}")))
    };
    let width = num(token(&bytes), "width")?;
    let height = num(token(&bytes), "height")?;
    let max = num(token(&bytes), "maxval")? as u32;
    if width == 0 || height == 0 || width > 20_000 || height > 20_000 {
        return Err(bad(&format!("size {width}x{height} (each side must be 1..=20000)")));
    }
    if max == 0 || max > 65_535 {
        return Err(bad(&format!("maxval {max} (must be 1..=65535)")));
    }
    let n = width * height;
    let pixels: Vec<u32> = if magic == "P5" {
        pos += 1; // the single whitespace after maxval
        let wide = max > 255;
        let need = n * if wide { 2 } else { 1 };
        let data = bytes.get(pos..pos + need).ok_or_else(|| {
            bad(&format!("{} bytes of pixels, expected {need}", bytes.len().saturating_sub(pos)))
        })?;
        if wide {
            data.chunks_exact(2).map(|c| u32::from(c[0]) << 8 | u32::from(c[1])).collect()
        } else {
            data.iter().map(|&b| u32::from(b)).collect()
        }
    } else {
        let mut v = Vec::with_capacity(n);
        for _ in 0..n {
            v.push(num(token(&bytes), "pixel")? as u32);
        }
        v
    };
    if pixels.iter().any(|&v| v > max) {
        return Err(bad("a pixel is above maxval"));
    }
    Ok(Pgm { width, height, max, pixels })
}

/// Imports `yaml` (and the image it names, relative to it) with the given start and target.
pub fn import(
    yaml: &Path,
    start: Pose,
    target: Pose,
    robot: &RobotConfig,
    cfg: &ScenarioConfig,
) -> Result<Scenario, MapError> {
    let p = yaml.display().to_string();
    let text = std::fs::read_to_string(yaml).map_err(|source| MapError::Io { path: p.clone(), source })?;
    let map: MapYaml = serde_yaml_ng::from_str(&text)
        .map_err(|e| MapError::Yaml { path: p.clone(), problem: e.to_string() })?;
    let field = |field: &'static str, problem: String| MapError::Field { path: p.clone(), field, problem };
    if !(map.resolution.is_finite() && map.resolution > 0.0) {
        return Err(field("resolution", format!("must be > 0 (got {})", map.resolution)));
    }
    if map.origin.len() != 3 || !map.origin.iter().all(|v| v.is_finite()) {
        return Err(field("origin", format!("must be [x, y, yaw] (got {:?})", map.origin)));
    }
    if !(0.0..=1.0).contains(&map.occupied_thresh) {
        return Err(field("occupied_thresh", format!("must be in [0, 1] (got {})", map.occupied_thresh)));
    }
    if !(0.0..=1.0).contains(&map.free_thresh) || map.free_thresh > map.occupied_thresh {
        return Err(field(
            "free_thresh",
            format!("must be in [0, occupied_thresh] (got {})", map.free_thresh),
        ));
    }
    let negate = match &map.negate {
        serde_yaml_ng::Value::Null => false,
        serde_yaml_ng::Value::Bool(b) => *b,
        serde_yaml_ng::Value::Number(n) if n.as_i64() == Some(0) => false,
        serde_yaml_ng::Value::Number(n) if n.as_i64() == Some(1) => true,
        other => return Err(field("negate", format!("must be 0 or 1 (got {other:?})"))),
    };
    let image: PathBuf = {
        let i = Path::new(&map.image);
        if i.is_absolute() { i.to_path_buf() } else { yaml.parent().unwrap_or(Path::new(".")).join(i) }
    };
    let pgm = read_pgm(&image)?;
    let occupied = |v: u32| {
        let x = v as f64 / pgm.max as f64;
        let p = if negate { x } else { 1.0 - x };
        p > map.occupied_thresh
    };

    // Rectangles of occupied pixels: runs in each row, merged down while identical.
    let mut open: Vec<(usize, usize, usize)> = Vec::new(); // (x0, x1, first row)
    let mut rects: Vec<(usize, usize, usize, usize)> = Vec::new(); // x0, x1, row0, row1 (inclusive)
    for row in 0..=pgm.height {
        let mut runs = Vec::new();
        if row < pgm.height {
            let line = &pgm.pixels[row * pgm.width..(row + 1) * pgm.width];
            let mut x = 0;
            while x < pgm.width {
                if occupied(line[x]) {
                    let x0 = x;
                    while x < pgm.width && occupied(line[x]) {
                        x += 1;
                    }
                    runs.push((x0, x - 1));
                } else {
                    x += 1;
                }
            }
        }
        let mut still = Vec::new();
        for (x0, x1, r0) in open.drain(..) {
            if let Some(k) = runs.iter().position(|&(a, b)| a == x0 && b == x1) {
                runs.remove(k);
                still.push((x0, x1, r0));
            } else {
                rects.push((x0, x1, r0, row - 1));
            }
        }
        still.extend(runs.into_iter().map(|(a, b)| (a, b, row)));
        open = still;
    }

    let res = map.resolution as f32;
    let (ox, oy, yaw) = (map.origin[0] as f32, map.origin[1] as f32, map.origin[2] as f32);
    let frame = Pose::new(ox, oy, yaw);
    let h = pgm.height as f32;
    let obstacles: Vec<Obstacle> = rects
        .iter()
        .map(|&(x0, x1, r0, r1)| {
            // Row 0 is the top of the image; the origin is the lower-left pixel's corner.
            let cx = (x0 + x1 + 1) as f32 * 0.5 * res;
            let cy = (h - (r0 + r1 + 1) as f32 * 0.5) * res;
            let he = Vec2::new((x1 + 1 - x0) as f32 * 0.5 * res, (r1 + 1 - r0) as f32 * 0.5 * res);
            Obstacle::rect(frame.transform_point(Vec2::new(cx, cy)), he, yaw)
        })
        .collect();
    let corners = [
        Vec2::ZERO,
        Vec2::new(pgm.width as f32 * res, 0.0),
        Vec2::new(0.0, h * res),
        Vec2::new(pgm.width as f32 * res, h * res),
    ]
    .map(|c| frame.transform_point(c));
    let lo = corners.iter().copied().fold(Vec2::splat(f32::INFINITY), Vec2::min);
    let hi = corners.iter().copied().fold(Vec2::splat(f32::NEG_INFINITY), Vec2::max);

    let world = World::new(obstacles.clone())
        .map_err(|e| MapError::Scenario { what: "map", problem: e.to_string() })?;
    let footprint = crate::robot::Footprint::from_config(robot);
    for (what, pose) in [("start", start), ("target", target)] {
        if !pose.is_finite() {
            return Err(MapError::Scenario { what, problem: format!("not finite: {pose:?}") });
        }
        if world.collides(&footprint, &pose) {
            return Err(MapError::Scenario {
                what,
                problem: format!("the robot at {pose:?} overlaps an occupied cell of the map"),
            });
        }
    }
    let (labels, measures) = super::classify::classify(&world, (lo, hi), &start, &target, robot, cfg);
    let name = yaml.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "map".into());
    Ok(Scenario {
        format: super::FORMAT.into(),
        version: super::VERSION,
        name,
        seed: 0,
        category: None,
        family: None,
        labels,
        measures,
        bounds: Bounds { min: lo.into(), max: hi.into() },
        start,
        target,
        walk: Walk::default(),
        obstacles,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 4 m x 3 m room (5 cm pixels) with a wall across it and a 0.45 m door.
    fn write_map(dir: &Path, negate: bool) -> PathBuf {
        let (w, h) = (80usize, 60usize);
        let mut px = vec![254u8; w * h];
        for r in 0..h {
            for c in 0..w {
                let border = r == 0 || c == 0 || r == h - 1 || c == w - 1;
                // Wall at x = 2.0 m (column 40), door from y = 1.3 to 1.75 m (rows 25..34 from the bottom).
                let row_from_bottom = h - 1 - r;
                let wall = c == 40 && !(26..35).contains(&row_from_bottom);
                if border || wall {
                    px[r * w + c] = 0;
                }
                if r > 0 && r < 5 && c > 60 && c < 70 {
                    px[r * w + c] = 205; // unknown
                }
            }
        }
        if negate {
            px.iter_mut().for_each(|p| *p = 255 - *p);
        }
        let mut pgm = format!("P5\n# made by a test\n{w} {h}\n255\n").into_bytes();
        pgm.extend_from_slice(&px);
        std::fs::write(dir.join("room.pgm"), pgm).unwrap();
        let yaml = dir.join("room.yaml");
        std::fs::write(
            &yaml,
            format!(
                "image: room.pgm\nmode: trinary\nresolution: 0.05\norigin: [-1.0, -0.5, 0.0]\nnegate: {}\noccupied_thresh: 0.65\nfree_thresh: 0.25\n",
                negate as u8
            ),
        )
        .unwrap();
        yaml
    }

    #[test]
    fn a_nav2_map_becomes_a_scenario() {
        let dir = tempfile::tempdir().unwrap();
        for negate in [false, true] {
            let yaml = write_map(dir.path(), negate);
            let start = Pose::new(0.0, 1.0, 0.0);
            let target = Pose::new(2.0, 1.0, 0.0);
            let s =
                import(&yaml, start, target, &RobotConfig::default(), &ScenarioConfig::default()).unwrap();
            // 4 borders (left/right columns merge down) + the wall in 2 pieces.
            assert!(s.obstacles.len() <= 8, "{} rectangles", s.obstacles.len());
            assert_eq!(s.bounds.min, [-1.0, -0.5]);
            assert!((s.bounds.max[0] - 3.0).abs() < 1e-5 && (s.bounds.max[1] - 2.5).abs() < 1e-5);
            let world = s.world().unwrap();
            // The wall occupies x in [1.0, 1.05] (column 40 of 5 cm from x = -1).
            let f = crate::robot::Footprint::from_config(&RobotConfig::default());
            assert!(world.collides(&f, &Pose::new(0.9, 0.2, 0.0)));
            assert!(!world.collides(&f, &Pose::new(0.8, 0.2, 0.0)));
            // Through the 0.45 m door: a narrow exit.
            assert!(s.labels.contains(&super::super::Feature::N), "{:?}", s.measures);
            // It round-trips through the file format.
            let back = Scenario::from_json(&s.to_json(), "mem", &f).unwrap();
            assert_eq!(back, s);
        }
    }

    #[test]
    fn bad_maps_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let yaml = write_map(dir.path(), false);
        let (cfg, robot) = (ScenarioConfig::default(), RobotConfig::default());
        let ok = (Pose::new(0.0, 1.0, 0.0), Pose::new(2.0, 1.0, 0.0));
        let e = import(&yaml, Pose::new(1.0, 0.2, 0.0), ok.1, &robot, &cfg).unwrap_err();
        assert!(e.to_string().contains("start"), "{e}");
        std::fs::write(dir.path().join("bad.yaml"), "image: room.pgm\nresolution: -1\norigin: [0, 0, 0]\n")
            .unwrap();
        let e = import(&dir.path().join("bad.yaml"), ok.0, ok.1, &robot, &cfg).unwrap_err();
        assert!(e.to_string().contains("resolution"), "{e}");
        std::fs::write(
            dir.path().join("bad.yaml"),
            "image: nothere.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n",
        )
        .unwrap();
        let e = import(&dir.path().join("bad.yaml"), ok.0, ok.1, &robot, &cfg).unwrap_err();
        assert!(e.to_string().contains("nothere.pgm"), "{e}");
        std::fs::write(dir.path().join("bad.yaml"), "image: room.pgm\nresolution: 0.05\norigin: [0, 0]\n")
            .unwrap();
        let e = import(&dir.path().join("bad.yaml"), ok.0, ok.1, &robot, &cfg).unwrap_err();
        assert!(e.to_string().contains("origin"), "{e}");
        std::fs::write(dir.path().join("bad.yaml"), "image: [\n").unwrap();
        assert!(import(&dir.path().join("bad.yaml"), ok.0, ok.1, &robot, &cfg).is_err());
        std::fs::write(dir.path().join("short.pgm"), b"P5\n10 10\n255\n\x00\x00").unwrap();
        std::fs::write(
            dir.path().join("bad.yaml"),
            "image: short.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n",
        )
        .unwrap();
        let e = import(&dir.path().join("bad.yaml"), ok.0, ok.1, &robot, &cfg).unwrap_err();
        assert!(e.to_string().contains("short.pgm") && e.to_string().contains("expected 100"), "{e}");
    }
}
