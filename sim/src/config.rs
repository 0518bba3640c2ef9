//! The simulator's part of the configuration: robot, lidar, actions, mask, observation,
//! reward and episode. Each section is one TOML table of `config/default.toml`; every
//! field has the default of docs/SPEC.md, and [`SimConfig::validate`] rejects impossible values
//! with the dotted name of the field (`lidar.beams`), so a bad file never reaches a run.

use serde::{Deserialize, Serialize};

/// A configuration value that cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid config: {field} {problem}")]
pub struct ConfigError {
    /// Dotted path of the field, e.g. `robot.width`.
    pub field: String,
    /// What is wrong with it, including the value found.
    pub problem: String,
}

fn err(field: &str, problem: impl Into<String>) -> ConfigError {
    ConfigError { field: field.to_string(), problem: problem.into() }
}

/// `value` must be finite and > 0.
fn positive(field: &str, value: f32) -> Result<(), ConfigError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(err(field, format!("must be a finite number > 0 (got {value})")))
    }
}

/// `value` must be finite and >= 0.
fn non_negative(field: &str, value: f32) -> Result<(), ConfigError> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(err(field, format!("must be a finite number >= 0 (got {value})")))
    }
}

fn finite(field: &str, value: f32) -> Result<(), ConfigError> {
    if value.is_finite() { Ok(()) } else { Err(err(field, format!("must be a finite number (got {value})"))) }
}

/// The robot's body and motion limits (SPEC section 1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    /// Footprint extent along the robot's x axis (forward), metres.
    pub length: f32,
    /// Footprint extent along the robot's y axis (left), metres.
    pub width: f32,
    /// Largest linear speed, m/s, forward and reverse.
    pub v_max: f32,
    /// Largest angular speed, rad/s.
    pub w_max: f32,
    /// The base's acceleration while speeding up, in Nav2 velocity_smoother's form
    /// `[x, y, theta]` (m/s², m/s², rad/s²; y is ignored on a differential drive). The safe
    /// commands of a held base (`[mask] dynamic`) are swept along this ramp, along
    /// unlimited ones and along bases 1.5 to 8 times as quick (`escape_sim::base::Limits::swept`):
    /// exact for those, measured for the bases between (docs/SERVING.md).
    pub max_accel: [f32; 3],
    /// The base's deceleration, Nav2's form: negative, `[x, y, theta]`. Every held command
    /// is checked with the stop after it at this rate, so it holds for a base that brakes
    /// at least this hard. The defaults (1.0 m/s², 2.0 rad/s²) are gentler than
    /// TurtleBot3's (2.5, 3.2): set your base's.
    pub max_decel: [f32; 3],
    /// A round robot, as Nav2's `robot_radius` (metres): the footprint is this circle about
    /// the rotation centre instead of the `length` x `width` rectangle (leave those unset).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub robot_radius: Option<f32>,
    /// A convex polygon footprint, as Nav2's `footprint`: `[[x, y], ...]` in metres about
    /// the rotation centre (x forward, y left), either way round, as an array or as Nav2's
    /// string `"[[0.2, 0.15], ...]"`. Instead of the rectangle and of `robot_radius`.
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "polygon_points")]
    pub footprint: Option<Vec<[f32; 2]>>,
}

/// `[[x, y], ...]` as an array, or as Nav2's string form of it.
fn polygon_points<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<Vec<[f32; 2]>>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Points {
        List(Vec<[f32; 2]>),
        Text(String),
    }
    match Points::deserialize(d)? {
        Points::List(v) => Ok(Some(v)),
        Points::Text(t) => serde_json::from_str::<Vec<[f32; 2]>>(t.trim()).map(Some).map_err(|e| {
            serde::de::Error::custom(format!(
                "robot.footprint {t:?} is not a list of points [[x, y], ...] ({e})"
            ))
        }),
    }
}

impl RobotConfig {
    /// The footprint's circumscribed radius about the rotation centre, metres: what
    /// [`crate::robot::Footprint::from_config`]'s would say, without building it for the
    /// rectangle and the circle (this is asked on every step: the unknown range, the latency
    /// margin).
    pub fn circumscribed_radius(&self) -> f32 {
        if self.footprint.as_ref().is_some_and(|p| p.len() >= 3) {
            return crate::robot::Footprint::from_config(self).circumscribed_radius();
        }
        match self.robot_radius {
            Some(r) if r > 0.0 && r.is_finite() => r,
            _ => glam::Vec2::new(0.5 * self.length, 0.5 * self.width).length(),
        }
    }
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            length: 0.35,
            width: 0.35,
            v_max: 0.3,
            w_max: 1.0,
            max_accel: [1.0, 0.0, 2.0],
            max_decel: [-1.0, 0.0, -2.0],
            robot_radius: None,
            footprint: None,
        }
    }
}

