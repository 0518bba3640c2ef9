//! Scenarios: a world, a start in a dead zone and a target at the free end, with the
//! challenge features of the paper (SPEC section 9) — how they are generated
//! ([`generate`]), labelled from geometry ([`classify`]), grouped into the fixed sets
//! ([`sets`]), stored as versioned JSON (this file) and imported from ROS map_server maps
//! ([`rosmap`]).
//!
//! # File format (version 1)
//!
//! One JSON object per scenario:
//!
//! ```json
//! {
//!   "format": "escape-scenario",
//!   "version": 1,
//!   "name": "test-N+C-0003",
//!   "seed": 1234,
//!   "category": "N+C",            // requested category, null for imported / hand-made
//!   "family": "pocket",            // optional: the scene family (absent for the corridors)
//!   "labels": ["N", "C"],          // the classifier's labels
//!   "measures": { "exit_width": 0.43, "exit_at": [1.2, 0.4], "start_clearance": 0.03, "route_length": 2.1, "false_gaps": 0 },
//!   "bounds": { "min": [-3.0, -2.0], "max": [4.0, 3.5] },
//!   "start":  { "x": 0.0, "y": 0.0, "theta": 1.2 },
//!   "target": { "x": 2.1, "y": 1.3, "theta": 0.4 },
//!   "walk": { "actions": [36, 37, ...], "poses": [[x, y, theta], ...] },
//!   "obstacles": [ { "type": "box", "center": [x, y], "half_extents": [hx, hy], "angle": a },
//!                  { "type": "polygon", "vertices": [[x, y], ...] },
//!                  { "type": "disc", "center": [x, y], "radius": r } ]
//! }
//! ```
//!
//! Units are metres and radians in the world frame (REP 103). `walk` is the generator's
//! guaranteed escape: action indices of the action set, driven from `start` for the whole
//! interval each, and the pose after each (empty for imported scenarios). A reader rejects
//! other formats and versions, unknown fields and bad values with the file and the field.

pub mod classify;
pub mod families;
pub mod family;
pub mod generate;
pub mod rosmap;
pub mod sets;
pub mod walker;

use crate::files::write_atomic;
use crate::geometry::Pose;
use crate::robot::Footprint;
use crate::world::{Obstacle, World};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The name in every file's `format` field.
pub const FORMAT: &str = "escape-scenario";
/// The version this code writes and reads.
pub const VERSION: u32 = 1;

/// One challenge feature of the paper.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Feature {
    /// Narrow exit: the narrowest opening on the escape route is narrower than the robot's
    /// circumscribed diameter but wider than the robot.
    N,
    /// Constrained space: an obstacle within a few centimetres of the robot at the start.
    C,
    /// Sparse obstacles: gaps that look like exits but are narrower than the robot.
    S,
    /// Long corridor: the escape route is longer than a threshold.
    L,
}

/// The five categories of the paper's Table I.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Category {
    #[serde(rename = "simple")]
    Simple,
    N,
    #[serde(rename = "N+C")]
    NC,
    #[serde(rename = "N+C+S")]
    NCS,
    #[serde(rename = "N+C+S+L")]
    NCSL,
}

impl Category {
    pub const ALL: [Category; 5] =
        [Category::Simple, Category::N, Category::NC, Category::NCS, Category::NCSL];

    pub fn features(self) -> Vec<Feature> {
        use Feature::*;
        match self {
            Category::Simple => vec![],
            Category::N => vec![N],
            Category::NC => vec![N, C],
            Category::NCS => vec![N, C, S],
            Category::NCSL => vec![N, C, S, L],
        }
    }

    pub fn has(self, f: Feature) -> bool {
        self.features().contains(&f)
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Category::Simple => "simple",
            Category::N => "N",
            Category::NC => "N+C",
            Category::NCS => "N+C+S",
            Category::NCSL => "N+C+S+L",
        }
    }

    /// The category whose features are exactly `labels`, if there is one.
    pub fn from_labels(labels: &[Feature]) -> Option<Category> {
        let mut l = labels.to_vec();
        l.sort();
        l.dedup();
        Category::ALL.into_iter().find(|c| c.features() == l)
    }

    pub fn parse(s: &str) -> Option<Category> {
        Category::ALL.into_iter().find(|c| c.as_str().eq_ignore_ascii_case(s))
    }
}

/// What the classifier measured.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Measures {
    /// Width of the narrowest opening on the widest route from start to target (metres),
    /// ignoring the surroundings of the start and target; null when no route exists.
    pub exit_width: Option<f32>,
    /// Where that narrowest opening is, `[x, y]`.
    pub exit_at: Option<[f32; 2]>,
    /// Distance from the robot's footprint at the start to the nearest obstacle (metres).
    pub start_clearance: f32,
    /// Length of the shortest route for the robot's inscribed disc (metres); null when none.
    pub route_length: Option<f32>,
    /// Gaps narrower than the robot that the lidar sees through from the start.
    pub false_gaps: u32,
}