/// A named lidar: its range noise, dropouts and how it reports a beam without a reading
/// (docs/SENSORS.md gives the datasheet figures each models).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LidarProfile {
    /// The fields of `[lidar]` as written (with their defaults: no noise, no dropouts).
    #[default]
    Custom,
    /// No noise, no dropouts, whatever the fields say is refused.
    Ideal,
    /// LDS-02-like (TurtleBot3's lidar): ±10 mm below 0.3 m and ±3 % beyond as 2σ, 1 % of
    /// beams without a reading, reported as 0; 5 turns a second (the scan distorted while
    /// the robot moves), mixed pixels at 20 % of edges.
    Lds02,
    /// Hokuyo-URG-04LX-like: ±30 mm to 1 m and ±3 % beyond as 2σ, 0.5 % of beams without a
    /// reading, reported as NaN; 10 scans a second, mixed pixels at half the edges.
    Hokuyo,
}

impl LidarProfile {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Custom => "custom",
            Self::Ideal => "ideal",
            Self::Lds02 => "lds02",
            Self::Hokuyo => "hokuyo",
        }
    }
}

/// How a beam without a reading (a dropout) is reported.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InvalidReport {
    /// As `range_max`: no return, free space (the simulator's convention before profiles;
    /// unsafe on a real robot, where a dropout may be an obstacle).
    #[default]
    Max,
    /// As 0 (below range_min: invalid under REP 117), as LDS-0x drivers do.
    Zero,
    /// As NaN (REP 117's "no information").
    Nan,
    /// As +inf (REP 117's "no return").
    Inf,
}

impl InvalidReport {
    /// The value written for a beam without a reading.
    pub fn value(self, range_max: f32) -> f32 {
        match self {
            Self::Max => range_max,
            Self::Zero => 0.0,
            Self::Nan => f32::NAN,
            Self::Inf => f32::INFINITY,
        }
    }
}

/// The 2D lidar at the robot centre (SPEC section 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LidarConfig {
    /// Beams evenly over 360 degrees, beam 0 along the heading, counter-clockwise.
    pub beams: usize,
    /// Shortest range reported, metres.
    pub range_min: f32,
    /// Longest range; a beam with no return reads this, metres.
    pub range_max: f32,
    /// A named sensor model that sets the noise, dropout and invalid fields below (which
    /// must then be left at their defaults); `custom` reads them.
    pub profile: LidarProfile,
    /// Standard deviation of Gaussian range noise, metres, at every range (0 = off).
    pub noise_sigma: f32,
    /// Range-dependent noise: σ(r) = noise_sigma + (sigma_near if r < near_range, else
    /// sigma_rel · r), metres.
    pub sigma_near: f32,
    pub near_range: f32,
    pub sigma_rel: f32,
    /// Probability that a beam has no reading.
    pub dropout: f32,
    /// How a beam without a reading is reported (`max`, `zero`, `nan`, `inf`).
    pub invalid: InvalidReport,
    /// Seconds one turn of the lidar takes (0: every beam at the same instant, the paper's
    /// simulator). Beam j is measured `(beams - 1 - j) / beams` of it before the last, from
    /// where the robot was then: the motion distortion of a rotating scan
    /// (`sensor_msgs/LaserScan.time_increment` = scan_time / beams).
    pub scan_time: f32,
    /// Probability that a depth edge (neighbouring beams more than 5 cm apart) gives a
    /// mixed pixel: one of its two beams reads a range between the two surfaces, as when
    /// the beam's spot straddles the edge (0: never).
    pub mixed_pixels: f32,
    /// Undo the motion distortion of a rotating scan (each reading moved to where the robot
    /// is at the scan's last, from the base's twist and the scan's time increment; the
    /// simulator's, `escape serve`'s and the ROS 2 node's scans alike). Off for a driver that
    /// already compensates its scans' motion but still reports a time increment.
    pub deskew: bool,
    /// Field of view, degrees, centred on the lidar's heading (360: all round; 270 and 180
    /// are common). Beams outside it have no reading (NaN).
    pub fov_deg: f32,
    /// Where the lidar sits on the robot: `[x, y, yaw]` from the rotation centre (metres,
    /// metres, radians; REP 103). Scans are re-centred on the rotation centre before the
    /// network and the mask see them, readings inside the footprint dropped (the robot's own
    /// body, as laser_filters' box filter does).
    pub mount: [f32; 3],
}

impl Default for LidarConfig {
    fn default() -> Self {
        Self {
            beams: 500,
            range_min: 0.05,
            range_max: 8.0,
            profile: LidarProfile::Custom,
            noise_sigma: 0.0,
            sigma_near: 0.0,
            near_range: 0.3,
            sigma_rel: 0.0,
            dropout: 0.0,
            invalid: InvalidReport::Max,
            scan_time: 0.0,
            mixed_pixels: 0.0,
            deskew: true,
            fov_deg: 360.0,
            mount: [0.0, 0.0, 0.0],
        }
    }
}

impl LidarConfig {
    /// The lidar's pose in the robot's frame.
    pub fn mount_pose(&self) -> crate::geometry::Pose {
        crate::geometry::Pose::new(self.mount[0], self.mount[1], self.mount[2])
    }

    /// Whether the lidar is away from the rotation centre (or turned).
    pub fn is_mounted_off_centre(&self) -> bool {
        self.mount != [0.0, 0.0, 0.0]
    }
}

/// The noise of a lidar, resolved from its profile: σ(r), dropouts and their report, the
/// time a turn takes and the mixed pixels at edges.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoiseModel {
    pub sigma: f32,
    pub sigma_near: f32,
    pub near_range: f32,
    pub sigma_rel: f32,
    pub dropout: f32,
    pub invalid: InvalidReport,
    pub scan_time: f32,
    pub mixed_pixels: f32,
}

impl NoiseModel {
    /// The standard deviation of a reading at range `r`, metres.
    #[inline]
    pub fn sigma_at(&self, r: f32) -> f32 {
        self.sigma + if r < self.near_range { self.sigma_near } else { self.sigma_rel * r }
    }

    /// Whether any reading is noisy.
    pub fn is_noisy(&self) -> bool {
        self.sigma > 0.0 || self.sigma_near > 0.0 || self.sigma_rel > 0.0
    }

    /// Whether a scan can carry readings the mask must not take at face value.
    pub fn has_invalid(&self) -> bool {
        self.dropout > 0.0 && self.invalid != InvalidReport::Max
    }
}

impl LidarConfig {
    /// The noise fields of `[lidar]` set away from their defaults (what a profile other
    /// than `custom` sets itself, so these must be left out with one).
    pub fn noise_fields_set(&self) -> Vec<&'static str> {
        let d = LidarConfig::default();
        [
            ("noise_sigma", self.noise_sigma != d.noise_sigma),
            ("sigma_near", self.sigma_near != d.sigma_near),
            ("near_range", self.near_range != d.near_range),
            ("sigma_rel", self.sigma_rel != d.sigma_rel),
            ("dropout", self.dropout != d.dropout),
            ("invalid", self.invalid != d.invalid),
            ("scan_time", self.scan_time != d.scan_time),
            ("mixed_pixels", self.mixed_pixels != d.mixed_pixels),
        ]
        .into_iter()
        .filter_map(|(f, set)| set.then_some(f))
        .collect()
    }

    /// This lidar with `profile`'s noise: a named profile sets the noise fields itself (so
    /// they go back to their defaults); `custom` keeps the fields as they are.
    pub fn with_profile(&self, profile: LidarProfile) -> LidarConfig {
        let d = LidarConfig::default();
        let mut l = self.clone();
        if profile != LidarProfile::Custom {
            l.noise_sigma = d.noise_sigma;
            l.sigma_near = d.sigma_near;
            l.near_range = d.near_range;
            l.sigma_rel = d.sigma_rel;
            l.dropout = d.dropout;
            l.invalid = d.invalid;
            l.scan_time = d.scan_time;
            l.mixed_pixels = d.mixed_pixels;
        }
        l.profile = profile;
        l
    }

    /// Whether the config names a sensor of its own: a profile, or noise fields set.
    pub fn names_a_sensor(&self) -> bool {
        self.profile != LidarProfile::Custom || !self.noise_fields_set().is_empty()
    }

    /// The noise this lidar has: its profile's, or the fields' for `custom`.
    pub fn noise(&self) -> NoiseModel {
        let preset =
            |sigma_near, near_range, sigma_rel, dropout, invalid, scan_time, mixed_pixels| NoiseModel {
                sigma: 0.0,
                sigma_near,
                near_range,
                sigma_rel,
                dropout,
                invalid,
                scan_time,
                mixed_pixels,
            };
        match self.profile {
            LidarProfile::Custom => NoiseModel {
                sigma: self.noise_sigma,
                sigma_near: self.sigma_near,
                near_range: self.near_range,
                sigma_rel: self.sigma_rel,
                dropout: self.dropout,
                invalid: self.invalid,
                scan_time: self.scan_time,
                mixed_pixels: self.mixed_pixels,
            },
            LidarProfile::Ideal => preset(0.0, 0.3, 0.0, 0.0, InvalidReport::Max, 0.0, 0.0),
            LidarProfile::Lds02 => preset(0.005, 0.3, 0.015, 0.01, InvalidReport::Zero, 0.2, 0.2),
            LidarProfile::Hokuyo => preset(0.015, 1.0, 0.015, 0.005, InvalidReport::Nan, 0.1, 0.5),
        }
    }
}