/// Axis-aligned bounds of a scenario (metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bounds {
    pub min: [f32; 2],
    pub max: [f32; 2],
}

/// The generator's walk: the escape it guarantees.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Walk {
    /// Action indices, each driven for one whole control interval from `start`.
    pub actions: Vec<u8>,
    /// The pose after each action, `[x, y, theta]`.
    pub poses: Vec<[f32; 3]>,
}

/// Longest side a scenario's bounds may have, metres (the planners' grids cover them at
/// 0.02 m cells).
pub const MAX_BOUNDS_SIDE: f32 = 100.0;

/// One scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub format: String,
    pub version: u32,
    pub name: String,
    /// The seed it was generated from (0 for imported scenarios).
    pub seed: u64,
    /// The category it was generated for (null when imported or hand-made).
    pub category: Option<Category>,
    /// The scene family it was generated from (`room`, `pocket`, ...; see [`families`]),
    /// or a name given by hand; absent for the path-first corridors of the fixed sets.
    /// `escape eval` reports one row per family.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub family: Option<String>,
    /// The classifier's labels.
    pub labels: Vec<Feature>,
    pub measures: Measures,
    pub bounds: Bounds,
    pub start: Pose,
    pub target: Pose,
    #[serde(default)]
    pub walk: Walk,
    pub obstacles: Vec<Obstacle>,
}

/// A scenario file or value that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}: not an escape scenario: {problem}")]
    Format { path: String, problem: String },
    #[error("{path}: scenario format version {found} is not supported (this build reads version {VERSION})")]
    Version { path: String, found: u64 },
    #[error("{path}: field `{field}`: {problem}")]
    Field { path: String, field: String, problem: String },
    #[error("scene family `{family}`: {problem}")]
    Family { family: String, problem: String },
}

/// Labels as `[N+C]` (`[]` for none).
pub fn labels_string(labels: &[Feature]) -> String {
    format!("[{}]", labels.iter().map(|f| format!("{f:?}")).collect::<Vec<_>>().join("+"))
}

impl std::fmt::Display for Measures {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let opt = |v: Option<f32>| v.map_or("none".to_string(), |v| format!("{v:.3} m"));
        let at = self.exit_at.map_or(String::new(), |p| format!(" at ({:.2}, {:.2})", p[0], p[1]));
        write!(
            f,
            "exit width {}{at}, start clearance {:.3} m, route length {}, false gaps {}",
            opt(self.exit_width),
            self.start_clearance,
            opt(self.route_length),
            self.false_gaps
        )
    }
}

impl Scenario {
    /// Labels, category, seed, obstacle and walk sizes on one line, the measures on the next.
    pub fn summary(&self) -> String {
        format!(
            "{} (category {}, seed {}), {} obstacles, walk {} actions\n  {}",
            labels_string(&self.labels),
            self.category.map_or("none", |c| c.as_str()),
            self.seed,
            self.obstacles.len(),
            self.walk.actions.len(),
            self.measures
        )
    }

    /// The world of this scenario (its obstacles checked).
    pub fn world(&self) -> Result<World, crate::world::ObstacleError> {
        World::new(self.obstacles.clone())
    }