/// The discrete action set (SPEC section 3) and the control interval.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActionsConfig {
    /// Turning radius of the sharpest turn, metres (r_0).
    pub radius_base: f32,
    /// r_i = radius_base * radius_growth^i.
    pub radius_growth: f32,
    /// How many radii; the set has 2 + 4 * radius_count actions.
    pub radius_count: usize,
    /// Control interval, seconds.
    pub dt: f32,
    /// Collision sub-steps per interval (K).
    pub substeps: usize,
}

impl Default for ActionsConfig {
    fn default() -> Self {
        Self { radius_base: 0.01, radius_growth: 2.0, radius_count: 10, dt: 0.5, substeps: 10 }
    }
}

/// The precomputed action mask (SPEC section 4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MaskConfig {
    /// A beam must read farther than the swept boundary plus this, metres.
    pub margin: f32,
    /// Whether executing an action stops at its last safe sub-step (the masked methods) or
    /// runs the whole interval whatever the mask says (SAC, SAC-HY).
    pub enforce: bool,
    /// How a command held by a real base (`escape serve`, `escape ros2`, `escape eval
    /// --base hold|accel`) is made safe. true: each action's safe fraction is found by
    /// sweeping the footprint along what the base does from its current velocity — the
    /// previous command through the latency, the new one ramped at `[robot] max_accel`
    /// (and unlimited), then a stop at `max_decel` — against the scan's points
    /// (`escape_sim::safety`). false: the ideal base of the precomputed table (the robot
    /// reaches each speed at once and stops dead), as before 2026-12-23.
    pub dynamic: bool,
    /// Beams in the running median the mask reads a noisy lidar's scans through (odd,
    /// 1..=15; 1 = off): one noisy beam no longer masks every action
    /// (`escape_sim::sensing`). A noise-free lidar's scans are read as they are.
    pub median: usize,
    /// After the median, each beam reads the nearest of the `erode` beams around it (odd,
    /// 1..=15; 1 = off), for a noisy lidar: an obstacle's edge read too far (a mixed pixel, a
    /// reading re-binned between two beams) no longer trims it; obstacles look one beam
    /// wider on each side (4 mm at 0.3 m with 500 beams).
    pub erode: usize,
    /// Each beam is shortened by this many standard deviations of the lidar's noise at its
    /// range (`[lidar] profile`; divided by √n for n fused scans) before the mask: the
    /// margin for a reading that is long.
    pub noise_k: f32,
    /// While the robot stands still, the mask reads the mean of its last `fuse` scans (a
    /// noisy lidar only; 1 = off), and a held base's episode ends as stuck only when
    /// everything is masked with that many fused (`escape_sim::sensing::Fusion`).
    pub fuse: usize,
}

impl Default for MaskConfig {
    fn default() -> Self {
        Self { margin: 0.01, enforce: true, dynamic: true, median: 3, erode: 3, noise_k: 1.0, fuse: 8 }
    }
}

/// How the target is encoded for the policy (SPEC section 5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObservationConfig {
    /// The target distance is divided by this, metres.
    pub distance_scale: f32,
    /// Gaussian noise on the observed target position, metres (0 = off).
    pub target_noise_xy: f32,
    /// Gaussian noise on the observed target heading, radians (0 = off).
    pub target_noise_theta: f32,
}

impl Default for ObservationConfig {
    fn default() -> Self {
        Self { distance_scale: 5.0, target_noise_xy: 0.0, target_noise_theta: 0.0 }
    }
}

/// Reward weights and terminal rewards (SPEC section 7; HOPE's defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    /// Weight of the time penalty -tanh(t / time_horizon).
    pub w_time: f32,
    /// Weight of the progress term (d_prev - d) / max(d_0, 1 m).
    pub w_dist: f32,
    /// Weight of the IoU improvement term.
    pub w_iou: f32,
    /// T of the time penalty, in steps.
    pub time_horizon: f32,
    /// Every reward part, terminal ones included, is multiplied by this.
    pub reward_scale: f32,
    /// Terminal reward on success (before scaling).
    pub success: f32,
    /// Terminal reward on collision (before scaling).
    pub collision: f32,
    /// Terminal reward when every action is invalid (before scaling).
    pub stuck: f32,
    /// Terminal reward on timeout (before scaling).
    pub timeout: f32,
    /// IoU(robot, target) at or above this is a success.
    pub success_iou: f32,
    /// Weight of the prefer-forward term: -w_reverse per metre the centre drives against
    /// the heading (issue #42; not the paper's reward, 0 gives SPEC's). A config file
    /// written before it existed reads this default.
    pub w_reverse: f32,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            w_time: 1.0,
            w_dist: 5.0,
            w_iou: 10.0,
            time_horizon: 2000.0,
            reward_scale: 0.1,
            success: 50.0,
            collision: -50.0,
            stuck: -50.0,
            timeout: -1.0,
            success_iou: 0.6,
            w_reverse: 0.0,
        }
    }
}

/// Episode limits (SPEC section 7).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EpisodeConfig {
    /// Steps before the episode is truncated.
    pub max_steps: u32,
}

impl Default for EpisodeConfig {
    fn default() -> Self {
        Self { max_steps: 400 }
    }
}

/// Everything the simulator needs: the sections `[robot]` .. `[episode]` of the config file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SimConfig {
    pub robot: RobotConfig,
    pub lidar: LidarConfig,
    pub actions: ActionsConfig,
    pub mask: MaskConfig,
    pub observation: ObservationConfig,
    pub reward: RewardConfig,
    pub episode: EpisodeConfig,
}

/// The scenario generator, classifier and fixed sets (SPEC section 9). The feature
/// thresholds that follow from the robot (narrow exit: between the robot's width and its
/// circumscribed diameter; false gaps: narrower than the robot) are taken from `[robot]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScenarioConfig {
    /// Seed of the fixed sets; the same seed gives byte-identical files.
    pub seed: u64,
    /// Scenarios in the training set, spread evenly over the five categories.
    pub train: usize,
    /// Scenarios in the test set, spread evenly over the five categories.
    pub test: usize,
    /// Constrained space (C): an obstacle within this of the footprint at the start, metres.
    pub constrained_distance: f32,
    /// Long corridor (L): shortest escape route longer than this, metres.
    pub long_route: f32,
    /// Sparse obstacles (S): at least this many false gaps.
    pub sparse_min_gaps: u32,
    /// False gaps are counted within this distance of the start, metres.
    pub sparse_radius: f32,
    /// Gaps narrower than this are closed walls, not false exits, metres.
    pub sparse_min_gap: f32,
    /// Cell size of the classifier's clearance grid, metres.
    pub grid_cell: f32,
    /// The exit width is measured outside this radius around the start and the target,
    /// metres, so that a tight start is not taken for a narrow exit.
    pub exit_ignore_radius: f32,
    /// Generation attempts per scenario until the classifier agrees with the category.
    pub max_attempts: u32,
}

impl Default for ScenarioConfig {
    fn default() -> Self {
        Self {
            seed: 2025,
            train: 1800,
            test: 360,
            constrained_distance: 0.05,
            long_route: 4.0,
            sparse_min_gaps: 2,
            sparse_radius: 2.0,
            sparse_min_gap: 0.05,
            grid_cell: 0.02,
            exit_ignore_radius: 0.35,
            max_attempts: 50,
        }
    }
}

impl ScenarioConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive("scenarios.constrained_distance", self.constrained_distance)?;
        positive("scenarios.long_route", self.long_route)?;
        positive("scenarios.sparse_radius", self.sparse_radius)?;
        non_negative("scenarios.sparse_min_gap", self.sparse_min_gap)?;
        positive("scenarios.grid_cell", self.grid_cell)?;
        if self.grid_cell > 0.1 {
            return Err(err(
                "scenarios.grid_cell",
                format!("must be at most 0.1 m (got {})", self.grid_cell),
            ));
        }
        non_negative("scenarios.exit_ignore_radius", self.exit_ignore_radius)?;
        if self.max_attempts == 0 {
            return Err(err("scenarios.max_attempts", "must be at least 1 (got 0)"));
        }
        for (name, n) in [("scenarios.train", self.train), ("scenarios.test", self.test)] {
            if n % 5 != 0 || n > 1_000_000 {
                return Err(err(
                    name,
                    format!("must be a multiple of 5 (one share per category), at most 1,000,000 (got {n})"),
                ));
            }
        }
        Ok(())
    }
}

/// `[families]`: the scene families `escape train` draws from besides the corridors of the
/// fixed training set, and the out-of-distribution suite (see
/// [`crate::scenario::families`]). A weight is the share of training episodes drawn from
/// that family (weights need not sum to 1; 0 leaves a family out).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FamiliesConfig {
    /// Seed of the training pool and of the suite (they never share a scene).
    pub seed: u64,
    /// Scenes generated for each walk-first training family with a weight above 0.
    pub per_family: usize,
    /// Scenes per family in the out-of-distribution suite (`escape scenarios suite`).
    pub suite_per_family: usize,
    pub corridor: f64,
    pub room: f64,
    pub clutter: f64,
    pub pocket: f64,
    pub deadend: f64,
    pub ring: f64,
    pub mix: f64,
    pub partition: f64,
    pub dining: f64,
    /// `dining` packed tight (issue #24's kitchen). A config file written before this family
    /// existed reads it as this default.
    pub chairs: f64,
    /// Dead-end slots to reverse or turn out of (issue #42). A config file written before
    /// this family existed reads it as this default.
    pub slot: f64,
}

impl Default for FamiliesConfig {
    fn default() -> Self {
        Self {
            seed: 2026,
            per_family: 300,
            suite_per_family: 40,
            corridor: 0.3,
            room: 0.15,
            clutter: 0.1,
            pocket: 0.15,
            deadend: 0.1,
            ring: 0.1,
            mix: 0.1,
            partition: 0.1,
            dining: 0.1,
            chairs: 0.1,
            slot: 0.1,
        }
    }
}