    /// Checks what a file could get wrong beyond its syntax: obstacles, finite poses, a
    /// start clear of obstacles, sane bounds.
    pub fn validate(&self, footprint: &Footprint) -> Result<World, (String, String)> {
        let world = self.world().map_err(|e| (format!("obstacles[{}]", e.index), e.problem))?;
        for (field, p) in [("start", self.start), ("target", self.target)] {
            if !p.is_finite() {
                return Err((field.into(), format!("not finite: {p:?}")));
            }
        }
        // The measures are written back as JSON, where a non-finite number is null: refuse
        // one here rather than write a file that does not load (found by the fuzzer).
        let m = &self.measures;
        for (field, v) in [
            ("measures.exit_width", m.exit_width),
            ("measures.exit_at[0]", m.exit_at.map(|p| p[0])),
            ("measures.exit_at[1]", m.exit_at.map(|p| p[1])),
            ("measures.start_clearance", Some(m.start_clearance)),
            ("measures.route_length", m.route_length),
        ] {
            if let Some(v) = v.filter(|v| !v.is_finite()) {
                return Err((field.into(), format!("not finite: {v}")));
            }
        }
        let b = self.bounds;
        if !(b.min.iter().chain(&b.max).all(|v| v.is_finite()) && b.min[0] < b.max[0] && b.min[1] < b.max[1])
        {
            return Err(("bounds".into(), format!("min must be below max and finite: {b:?}")));
        }
        // The planners' and the classifier's grids cover the bounds at 0.02 m cells: 100 m
        // a side is 25 million cells (100 MB of clearances), the most a scene may ask for.
        let side = (b.max[0] - b.min[0]).max(b.max[1] - b.min[1]);
        if side > MAX_BOUNDS_SIDE
            || b.min.iter().chain(&b.max).any(|v| v.abs() > crate::world::MAX_COORDINATE)
        {
            return Err((
                "bounds".into(),
                format!(
                    "{side} m a side (at most {MAX_BOUNDS_SIDE} m: the planners' grids must fit in memory), \
                     within +-{} m: {b:?}",
                    crate::world::MAX_COORDINATE
                ),
            ));
        }
        for (field, p) in [("start", self.start), ("target", self.target)] {
            if !(b.min[0]..=b.max[0]).contains(&p.x) || !(b.min[1]..=b.max[1]).contains(&p.y) {
                return Err((field.into(), format!("({}, {}) is outside the bounds {b:?}", p.x, p.y)));
            }
        }
        if world.collides(footprint, &self.start) {
            return Err(("start".into(), "the robot's footprint at the start overlaps an obstacle".into()));
        }
        if self.walk.actions.len() != self.walk.poses.len() {
            return Err((
                "walk".into(),
                format!("{} actions but {} poses", self.walk.actions.len(), self.walk.poses.len()),
            ));
        }
        // The walk is drawn and replayed: every pose finite and within half a scene of its
        // bounds (a pose of 1e30 made the renderer panic).
        let (margin_x, margin_y) = ((b.max[0] - b.min[0]) * 0.5, (b.max[1] - b.min[1]) * 0.5);
        for (i, p) in self.walk.poses.iter().enumerate() {
            let inside = (b.min[0] - margin_x..=b.max[0] + margin_x).contains(&p[0])
                && (b.min[1] - margin_y..=b.max[1] + margin_y).contains(&p[1]);
            if !(p.iter().all(|v| v.is_finite()) && inside && p[2].abs() <= 1.0e3) {
                return Err((
                    format!("walk.poses[{i}]"),
                    format!("{p:?} is not finite or lies far outside the bounds {b:?}"),
                ));
            }
        }
        Ok(world)
    }

    /// The scenario as pretty-printed JSON (deterministic: the same scenario gives the same
    /// bytes).
    #[expect(clippy::expect_used, reason = "a scenario's fields all serialise to JSON")]
    pub fn to_json(&self) -> String {
        let mut s = serde_json::to_string_pretty(self).expect("a scenario serialises");
        s.push('\n');
        s
    }

    /// Parses and validates a scenario; `path` names it in errors.
    pub fn from_json(text: &str, path: &str, footprint: &Footprint) -> Result<Scenario, ScenarioError> {
        let value: serde_json::Value = serde_json::from_str(text).map_err(|e| ScenarioError::Format {
            path: path.into(),
            problem: format!("invalid JSON: {e}"),
        })?;
        let obj = value.as_object().ok_or_else(|| ScenarioError::Format {
            path: path.into(),
            problem: "the file is not a JSON object".into(),
        })?;
        match obj.get("format").and_then(|f| f.as_str()) {
            Some(FORMAT) => {}
            other => {
                return Err(ScenarioError::Format {
                    path: path.into(),
                    problem: format!("field `format` is {other:?}, expected \"{FORMAT}\""),
                });
            }
        }
        match obj.get("version").and_then(|v| v.as_u64()) {
            Some(v) if v == VERSION as u64 => {}
            Some(v) => return Err(ScenarioError::Version { path: path.into(), found: v }),
            None => {
                return Err(ScenarioError::Field {
                    path: path.into(),
                    field: "version".into(),
                    problem: "missing or not a whole number".into(),
                });
            }
        }
        let scenario: Scenario =
            serde_path_to_error::deserialize(value).map_err(|e| ScenarioError::Field {
                path: path.into(),
                field: e.path().to_string(),
                problem: e.inner().to_string(),
            })?;
        scenario.validate(footprint).map_err(|(field, problem)| ScenarioError::Field {
            path: path.into(),
            field,
            problem,
        })?;
        Ok(scenario)
    }

    pub fn load(path: &Path, footprint: &Footprint) -> Result<Scenario, ScenarioError> {
        let p = path.display().to_string();
        let text =
            std::fs::read_to_string(path).map_err(|source| ScenarioError::Io { path: p.clone(), source })?;
        Self::from_json(&text, &p, footprint)
    }

    /// Writes atomically (a temporary file, then a rename).
    pub fn save(&self, path: &Path) -> Result<(), ScenarioError> {
        write_atomic(path, self.to_json().as_bytes())
            .map_err(|source| ScenarioError::Io { path: path.display().to_string(), source })
    }

    /// The walk's poses, as poses.
    pub fn walk_poses(&self) -> Vec<Pose> {
        self.walk.poses.iter().map(|p| Pose::new(p[0], p[1], p[2])).collect()
    }
}