impl FamiliesConfig {
    /// The weight of each training family, in [`crate::scenario::family::Family::TRAINING`] order.
    pub fn weights(&self) -> [(crate::scenario::family::Family, f64); 11] {
        use crate::scenario::family::Family::*;
        [
            (Corridor, self.corridor),
            (Room, self.room),
            (Clutter, self.clutter),
            (Pocket, self.pocket),
            (DeadEnd, self.deadend),
            (Ring, self.ring),
            (Mix, self.mix),
            (Partition, self.partition),
            (Dining, self.dining),
            (Chairs, self.chairs),
            (Slot, self.slot),
        ]
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        for (f, w) in self.weights() {
            if !(w.is_finite() && w >= 0.0) {
                return Err(err(
                    &format!("families.{}", f.as_str()),
                    format!("must be a finite weight >= 0 (got {w})"),
                ));
            }
        }
        if self.weights().iter().all(|(_, w)| *w == 0.0) {
            return Err(err("families", "every weight is 0: nothing to train on"));
        }
        for (name, n) in
            [("families.per_family", self.per_family), ("families.suite_per_family", self.suite_per_family)]
        {
            if n == 0 || n > 100_000 {
                return Err(err(name, format!("must be between 1 and 100,000 (got {n})")));
            }
        }
        Ok(())
    }
}

/// More beams than this is certainly a typo (a real 2D lidar has at most a few thousand).
pub const MAX_BEAMS: usize = 16_384;
/// More sub-steps than this makes the mask table needlessly large.
pub const MAX_SUBSTEPS: usize = 1_000;

impl SimConfig {
    /// Checks every field; the first impossible one is named in the error.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let r = &self.robot;
        positive("robot.length", r.length)?;
        positive("robot.width", r.width)?;
        let d = RobotConfig::default();
        let rectangle_set = r.length != d.length || r.width != d.width;
        if let Some(radius) = r.robot_radius {
            positive("robot.robot_radius", radius)?;
            if r.footprint.is_some() {
                return Err(err("robot.robot_radius", "give robot_radius or footprint, not both"));
            }
        }
        if let Some(points) = &r.footprint
            && let Some(why) = crate::robot::polygon_error(points)
        {
            return Err(err("robot.footprint", why));
        }
        if rectangle_set && (r.robot_radius.is_some() || r.footprint.is_some()) {
            let other = if r.robot_radius.is_some() { "robot_radius" } else { "footprint" };
            return Err(err(
                &format!("robot.{other}"),
                format!(
                    "is set beside robot.length / robot.width ({} x {}): give one footprint (the rectangle, robot_radius or footprint)",
                    r.length, r.width
                ),
            ));
        }
        positive("robot.v_max", r.v_max)?;
        positive("robot.w_max", r.w_max)?;
        for (i, axis) in [(0, "x"), (2, "theta")] {
            positive(&format!("robot.max_accel[{i}] ({axis})"), r.max_accel[i])?;
            let d = r.max_decel[i];
            if !(d.is_finite() && d < 0.0) {
                return Err(err(
                    &format!("robot.max_decel[{i}] ({axis})"),
                    format!("must be a finite number < 0, as Nav2 writes decelerations (got {d})"),
                ));
            }
        }
        finite("robot.max_accel[1] (y)", r.max_accel[1])?;
        finite("robot.max_decel[1] (y)", r.max_decel[1])?;

        let l = &self.lidar;
        if l.beams == 0 || l.beams > MAX_BEAMS {
            return Err(err("lidar.beams", format!("must be in 1..={MAX_BEAMS} (got {})", l.beams)));
        }
        non_negative("lidar.range_min", l.range_min)?;
        positive("lidar.range_max", l.range_max)?;
        if l.range_max <= l.range_min {
            return Err(err(
                "lidar.range_max",
                format!("must be larger than lidar.range_min ({} <= {})", l.range_max, l.range_min),
            ));
        }
        non_negative("lidar.noise_sigma", l.noise_sigma)?;
        non_negative("lidar.sigma_near", l.sigma_near)?;
        non_negative("lidar.near_range", l.near_range)?;
        non_negative("lidar.sigma_rel", l.sigma_rel)?;
        if l.sigma_rel > 0.5 {
            return Err(err(
                "lidar.sigma_rel",
                format!("must be at most 0.5, a fraction of the range (got {})", l.sigma_rel),
            ));
        }
        if !(l.dropout >= 0.0 && l.dropout < 1.0) {
            return Err(err("lidar.dropout", format!("must be in [0, 1) (got {})", l.dropout)));
        }
        if !(l.scan_time >= 0.0 && l.scan_time <= 1.0) {
            return Err(err(
                "lidar.scan_time",
                format!("must be in [0, 1] seconds a turn (got {}; 0 = every beam at once)", l.scan_time),
            ));
        }
        if !(l.mixed_pixels >= 0.0 && l.mixed_pixels <= 1.0) {
            return Err(err("lidar.mixed_pixels", format!("must be in [0, 1] (got {})", l.mixed_pixels)));
        }
        if !(l.fov_deg.is_finite() && l.fov_deg > 0.0 && l.fov_deg <= 360.0) {
            return Err(err("lidar.fov_deg", format!("must be in (0, 360] degrees (got {})", l.fov_deg)));
        }
        for (i, name) in ["x", "y", "yaw"].iter().enumerate() {
            finite(&format!("lidar.mount[{i}] ({name})"), l.mount[i])?;
        }
        let body = crate::robot::Footprint::from_config(r);
        if !body.contains(glam::Vec2::new(l.mount[0], l.mount[1]), -1e-4) {
            return Err(err(
                "lidar.mount",
                format!("({}, {}) must be on the robot, inside its footprint", l.mount[0], l.mount[1]),
            ));
        }
        if l.profile != LidarProfile::Custom
            && let Some(field) = l.noise_fields_set().first()
        {
            return Err(err(
                &format!("lidar.{field}"),
                format!(
                    "is set by lidar.profile = \"{}\"; leave it out, or use profile = \"custom\" to set every noise field yourself",
                    l.profile.as_str()
                ),
            ));
        }

        let a = &self.actions;
        positive("actions.radius_base", a.radius_base)?;
        if !(a.radius_growth.is_finite() && a.radius_growth > 1.0) {
            return Err(err(
                "actions.radius_growth",
                format!("must be a finite number > 1 (got {})", a.radius_growth),
            ));
        }
        if a.radius_count == 0 || a.radius_count > 32 {
            return Err(err("actions.radius_count", format!("must be in 1..=32 (got {})", a.radius_count)));
        }
        let r_last = a.radius_base * a.radius_growth.powi(a.radius_count as i32 - 1);
        if !r_last.is_finite() {
            return Err(err(
                "actions.radius_growth",
                format!("makes the largest radius overflow (radius_count {})", a.radius_count),
            ));
        }
        positive("actions.dt", a.dt)?;
        if a.substeps == 0 || a.substeps > MAX_SUBSTEPS {
            return Err(err(
                "actions.substeps",
                format!("must be in 1..={MAX_SUBSTEPS} (got {})", a.substeps),
            ));
        }

        non_negative("mask.margin", self.mask.margin)?;
        let m = self.mask.median;
        if m == 0 || m > 15 || m.is_multiple_of(2) {
            return Err(err("mask.median", format!("must be odd, from 1 (off) to 15 beams (got {m})")));
        }
        let m = self.mask.erode;
        if m == 0 || m > 15 || m.is_multiple_of(2) {
            return Err(err("mask.erode", format!("must be odd, from 1 (off) to 15 beams (got {m})")));
        }
        non_negative("mask.noise_k", self.mask.noise_k)?;
        if self.mask.fuse == 0 || self.mask.fuse > 64 {
            return Err(err(
                "mask.fuse",
                format!("must be from 1 (off) to 64 scans (got {})", self.mask.fuse),
            ));
        }

        let o = &self.observation;
        positive("observation.distance_scale", o.distance_scale)?;
        non_negative("observation.target_noise_xy", o.target_noise_xy)?;
        non_negative("observation.target_noise_theta", o.target_noise_theta)?;

        let w = &self.reward;
        for (name, v) in [
            ("reward.w_time", w.w_time),
            ("reward.w_dist", w.w_dist),
            ("reward.w_iou", w.w_iou),
            ("reward.success", w.success),
            ("reward.collision", w.collision),
            ("reward.stuck", w.stuck),
            ("reward.timeout", w.timeout),
        ] {
            finite(name, v)?;
        }
        positive("reward.time_horizon", w.time_horizon)?;
        positive("reward.reward_scale", w.reward_scale)?;
        if !(w.success_iou > 0.0 && w.success_iou <= 1.0) {
            return Err(err("reward.success_iou", format!("must be in (0, 1] (got {})", w.success_iou)));
        }

        if self.episode.max_steps == 0 {
            return Err(err("episode.max_steps", "must be at least 1 (got 0)"));
        }
        Ok(())
    }

    /// The robot footprint's circumscribed radius, metres.
    pub fn circumscribed_radius(&self) -> f32 {
        self.robot.circumscribed_radius()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid() {
        SimConfig::default().validate().unwrap();
        assert!((SimConfig::default().circumscribed_radius() - 0.2475).abs() < 1e-3);
    }

    #[test]
    fn a_footprint_is_read_as_nav2_writes_it() {
        let round: SimConfig = toml::from_str("[robot]\nrobot_radius = 0.17\n").unwrap();
        round.validate().unwrap();
        assert_eq!(crate::robot::Footprint::from_config(&round.robot).kind(), "circle");
        assert!((round.circumscribed_radius() - 0.17).abs() < 1e-6);
        // Nav2's string form and TOML's array form are the same polygon.
        let text: SimConfig = toml::from_str(
            "[robot]\nfootprint = \"[[0.2, 0.15], [0.2, -0.15], [-0.15, -0.15], [-0.15, 0.15]]\"\n",
        )
        .unwrap();
        let array: SimConfig = toml::from_str(
            "[robot]\nfootprint = [[0.2, 0.15], [0.2, -0.15], [-0.15, -0.15], [-0.15, 0.15]]\n",
        )
        .unwrap();
        text.validate().unwrap();
        assert_eq!(text, array);
        assert_eq!(crate::robot::Footprint::from_config(&text.robot).kind(), "polygon");
        let bad = toml::from_str::<SimConfig>("[robot]\nfootprint = \"[[0.2, 0.15], oops]\"\n").unwrap_err();
        assert!(bad.to_string().contains("robot.footprint"), "{bad}");
        // Unset, they are not written: a default config reads as it did.
        let written = toml::to_string(&SimConfig::default()).unwrap();
        assert!(!written.contains("robot_radius") && !written.contains("footprint"), "{written}");
    }

    #[test]
    fn impossible_values_name_their_field() {
        type Spoil = Box<dyn Fn(&mut SimConfig)>;
        let cases: Vec<(&str, Spoil)> = vec![
            ("robot.width", Box::new(|c| c.robot.width = -0.35)),
            ("robot.length", Box::new(|c| c.robot.length = f32::NAN)),
            ("robot.v_max", Box::new(|c| c.robot.v_max = 0.0)),
            ("lidar.beams", Box::new(|c| c.lidar.beams = 0)),
            ("lidar.range_max", Box::new(|c| c.lidar.range_max = 0.01)),
            ("lidar.noise_sigma", Box::new(|c| c.lidar.noise_sigma = f32::INFINITY)),
            ("lidar.dropout", Box::new(|c| c.lidar.dropout = 1.0)),
            ("lidar.scan_time", Box::new(|c| c.lidar.scan_time = f32::NAN)),
            ("lidar.mixed_pixels", Box::new(|c| c.lidar.mixed_pixels = 1.5)),
            ("actions.radius_growth", Box::new(|c| c.actions.radius_growth = 1.0)),
            ("actions.substeps", Box::new(|c| c.actions.substeps = 0)),
            ("actions.dt", Box::new(|c| c.actions.dt = f32::NAN)),
            ("mask.margin", Box::new(|c| c.mask.margin = -0.01)),
            ("observation.distance_scale", Box::new(|c| c.observation.distance_scale = 0.0)),
            ("reward.success_iou", Box::new(|c| c.reward.success_iou = 1.5)),
            ("reward.w_iou", Box::new(|c| c.reward.w_iou = f32::NAN)),
            ("episode.max_steps", Box::new(|c| c.episode.max_steps = 0)),
            ("robot.robot_radius", Box::new(|c| c.robot.robot_radius = Some(-0.1))),
            ("robot.robot_radius", Box::new(|c| c.robot.robot_radius = Some(f32::NAN))),
            (
                "robot.robot_radius",
                Box::new(|c| {
                    c.robot.robot_radius = Some(0.17);
                    c.robot.length = 0.4;
                }),
            ),
            (
                "robot.robot_radius",
                Box::new(|c| {
                    c.robot.robot_radius = Some(0.17);
                    c.robot.footprint = Some(vec![[0.1, 0.1], [-0.1, 0.1], [-0.1, -0.1]]);
                }),
            ),
            (
                "robot.footprint",
                Box::new(|c| c.robot.footprint = Some(vec![[0.3, 0.3], [0.4, 0.3], [0.4, 0.4]])),
            ),
            (
                "lidar.mount",
                Box::new(|c| {
                    c.robot.robot_radius = Some(0.17);
                    c.lidar.mount = [0.13, 0.13, 0.0];
                }),
            ),
            (
                "lidar.scan_time",
                Box::new(|c| {
                    c.lidar.profile = LidarProfile::Lds02;
                    c.lidar.scan_time = 0.1;
                }),
            ),
            (
                "lidar.mixed_pixels",
                Box::new(|c| {
                    c.lidar.profile = LidarProfile::Hokuyo;
                    c.lidar.mixed_pixels = 0.1;
                }),
            ),
        ];
        for (field, spoil) in cases {
            let mut c = SimConfig::default();
            spoil(&mut c);
            let e = c.validate().expect_err(field);
            assert_eq!(e.field, field, "{e}");
            assert!(e.to_string().contains(field));
        }
    }
}
