//! The node: scan, odometry and goal in; one Twist and one status per control interval out.
//!
//! [`Controller`] is the node without the bus (messages in, a decision out), so every rule
//! here is tested without DDS; [`run_node`] wires it to the topics.

use crate::msgs::{self, LaserScan, Odometry, PoseStamped, StringMsg, Twist};
use crate::{BusArgs, default_qos, param, topic};
use anyhow::{Result, bail};
use escape_config::Config;
use escape_proto::v1 as pb;
use escape_serve::{ServeMode, Server};
use escape_sim::robot::Footprint;
use futures::StreamExt;
use serde::Serialize;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

#[derive(clap::Args, Debug, Clone)]
pub struct NodeArgs {
    /// Actor weights (an `actor.weights` file or a run folder), reloaded when the file
    /// changes. Default: the shipped checkpoint embedded in the binary, as `escape serve`.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Method the weights were trained with, when no run config.toml is beside them.
    #[arg(long, default_value = "ours")]
    pub method: escape_policy::Method,
    /// `sample` draws from the policy (the mode that evaluates best), `greedy` takes its most
    /// probable action — what `escape serve --mode` means.
    #[arg(long, value_enum, default_value_t = ServeMode::Sample)]
    pub mode: ServeMode,
    /// Sampling temperature (as `escape serve --temperature`).
    #[arg(long, default_value_t = escape_serve::DEFAULT_TEMPERATURE)]
    pub temperature: f32,
    /// A scan older than this (seconds since it was received) is stale: the node publishes a
    /// zero Twist until a fresh one comes.
    #[arg(long, default_value_t = 1.0)]
    pub scan_timeout: f64,
    /// Odometry older than this (seconds since received) is stale (zero Twist).
    #[arg(long, default_value_t = 1.0)]
    pub odom_timeout: f64,
    /// Simulated time (ROS's use_sim_time): the clock is the scans' header stamps. The node
    /// acts on each scan stamped at least one control interval after the last one it acted
    /// on, once odometry of that stamp (or later) has come, instead of on a wall-clock timer;
    /// nothing is stale. What `escape ros2 sim` drives.
    #[arg(long)]
    pub use_sim_time: bool,
    /// The node's name on the ROS graph.
    #[arg(long, default_value = "escape")]
    pub node_name: String,
    /// Seconds between checks of the weights file for a newer version (0 = never).
    #[arg(long, default_value_t = 2.0)]
    pub reload_every: f64,
    /// Publish the current command again this many times a second between decisions (0 =
    /// once per control interval), for base drivers that stop when no command has come for
    /// less than the interval (0.5 s). The status stays once per interval. Wall clock only.
    #[arg(long, default_value_t = 0.0)]
    pub repeat_hz: f64,
    /// Serve Prometheus metrics on this address (GET /metrics).
    #[arg(long)]
    pub metrics: Option<String>,
    /// Once the policy has reached the goal's position, turn in place (masked, so safely)
    /// until the heading is within this many radians of the goal's yaw (Nav2's default
    /// yaw_goal_tolerance is 0.25).
    #[arg(long, default_value_t = 0.25)]
    pub yaw_goal_tolerance: f64,
    /// Ignore the goal's yaw: the goal is reached when its position is (the status says so).
    #[arg(long)]
    pub ignore_goal_yaw: bool,
    /// The goal's position is reached within this distance, metres; 0 = when the robot's
    /// footprint covers the goal's with IoU >= reward.success_iou (the simulator's success,
    /// about 0.09 m at the goal's heading).
    #[arg(long, default_value_t = 0.0)]
    pub xy_goal_tolerance: f64,
    #[command(flatten)]
    pub safety: escape_serve::SafetyArgs,
    #[command(flatten)]
    pub bus: BusArgs,
}

impl NodeArgs {
    /// Applies `--ros-args` (remaps and parameters) and checks the values.
    pub fn resolve(mut self) -> Result<Self> {
        for (name, value) in self.bus.apply_ros_args()? {
            match name.as_str() {
                "use_sim_time" => self.use_sim_time = param(&name, &value)?,
                "scan_timeout" => self.scan_timeout = param(&name, &value)?,
                "odom_timeout" => self.odom_timeout = param(&name, &value)?,
                "temperature" => self.temperature = param(&name, &value)?,
                "repeat_hz" => self.repeat_hz = param(&name, &value)?,
                "hold_latency" => self.safety.hold_latency = param(&name, &value)?,
                "yaw_goal_tolerance" => self.yaw_goal_tolerance = param(&name, &value)?,
                "xy_goal_tolerance" => self.xy_goal_tolerance = param(&name, &value)?,
                "ignore_goal_yaw" => self.ignore_goal_yaw = param(&name, &value)?,
                "min_valid_fraction" => self.safety.min_valid_fraction = param(&name, &value)?,
                "min_beams" => self.safety.min_beams = param(&name, &value)?,
                "checkpoint" => self.checkpoint = Some(PathBuf::from(value)),
                "mode" => {
                    self.mode = <ServeMode as clap::ValueEnum>::from_str(&value, true)
                        .map_err(|e| anyhow::anyhow!("--ros-args -p mode:={value}: {e}"))?
                }
                _ => bail!(
                    "--ros-args -p {name}:={value}: not a parameter of this node (use_sim_time, scan_timeout, \
                     odom_timeout, temperature, repeat_hz, hold_latency, min_valid_fraction, min_beams, \
                     yaw_goal_tolerance, xy_goal_tolerance, ignore_goal_yaw, checkpoint, \
                     mode, odom_frame, base_frame, domain_id, scan_qos, odom_qos, goal_qos)"
                ),
            }
        }
        if !(self.repeat_hz.is_finite() && (0.0..=1000.0).contains(&self.repeat_hz)) {
            bail!("--repeat-hz {}: must be from 0 (off) to 1000", self.repeat_hz);
        }
        if self.repeat_hz > 0.0 && self.use_sim_time {
            bail!("--repeat-hz is for the wall clock: with --use-sim-time the node answers each scan once");
        }
        if !(self.yaw_goal_tolerance.is_finite() && self.yaw_goal_tolerance > 0.0) {
            bail!("--yaw-goal-tolerance {}: must be a positive number of radians", self.yaw_goal_tolerance);
        }
        if !(self.xy_goal_tolerance.is_finite() && self.xy_goal_tolerance >= 0.0) {
            bail!(
                "--xy-goal-tolerance {}: must be 0 (the footprint rule) or a positive distance",
                self.xy_goal_tolerance
            );
        }
        self.safety.validate()?;
        for (flag, v) in [("--scan-timeout", self.scan_timeout), ("--odom-timeout", self.odom_timeout)] {
            if !(v.is_finite() && v > 0.0) {
                bail!("{flag} {v}: must be a positive number of seconds");
            }
        }
        Ok(self)
    }
}

/// A pose in the plane, in some frame: metres and radians (REP 103).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Pose2 {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

impl Pose2 {
    fn of(p: &msgs::Pose) -> Option<Self> {
        let yaw = p.orientation.yaw()?;
        let (x, y) = (p.position.x, p.position.y);
        (x.is_finite() && y.is_finite()).then_some(Self { x, y, yaw })
    }

    /// `other` seen from this pose.
    pub fn relative(&self, other: &Pose2) -> Pose2 {
        let (dx, dy) = (other.x - self.x, other.y - self.y);
        let (s, c) = self.yaw.sin_cos();
        Pose2 { x: c * dx + s * dy, y: -s * dx + c * dy, yaw: wrap(other.yaw - self.yaw) }
    }

    /// `local` (in this pose's frame) in the frame this pose is in.
    pub fn compose(&self, local: &Pose2) -> Pose2 {
        let (s, c) = self.yaw.sin_cos();
        Pose2 {
            x: self.x + c * local.x - s * local.y,
            y: self.y + s * local.x + c * local.y,
            yaw: wrap(self.yaw + local.yaw),
        }
    }

    fn sim(&self) -> escape_sim::Pose {
        escape_sim::Pose::new(self.x as f32, self.y as f32, self.yaw as f32)
    }
}

fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let w = a.rem_euclid(t);
    if w > std::f64::consts::PI { w - t } else { w }
}

struct Received<T> {
    msg: T,
    stamp: f64,
    at: Instant,
}

/// What the node published for one control interval, as JSON on the status topic.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Status {
    /// Per control interval: acting, no_goal, no_scan, stale_scan, no_odom, stale_odom,
    /// refused (serve refused the scan or the target: `detail` names the field), blind (the
    /// scan cannot be driven on: `detail` says why), all_masked, aligning (at the goal's
    /// position, turning to its yaw), reached; between intervals (no Twist with them): new_goal
    /// when a goal is accepted, goal_refused when one is not; last: shutdown.
    pub state: &'static str,
    /// Why, for the states that have a reason (a refused input names its field).
    #[serde(skip_serializing_if = "String::is_empty")]
    pub detail: String,
    /// The action index driven (acting only).
    pub action: Option<u32>,
    pub linear_x: f64,
    pub angular_z: f64,
    /// Actions the mask forbids outright (of `actions`).
    pub masked: u32,
    pub actions: u32,
    pub weights_version: u64,
    /// Header stamp of the scan acted on.
    pub scan_stamp: Option<f64>,
    /// The goal in the odometry frame (x, y, yaw).
    pub goal: Option<Pose2>,
    /// Header stamp of the goal message in use (what a sender matches its goal by).
    pub goal_stamp: Option<f64>,
    /// The goal in the robot's frame, as the policy saw it.
    pub target: Option<Pose2>,
    /// Control intervals published since start.
    pub ticks: u64,
}

/// Counts of what the node did and refused (status topic, metrics, the exit line).
#[derive(Debug, Default)]
pub struct NodeCounters {
    pub ticks: AtomicU64,
    pub actions: AtomicU64,
    pub zero_twists: AtomicU64,
    pub scans: AtomicU64,
    pub odoms: AtomicU64,
    pub goals: AtomicU64,
    /// Intervals whose scan or target the policy endpoint refused (state `refused`).
    pub refused_inputs: AtomicU64,
    pub refused_odoms: AtomicU64,
    pub refused_goals: AtomicU64,
    pub stale: AtomicU64,
    pub all_masked: AtomicU64,
    /// Intervals whose scan was blind (state `blind`).
    pub blind: AtomicU64,
    /// Intervals spent turning to the goal's yaw (state `aligning`).
    pub aligning: AtomicU64,
    pub reached: AtomicU64,
    /// Sim time: acted on odometry older than the scan (it did not come in time).
    pub odom_behind: AtomicU64,
}

impl NodeCounters {
    pub fn snapshot(&self) -> Vec<(String, f64)> {
        let g = |c: &AtomicU64| c.load(Ordering::Relaxed) as f64;
        vec![
            ("ticks".into(), g(&self.ticks)),
            ("actions".into(), g(&self.actions)),
            ("zero_twists".into(), g(&self.zero_twists)),
            ("scans".into(), g(&self.scans)),
            ("odometry".into(), g(&self.odoms)),
            ("goals".into(), g(&self.goals)),
            ("refused_inputs".into(), g(&self.refused_inputs)),
            ("refused_odometry".into(), g(&self.refused_odoms)),
            ("refused_goals".into(), g(&self.refused_goals)),
            ("stale_inputs".into(), g(&self.stale)),
            ("all_masked".into(), g(&self.all_masked)),
            ("blind_scans".into(), g(&self.blind)),
            ("aligning".into(), g(&self.aligning)),
            ("goals_reached".into(), g(&self.reached)),
            ("odometry_behind".into(), g(&self.odom_behind)),
        ]
    }
}

/// The node's decisions, without the bus.
pub struct Controller {
    server: Arc<Server>,
    footprint: Footprint,
    success_iou: f32,
    /// None: the goal's yaw is ignored (--ignore-goal-yaw).
    yaw_tolerance: Option<f64>,
    /// 0: the footprint IoU rule.
    xy_tolerance: f64,
    dt: f64,
    odom_frame: String,
    base_frame: String,
    scan_timeout: Duration,
    odom_timeout: Duration,
    sim_time: bool,
    scan: Option<Received<LaserScan>>,
    odom: Option<Received<(Pose2, String)>>,
    goal: Option<Pose2>,
    goal_stamp: Option<f64>,
    reached: bool,
    /// Sim time: the stamp of the last scan acted on.
    last_acted: Option<f64>,
    /// The last Twist decided (what the base is executing: `ActRequest.previous_*`).
    last_cmd: Twist,
    seq: u64,
    pub counters: Arc<NodeCounters>,
}

/// How long a sim-time scan waits for the odometry of its stamp before the node acts on
/// the latest it has.
pub const ODOM_WAIT: Duration = Duration::from_millis(200);

impl Controller {
    pub fn new(server: Arc<Server>, config: &Config, args: &NodeArgs) -> Self {
        Self {
            server,
            footprint: Footprint::from_config(&config.robot),
            success_iou: config.reward.success_iou,
            yaw_tolerance: (!args.ignore_goal_yaw).then_some(args.yaw_goal_tolerance),
            xy_tolerance: args.xy_goal_tolerance,
            dt: config.actions.dt as f64,
            odom_frame: args.bus.odom_frame.clone(),
            base_frame: args.bus.base_frame.clone(),
            scan_timeout: Duration::from_secs_f64(args.scan_timeout),
            odom_timeout: Duration::from_secs_f64(args.odom_timeout),
            sim_time: args.use_sim_time,
            scan: None,
            odom: None,
            goal: None,
            goal_stamp: None,
            reached: false,
            last_acted: None,
            last_cmd: Twist::default(),
            seq: 0,
            counters: Arc::default(),
        }
    }

    /// The control interval, seconds (`actions.dt`).
    pub fn dt(&self) -> f64 {
        self.dt
    }

    pub fn on_scan(&mut self, scan: LaserScan, at: Instant) {
        self.counters.scans.fetch_add(1, Ordering::Relaxed);
        let stamp = scan.header.stamp.secs();
        self.scan = Some(Received { msg: scan, stamp, at });
    }

    pub fn on_odom(&mut self, odom: Odometry, at: Instant) -> Result<(), String> {
        self.counters.odoms.fetch_add(1, Ordering::Relaxed);
        let Some(pose) = Pose2::of(&odom.pose.pose) else {
            self.counters.refused_odoms.fetch_add(1, Ordering::Relaxed);
            return Err(format!("odometry pose {:?} is not finite or not a rotation", odom.pose.pose));
        };
        let stamp = odom.header.stamp.secs();
        self.odom = Some(Received { msg: (pose, odom.header.frame_id), stamp, at });
        Ok(())
    }

    /// A new goal: kept in the odometry frame. Stamped in the robot's frame, it is placed
    /// in the odometry frame at the robot's latest pose.
    pub fn on_goal(&mut self, goal: PoseStamped) -> Result<(), String> {
        self.counters.goals.fetch_add(1, Ordering::Relaxed);
        let refuse = |c: &NodeCounters, why: String| {
            c.refused_goals.fetch_add(1, Ordering::Relaxed);
            Err(why)
        };
        let Some(p) = Pose2::of(&goal.pose) else {
            return refuse(
                &self.counters,
                format!("goal pose {:?} is not finite or not a rotation", goal.pose),
            );
        };
        let frame = goal.header.frame_id.trim_start_matches('/');
        let odom_frame = self.odom.as_ref().map(|o| o.msg.1.trim_start_matches('/'));
        let in_odom = frame.is_empty() || frame == self.odom_frame || Some(frame) == odom_frame;
        let g = if in_odom {
            p
        } else if frame == self.base_frame {
            match &self.odom {
                Some(o) => o.msg.0.compose(&p),
                None => {
                    return refuse(
                        &self.counters,
                        format!("goal in {frame}: no odometry yet to place it in {}", self.odom_frame),
                    );
                }
            }
        } else {
            return refuse(
                &self.counters,
                format!(
                    "goal in frame '{frame}': this node has no TF; publish goals in '{}' or '{}' (or pass \
                     --odom-frame {frame} if the odometry is in it)",
                    self.odom_frame, self.base_frame
                ),
            );
        };
        self.goal = Some(g);
        self.goal_stamp = Some(goal.header.stamp.secs());
        self.reached = false;
        Ok(())
    }

    /// A goal, and the status that answers it at once — `new_goal` or `goal_refused` — so
    /// that its sender (RViz, a behaviour tree, `escape ros2 sim`) can match it by
    /// `goal_stamp`.
    fn answer_goal(&mut self, goal: PoseStamped, odom_frame: &str, throttle: &mut Throttle) -> Status {
        let stamp = goal.header.stamp.secs();
        match self.on_goal(goal) {
            Ok(()) => {
                if let Some(g) = self.goal {
                    tracing::info!("new goal: ({:.3}, {:.3}) yaw {:.3} in {odom_frame}", g.x, g.y, g.yaw);
                }
                self.status("new_goal", String::new())
            }
            Err(e) => {
                throttle.warn("goal", &e);
                let mut st = self.status("goal_refused", e);
                st.goal_stamp = Some(stamp);
                st
            }
        }
    }

    /// Sim time: whether a scan is waiting for its action (and its odometry is in, or has
    /// been waited for long enough).
    pub fn sim_due(&self, now: Instant) -> bool {
        let Some(s) = &self.scan else { return false };
        let next = self.last_acted.map_or(f64::NEG_INFINITY, |t| t + self.dt * 0.999);
        if s.stamp < next {
            return false;
        }
        let odom_in = self.odom.as_ref().is_some_and(|o| o.stamp >= s.stamp);
        odom_in || self.goal.is_none() || now.duration_since(s.at) >= ODOM_WAIT
    }

    /// The status of the node now, in `state`.
    pub fn status(&self, state: &'static str, detail: String) -> Status {
        Status {
            state,
            detail,
            action: None,
            linear_x: 0.0,
            angular_z: 0.0,
            masked: 0,
            actions: self.server.info().actions,
            weights_version: self.server.version(),
            scan_stamp: self.scan.as_ref().map(|s| s.stamp),
            goal: self.goal,
            goal_stamp: self.goal_stamp,
            target: None,
            ticks: self.counters.ticks.load(Ordering::Relaxed),
        }
    }

    /// One control interval: the Twist to publish and why.
    pub fn decide(&mut self, now: Instant) -> (Twist, Status) {
        let c = Arc::clone(&self.counters);
        c.ticks.fetch_add(1, Ordering::Relaxed);
        let (twist, status) = self.decide_inner(now);
        self.last_cmd = twist;
        if let Some(s) = &self.scan
            && self.sim_time
        {
            self.last_acted = Some(s.stamp);
        }
        match status.state {
            "acting" => c.actions.fetch_add(1, Ordering::Relaxed),
            "stale_scan" | "stale_odom" => c.stale.fetch_add(1, Ordering::Relaxed),
            "all_masked" => c.all_masked.fetch_add(1, Ordering::Relaxed),
            "blind" => c.blind.fetch_add(1, Ordering::Relaxed),
            "aligning" => c.aligning.fetch_add(1, Ordering::Relaxed),
            "refused" => c.refused_inputs.fetch_add(1, Ordering::Relaxed),
            _ => 0,
        };
        if twist.is_zero() {
            c.zero_twists.fetch_add(1, Ordering::Relaxed);
        }
        (twist, status)
    }

    fn decide_inner(&mut self, now: Instant) -> (Twist, Status) {
        let zero = Twist::default();
        let Some(goal) = self.goal else {
            return (
                zero,
                self.status("no_goal", format!("no goal yet on the goal topic (in {})", self.odom_frame)),
            );
        };
        let Some(scan) = &self.scan else { return (zero, self.status("no_scan", String::new())) };
        let age = now.saturating_duration_since(scan.at);
        if !self.sim_time && age > self.scan_timeout {
            let why = format!(
                "the last scan came {:.2} s ago (--scan-timeout {:?})",
                age.as_secs_f64(),
                self.scan_timeout
            );
            return (zero, self.status("stale_scan", why));
        }
        let Some(odom) = &self.odom else {
            return (zero, self.status("no_odom", "no odometry yet: the goal cannot be followed".into()));
        };
        let age = now.saturating_duration_since(odom.at);
        if !self.sim_time && age > self.odom_timeout {
            let why = format!("the last odometry came {:.2} s ago", age.as_secs_f64());
            return (zero, self.status("stale_odom", why));
        }
        if self.sim_time && odom.stamp < scan.stamp {
            self.counters.odom_behind.fetch_add(1, Ordering::Relaxed);
        }
        let robot = odom.msg.0;
        let target = robot.relative(&goal);
        let at_position = if self.xy_tolerance > 0.0 {
            target.x.hypot(target.y) <= self.xy_tolerance
        } else {
            self.footprint.iou(&robot.sim(), &goal.sim()) >= self.success_iou
        };
        if self.reached || at_position {
            match self.yaw_tolerance {
                Some(tol) if !self.reached && target.yaw.abs() > tol => {
                    // At the position, not yet at the heading: turn in place, masked.
                    let mut st =
                        self.status("aligning", format!("yaw error {:.3} rad (tolerance {tol})", target.yaw));
                    st.target = Some(target);
                    return match self.server.turn_in_place(&proto_scan(&scan.msg), target.yaw as f32) {
                        Err(e) => {
                            st.state = "refused";
                            st.detail = e.message().to_string();
                            (zero, st)
                        }
                        Ok(r) if r.blind => {
                            st.state = "blind";
                            st.detail = r.blind_reason;
                            (zero, st)
                        }
                        Ok(r) => {
                            st.masked = r.mask.iter().filter(|m| **m <= 0.0).count() as u32;
                            if r.all_masked {
                                st.detail += "; the turn is masked: waiting";
                                return (zero, st);
                            }
                            st.action = Some(r.action);
                            st.linear_x = r.linear_x as f64;
                            st.angular_z = r.angular_z as f64;
                            (Twist::new(r.linear_x as f64, r.angular_z as f64), st)
                        }
                    };
                }
                _ => {}
            }
            if !self.reached {
                self.counters.reached.fetch_add(1, Ordering::Relaxed);
                tracing::info!(
                    "goal reached at ({:.2}, {:.2}), yaw error {:.3} rad{}",
                    goal.x,
                    goal.y,
                    target.yaw,
                    if self.yaw_tolerance.is_none() { " (yaw ignored: --ignore-goal-yaw)" } else { "" }
                );
            }
            self.reached = true;
            let detail = match self.yaw_tolerance {
                Some(_) => "the robot is at the goal's position and heading; waiting for a new one",
                None => {
                    "the robot covers the goal's position (its yaw is ignored: --ignore-goal-yaw); waiting for a new one"
                }
            };
            let mut s = self.status("reached", detail.into());
            s.target = Some(target);
            return (zero, s);
        }
        self.seq += 1;
        let req = pb::ActRequest {
            scan: Some(proto_scan(&scan.msg)),
            target: Some(pb::Pose2D { x: target.x as f32, y: target.y as f32, theta: target.yaw as f32 }),
            stochastic: false,
            seq: self.seq,
            mode: pb::ActMode::Default as i32,
            previous_linear_x: self.last_cmd.linear.x as f32,
            previous_angular_z: self.last_cmd.angular.z as f32,
        };
        let mut st = self.status("acting", String::new());
        st.target = Some(target);
        match self.server.act(&req) {
            Err(e) => {
                st.state = "refused";
                st.detail = e.message().to_string();
                (zero, st)
            }
            Ok(r) => {
                st.masked = r.mask.iter().filter(|m| **m <= 0.0).count() as u32;
                st.weights_version = r.weights_version;
                if r.blind {
                    st.state = "blind";
                    st.detail = r.blind_reason;
                    return (zero, st);
                }
                if r.all_masked {
                    st.state = "all_masked";
                    st.detail = "every action is masked: the robot cannot move without touching".into();
                    return (zero, st);
                }
                st.action = Some(r.action);
                st.linear_x = r.linear_x as f64;
                st.angular_z = r.angular_z as f64;
                (Twist::new(r.linear_x as f64, r.angular_z as f64), st)
            }
        }
    }
}

/// A `sensor_msgs/LaserScan` as `escape serve`'s request carries it.
fn proto_scan(s: &LaserScan) -> pb::LaserScan {
    pb::LaserScan {
        angle_min: s.angle_min,
        angle_max: s.angle_max,
        angle_increment: s.angle_increment,
        range_min: s.range_min,
        range_max: s.range_max,
        ranges: s.ranges.clone(),
    }
}

/// Logs a refused message at most once a second per kind; the count is in the counters.
struct Throttle(std::collections::HashMap<&'static str, Instant>);

impl Throttle {
    fn warn(&mut self, kind: &'static str, msg: &str) {
        let now = Instant::now();
        if self.0.get(kind).is_none_or(|t| now.duration_since(*t) >= Duration::from_secs(1)) {
            self.0.insert(kind, now);
            tracing::warn!("{kind}: {msg}");
        }
    }
}

/// `escape ros2`: runs the node until SIGINT/SIGTERM.
pub fn run_node(args: NodeArgs, config: &Config) -> Result<()> {
    let args = args.resolve()?;
    escape_proto::service::init_logs_or(crate::LOG_FILTER);
    let server = Server::with_mode(
        config,
        args.method,
        args.checkpoint.as_deref(),
        args.mode,
        args.temperature,
        args.safety,
    )?;
    let rt = escape_proto::service::runtime()?;
    rt.block_on(node_loop(args, config, server))
}

async fn node_loop(args: NodeArgs, config: &Config, server: Arc<Server>) -> Result<()> {
    let bus = &args.bus;
    let mut node = bus.node(&args.node_name)?;
    let scan_t = topic(&mut node, &bus.scan_topic, msgs::laser_scan_type(), &bus.scan_qos.profile())?;
    let odom_t = topic(&mut node, &bus.odom_topic, msgs::odometry_type(), &bus.odom_qos.profile())?;
    let goal_t = topic(&mut node, &bus.goal_topic, msgs::pose_stamped_type(), &bus.goal_qos.profile())?;
    let cmd_t = topic(&mut node, &bus.cmd_vel_topic, msgs::twist_type(), &default_qos())?;
    let status_t = topic(&mut node, &bus.status_topic, msgs::string_type(), &default_qos())?;
    let err = |what: &str, e: String| anyhow::anyhow!("{what}: {e}");
    let scans =
        node.create_subscription::<LaserScan>(&scan_t, None).map_err(|e| err("scan", format!("{e:?}")))?;
    let odoms =
        node.create_subscription::<Odometry>(&odom_t, None).map_err(|e| err("odom", format!("{e:?}")))?;
    let goals =
        node.create_subscription::<PoseStamped>(&goal_t, None).map_err(|e| err("goal", format!("{e:?}")))?;
    let cmd = node.create_publisher::<Twist>(&cmd_t, None).map_err(|e| err("cmd_vel", format!("{e:?}")))?;
    let status =
        node.create_publisher::<StringMsg>(&status_t, None).map_err(|e| err("status", format!("{e:?}")))?;

    let mut ctl = Controller::new(Arc::clone(&server), config, &args);
    let counters = Arc::clone(&ctl.counters);
    let shutdown = escape_proto::service::Shutdown::new();
    shutdown.on_signals();
    let metrics = {
        let (server, counters) = (Arc::clone(&server), Arc::clone(&counters));
        let f: escape_proto::service::CounterFn = Arc::new(move || {
            let mut v = counters.snapshot();
            v.extend(server.counters());
            v
        });
        escape_proto::service::metrics_flag(args.metrics.as_deref(), "ros2", f, shutdown.clone())
            .await
            .map_err(anyhow::Error::msg)?
    };
    let info = server.info();
    tracing::info!(
        "escape ros2 on domain {}: {} ({:?} QoS) + {} + {} -> {} at one action per {:.2} s ({}), status on {}; \
         weights {} version {}{}",
        bus.domain_id,
        bus.scan_topic,
        bus.scan_qos,
        bus.odom_topic,
        bus.goal_topic,
        bus.cmd_vel_topic,
        ctl.dt(),
        if args.use_sim_time { "sim time: on scan stamps" } else { "wall clock" },
        bus.status_topic,
        info.checkpoint,
        info.weights_version,
        metrics.map(|a| format!("; metrics on http://{a}/metrics")).unwrap_or_default()
    );

    let mut control = tokio::time::interval(Duration::from_secs_f64(ctl.dt()));
    control.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    // Sim time: a short poll for a scan that waited its ODOM_WAIT out.
    let mut poll = tokio::time::interval(Duration::from_millis(20));
    let mut reload = tokio::time::interval(Duration::from_secs_f64(args.reload_every.max(0.05)));
    let mut repeat = tokio::time::interval(Duration::from_secs_f64(1.0 / args.repeat_hz.max(1e-3)));
    repeat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut current = Twist::default();
    let mut throttle = Throttle(Default::default());
    let publish_status = |st: &Status, throttle: &mut Throttle| {
        let data = serde_json::to_string(st).unwrap_or_default();
        if let Err(e) = status.publish(StringMsg { data }) {
            throttle.warn("status", &format!("publishing: {e:?}"));
        }
    };
    let publish = |twist: Twist, st: &Status, throttle: &mut Throttle| {
        if let Err(e) = cmd.publish(twist) {
            throttle.warn("cmd_vel", &format!("publishing: {e:?}"));
        }
        publish_status(st, throttle);
    };
    let mut last_state = "";
    {
        let mut scan_s = std::pin::pin!(scans.async_stream());
        let mut odom_s = std::pin::pin!(odoms.async_stream());
        let mut goal_s = std::pin::pin!(goals.async_stream());
        loop {
            let mut tick = false;
            tokio::select! {
                _ = shutdown.wait() => break,
                m = scan_s.next() => match m {
                    Some(Ok((scan, _))) => { ctl.on_scan(scan, Instant::now()); tick = args.use_sim_time; }
                    Some(Err(e)) => throttle.warn("scan", &format!("undecodable: {e:?}")),
                    None => bail!("the scan subscription ended"),
                },
                m = odom_s.next() => match m {
                    Some(Ok((odom, _))) => match ctl.on_odom(odom, Instant::now()) {
                        Ok(()) => tick = args.use_sim_time,
                        Err(e) => throttle.warn("odom", &e),
                    },
                    Some(Err(e)) => throttle.warn("odom", &format!("undecodable: {e:?}")),
                    None => bail!("the odometry subscription ended"),
                },
                m = goal_s.next() => match m {
                    Some(Ok((goal, _))) => {
                        let st = ctl.answer_goal(goal, &bus.odom_frame, &mut throttle);
                        publish_status(&st, &mut throttle);
                    }
                    Some(Err(e)) => throttle.warn("goal", &format!("undecodable: {e:?}")),
                    None => bail!("the goal subscription ended"),
                },
                _ = control.tick(), if !args.use_sim_time => tick = true,
                _ = poll.tick(), if args.use_sim_time => tick = true,
                _ = reload.tick(), if args.reload_every > 0.0 => server.reload_if_changed(),
                _ = repeat.tick(), if args.repeat_hz > 0.0 => {
                    if let Err(e) = cmd.publish(current) {
                        throttle.warn("cmd_vel", &format!("publishing: {e:?}"));
                    }
                }
            }
            let now = Instant::now();
            if tick && (!args.use_sim_time || ctl.sim_due(now)) {
                let (twist, st) = ctl.decide(now);
                if st.state != last_state {
                    if st.detail.is_empty() {
                        tracing::info!("state: {}", st.state);
                    } else {
                        tracing::info!("state: {} ({})", st.state, st.detail);
                    }
                    last_state = st.state;
                }
                publish(twist, &st, &mut throttle);
                current = twist;
                repeat.reset();
            }
        }
    }
    // Stop the robot: a zero Twist (twice, for a best-effort reader), and say why.
    let mut st = ctl.status("shutdown", "the node is stopping".into());
    st.ticks = counters.ticks.load(Ordering::Relaxed);
    for _ in 0..2 {
        publish(Twist::default(), &st, &mut throttle);
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let summary: Vec<String> =
        counters.snapshot().into_iter().filter(|(_, v)| *v > 0.0).map(|(k, v)| format!("{k} {v}")).collect();
    tracing::info!("stopped: {}", summary.join(", "));
    // The readers and writers before the participant they belong to.
    drop((cmd, status, scans, odoms, goals));
    drop(node);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        node: NodeArgs,
    }

    fn controller(extra: &[&str]) -> Controller {
        let config = Config::load(None, &[]).unwrap();
        let args = Cli::try_parse_from(std::iter::once("x").chain(extra.iter().copied())).unwrap().node;
        let args = args.resolve().unwrap();
        Controller::new(shared_server(), &config, &args)
    }

    fn pose(x: f64, y: f64, yaw: f64) -> msgs::Pose {
        msgs::Pose { position: msgs::Vector3 { x, y, z: 0.0 }, orientation: msgs::Quaternion::from_yaw(yaw) }
    }

    fn odom(x: f64, y: f64, yaw: f64, t: f64) -> Odometry {
        Odometry {
            header: msgs::Header { stamp: msgs::Time::from_secs(t), frame_id: "odom".into() },
            child_frame_id: "base_link".into(),
            pose: msgs::PoseWithCovariance { pose: pose(x, y, yaw), ..Default::default() },
            ..Default::default()
        }
    }

    fn goal(frame: &str, x: f64, y: f64, yaw: f64) -> PoseStamped {
        PoseStamped {
            header: msgs::Header { frame_id: frame.into(), ..Default::default() },
            pose: pose(x, y, yaw),
        }
    }

    fn scan(range: f32, t: f64) -> LaserScan {
        let n = 360;
        LaserScan {
            header: msgs::Header { stamp: msgs::Time::from_secs(t), frame_id: "base_scan".into() },
            angle_min: -std::f32::consts::PI,
            angle_max: std::f32::consts::PI,
            angle_increment: std::f32::consts::TAU / n as f32,
            range_min: 0.05,
            range_max: 8.0,
            ranges: vec![range; n],
            ..Default::default()
        }
    }

    fn shared_server() -> Arc<Server> {
        static SERVER: std::sync::OnceLock<Arc<Server>> = std::sync::OnceLock::new();
        let config = Config::load(None, &[]).unwrap();
        Arc::clone(SERVER.get_or_init(|| {
            Server::with_mode(
                &config,
                escape_policy::Method::Ours,
                None,
                ServeMode::Greedy,
                1.0,
                Default::default(),
            )
            .unwrap()
        }))
    }

    /// Mostly plausible values, one in 31 anything at all (NaN, infinities, extremes).
    fn f32s(plausible: std::ops::Range<f32>) -> impl proptest::strategy::Strategy<Value = f32> {
        proptest::prop_oneof![30 => plausible, 1 => proptest::num::f32::ANY]
    }
    fn f64s() -> impl proptest::strategy::Strategy<Value = f64> {
        proptest::prop_oneof![30 => -3.0f64..3.0, 1 => proptest::num::f64::ANY]
    }

    /// Whatever arrives, the node answers: a finite Twist, zero unless it is acting, and a
    /// status that serialises. And it does act in a good share of the cases (the property
    /// is not vacuous).
    #[test]
    fn no_message_makes_the_node_panic_or_drive_when_it_should_not() {
        use proptest::test_runner::{Config as Cases, TestCaseError, TestRunner};
        let config = Config::load(None, &[]).unwrap();
        let acted = AtomicU64::new(0);
        // Half the scans cover the whole turn with plausible readings (a real lidar: the
        // node should act on those), the rest any beam count and increment (blind or all
        // masked where they leave the robot's surroundings unknown).
        let inputs = (
            (f32s(-4.0..4.0), f32s(-0.0175..0.0175), f32s(0.0..0.1), f32s(8.0..12.0)),
            proptest::collection::vec(f32s(0.6..8.0), 0..720),
            proptest::array::uniform6(f64s()),
            proptest::array::uniform6(f64s()),
            proptest::sample::select(vec!["odom", "base_link", "map", "", "/odom"]),
            proptest::bool::ANY,
            f64s(),
        );
        let cases = 300;
        let mut runner = TestRunner::new(Cases::with_cases(cases));
        runner
            .run(
                &inputs,
                |((angle_min, inc, range_min, range_max), ranges, odom, goal, frame, sim_time, stamp)| {
                    let mut flags = vec!["x"];
                    if sim_time {
                        flags.push("--use-sim-time");
                    }
                    let args = Cli::try_parse_from(flags).unwrap().node.resolve().unwrap();
                    let mut c = Controller::new(shared_server(), &config, &args);
                    let t = Instant::now();
                    let p = |v: [f64; 6]| msgs::Pose {
                        position: msgs::Vector3 { x: v[0], y: v[1], z: 0.0 },
                        orientation: msgs::Quaternion { x: v[2] * 1e-3, y: v[3] * 1e-3, z: v[4], w: v[5] },
                    };
                    let mut o = Odometry::default();
                    o.header.stamp = msgs::Time::from_secs(stamp);
                    o.header.frame_id = "odom".into();
                    o.pose.pose = p(odom);
                    let _ = c.on_odom(o, t);
                    let header = msgs::Header { frame_id: frame.into(), ..Default::default() };
                    let _ = c.on_goal(PoseStamped { header, pose: p(goal) });
                    let header =
                        msgs::Header { stamp: msgs::Time::from_secs(stamp), frame_id: String::new() };
                    let full_turn = sim_time == (ranges.len() % 2 == 0);
                    let inc = if full_turn && ranges.len() >= 180 {
                        std::f32::consts::TAU / ranges.len() as f32 * if inc < 0.0 { -1.0 } else { 1.0 }
                    } else {
                        inc
                    };
                    let scan = LaserScan {
                        header,
                        angle_min,
                        angle_increment: inc,
                        range_min,
                        range_max,
                        ranges,
                        ..Default::default()
                    };
                    c.on_scan(scan, t);
                    let _ = c.sim_due(t);
                    let (tw, st) = c.decide(t);
                    let all =
                        [tw.linear.x, tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y, tw.angular.z];
                    if !all.iter().all(|v| v.is_finite()) {
                        return Err(TestCaseError::fail(format!("{tw:?}")));
                    }
                    if st.state == "acting" || st.state == "aligning" {
                        acted.fetch_add(1, Ordering::Relaxed);
                    } else if !tw.is_zero() {
                        return Err(TestCaseError::fail(format!("{st:?} {tw:?}")));
                    }
                    serde_json::to_string(&st).map_err(|e| TestCaseError::fail(e.to_string()))?;
                    Ok(())
                },
            )
            .unwrap();
        let acted = acted.load(Ordering::Relaxed);
        assert!(acted * 10 >= cases as u64, "acted in only {acted} of {cases} cases");
    }

    #[test]
    fn bad_node_flags_are_named() {
        let resolve = |a: &[&str]| {
            Cli::try_parse_from(std::iter::once("x").chain(a.iter().copied())).unwrap().node.resolve()
        };
        let e = resolve(&["--repeat-hz", "5", "--use-sim-time"]).unwrap_err().to_string();
        assert!(e.contains("--repeat-hz is for the wall clock"), "{e}");
        let e = resolve(&["--repeat-hz=-1"]).unwrap_err().to_string();
        assert!(e.contains("--repeat-hz -1"), "{e}");
        let e = resolve(&["--scan-timeout", "0"]).unwrap_err().to_string();
        assert!(e.contains("--scan-timeout 0"), "{e}");
        let e = resolve(&["--ros-args", "-p", "speed:=3"]).unwrap_err().to_string();
        assert!(e.contains("not a parameter of this node"), "{e}");
        let e = resolve(&["--ros-args", "-p", "use_sim_time:=maybe"]).unwrap_err().to_string();
        assert!(e.contains("use_sim_time:=maybe"), "{e}");
        let ok = resolve(&["--ros-args", "-p", "repeat_hz:=10", "-p", "mode:=greedy"]).unwrap();
        assert_eq!((ok.repeat_hz, ok.mode), (10.0, ServeMode::Greedy));
    }

    #[test]
    fn poses_compose_and_relate() {
        let robot = Pose2 { x: 1.0, y: 1.0, yaw: std::f64::consts::FRAC_PI_2 };
        let goal = Pose2 { x: 1.0, y: 3.0, yaw: std::f64::consts::PI };
        let rel = robot.relative(&goal);
        assert!((rel.x - 2.0).abs() < 1e-12 && rel.y.abs() < 1e-12, "{rel:?}");
        assert!((rel.yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        let back = robot.compose(&rel);
        assert!((back.x - goal.x).abs() < 1e-12 && (back.y - goal.y).abs() < 1e-12);
        assert!((wrap(back.yaw) - wrap(goal.yaw)).abs() < 1e-12);
    }

    #[test]
    fn the_node_waits_with_zero_twists_until_it_can_act_then_acts_as_serve_does() {
        let mut c = controller(&[]);
        let t0 = Instant::now();
        let (tw, st) = c.decide(t0);
        assert!(tw.is_zero());
        assert_eq!(st.state, "no_goal");
        c.on_goal(goal("odom", 1.5, 0.5, 0.0)).unwrap();
        assert_eq!(c.decide(t0).1.state, "no_scan");
        c.on_scan(scan(3.0, 1.0), t0);
        assert_eq!(c.decide(t0).1.state, "no_odom");
        c.on_odom(odom(0.2, 0.1, 0.3, 1.0), t0).unwrap();
        let (tw, st) = c.decide(t0);
        assert_eq!(st.state, "acting", "{st:?}");
        assert!(!tw.is_zero());
        // The Twist is serve's answer for the same scan and the goal in the robot frame.
        let rel = Pose2 { x: 0.2, y: 0.1, yaw: 0.3 }.relative(&Pose2 { x: 1.5, y: 0.5, yaw: 0.0 });
        assert_eq!(st.target.map(|t| (t.x as f32, t.y as f32)), Some((rel.x as f32, rel.y as f32)));
        let s = scan(3.0, 1.0);
        let want = c
            .server
            .act(&pb::ActRequest {
                scan: Some(proto_scan(&s)),
                target: Some(pb::Pose2D { x: rel.x as f32, y: rel.y as f32, theta: rel.yaw as f32 }),
                ..Default::default()
            })
            .unwrap();
        assert_eq!((tw.linear.x, tw.angular.z), (want.linear_x as f64, want.angular_z as f64));
        assert_eq!(st.action, Some(want.action));
        // Stale inputs: zero.
        let later = t0 + Duration::from_millis(1500);
        let (tw, st) = c.decide(later);
        assert!(tw.is_zero());
        assert_eq!(st.state, "stale_scan");
        c.on_scan(scan(3.0, 2.5), later);
        assert_eq!(c.decide(later).1.state, "stale_odom");
        assert!(c.counters.stale.load(Ordering::Relaxed) >= 2);
    }

    /// REP 117: a scan of NaN, of zeros, of -1 or of one beam stops the robot with a
    /// `blind` state that says why, counted; a good scan afterwards acts again.
    #[test]
    fn blind_scans_stop_the_robot_and_say_why() {
        let mut c = controller(&[]);
        let t = Instant::now();
        c.on_goal(goal("odom", 2.0, 0.0, 0.0)).unwrap();
        c.on_odom(odom(0.0, 0.0, 0.0, 0.0), t).unwrap();
        for (what, value, beams) in
            [("NaN", f32::NAN, 360), ("zeros", 0.0, 360), ("-1", -1.0, 360), ("one beam", 2.0, 1)]
        {
            let mut s = scan(value, 0.0);
            s.ranges.truncate(beams);
            if beams == 1 {
                s.angle_max = s.angle_min;
            }
            c.on_scan(s, t);
            let (tw, st) = c.decide(t);
            assert!(tw.is_zero(), "{what}: {tw:?}");
            assert_eq!(st.state, "blind", "{what}: {st:?}");
            assert!(!st.detail.is_empty(), "{what}");
        }
        assert_eq!(c.counters.blind.load(Ordering::Relaxed), 4);
        // An angle_max that contradicts the increment: the readings' angles are unknown.
        let mut s = scan(3.0, 0.0);
        s.angle_max = 0.5;
        c.on_scan(s, t);
        let (tw, st) = c.decide(t);
        assert!(tw.is_zero() && st.state == "blind" && st.detail.contains("angle_max"), "{st:?}");
        c.on_scan(scan(3.0, 0.0), t);
        assert_eq!(c.decide(t).1.state, "acting");
    }

    /// At the goal's position the node turns in place to its yaw (masked, never past it),
    /// then reports reached; with --ignore-goal-yaw it reports reached at once and says so.
    #[test]
    fn the_goal_yaw_is_met_by_turning_in_place() {
        let mut c = controller(&[]);
        let t = Instant::now();
        // At the goal's position, 1.2 rad off its heading.
        c.on_goal(goal("odom", 0.0, 0.0, 1.2)).unwrap();
        c.on_odom(odom(0.0, 0.0, 0.0, 0.0), t).unwrap();
        c.on_scan(scan(3.0, 0.0), t);
        let (tw, st) = c.decide(t);
        assert_eq!(st.state, "aligning", "{st:?}");
        assert_eq!(st.action, Some(0), "turning left towards +1.2 rad");
        assert!(tw.linear.x == 0.0 && tw.angular.z > 0.0, "{tw:?}");
        // Held for the interval it turns no farther than the heading error.
        assert!(tw.angular.z * c.dt() <= 1.2 + 1e-6, "{tw:?}");
        // 0.1 rad off (within the default 0.25): reached.
        c.on_odom(odom(0.0, 0.0, 1.1, 0.5), t).unwrap();
        let (tw, st) = c.decide(t);
        assert!(tw.is_zero());
        assert_eq!(st.state, "reached", "{st:?}");
        // Near the heading the turn is slowed not to overshoot: 0.3 rad off with a tight tolerance.
        let mut c = controller(&["--yaw-goal-tolerance", "0.05"]);
        c.on_goal(goal("odom", 0.0, 0.0, -0.3)).unwrap();
        c.on_odom(odom(0.0, 0.0, 0.0, 0.0), t).unwrap();
        c.on_scan(scan(3.0, 0.0), t);
        let (tw, st) = c.decide(t);
        assert_eq!((st.state, st.action), ("aligning", Some(1)));
        assert!((tw.angular.z * c.dt() + 0.3).abs() < 1e-3, "turns exactly the 0.3 rad left: {tw:?}");
        // The yaw ignored: reached at the position, and the status says the yaw is ignored.
        let mut c = controller(&["--ignore-goal-yaw"]);
        c.on_goal(goal("odom", 0.0, 0.0, 1.2)).unwrap();
        c.on_odom(odom(0.0, 0.0, 0.0, 0.0), t).unwrap();
        c.on_scan(scan(3.0, 0.0), t);
        let (tw, st) = c.decide(t);
        assert!(tw.is_zero());
        assert_eq!(st.state, "reached");
        assert!(st.detail.contains("ignore-goal-yaw"), "{st:?}");
    }

    #[test]
    fn masked_scans_refused_inputs_and_reached_goals_give_zero() {
        let mut c = controller(&[]);
        let t = Instant::now();
        c.on_goal(goal("odom", 2.0, 0.0, 0.0)).unwrap();
        c.on_odom(odom(0.0, 0.0, 0.0, 0.0), t).unwrap();
        // A wall all around, closer than the robot's radius: every action masked.
        c.on_scan(scan(0.06, 0.0), t);
        let (tw, st) = c.decide(t);
        assert!(tw.is_zero());
        assert_eq!(st.state, "all_masked");
        assert_eq!(st.masked, st.actions);
        // A scan serve refuses: named.
        let mut bad = scan(2.0, 0.0);
        bad.angle_increment = 0.0;
        c.on_scan(bad, t);
        let (tw, st) = c.decide(t);
        assert!(tw.is_zero());
        assert_eq!(st.state, "refused");
        assert!(st.detail.contains("scan.angle_increment"), "{}", st.detail);
        // On the goal: reached, and zero until a new goal.
        c.on_scan(scan(3.0, 0.0), t);
        c.on_odom(odom(2.0, 0.0, 0.0, 0.0), t).unwrap();
        assert_eq!(c.decide(t).1.state, "reached");
        c.on_odom(odom(1.0, 0.0, 0.0, 0.0), t).unwrap();
        assert_eq!(c.decide(t).1.state, "reached", "reached holds until a new goal");
        c.on_goal(goal("odom", 3.0, 0.0, 0.0)).unwrap();
        assert_eq!(c.decide(t).1.state, "acting");
        assert_eq!(c.counters.reached.load(Ordering::Relaxed), 1);
    }

    #[test]
    fn goal_frames() {
        let mut c = controller(&[]);
        let t = Instant::now();
        let e = c.on_goal(goal("base_link", 1.0, 0.0, 0.0)).unwrap_err();
        assert!(e.contains("no odometry yet"), "{e}");
        c.on_odom(odom(1.0, 2.0, std::f64::consts::FRAC_PI_2, 0.0), t).unwrap();
        // One metre ahead of a robot facing +y at (1, 2): (1, 3) in odom.
        c.on_goal(goal("base_link", 1.0, 0.0, 0.0)).unwrap();
        let g = c.goal.unwrap();
        assert!((g.x - 1.0).abs() < 1e-9 && (g.y - 3.0).abs() < 1e-9, "{g:?}");
        let e = c.on_goal(goal("map", 1.0, 0.0, 0.0)).unwrap_err();
        assert!(e.contains("no TF") && e.contains("'map'"), "{e}");
        let mut q = goal("odom", 1.0, 0.0, 0.0);
        q.pose.orientation = msgs::Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 0.0 };
        assert!(c.on_goal(q).unwrap_err().contains("not a rotation"));
        assert_eq!(c.counters.refused_goals.load(Ordering::Relaxed), 3);
        // Odometry in another frame: goals in that frame are accepted as odom goals.
        let mut o = odom(0.0, 0.0, 0.0, 0.0);
        o.header.frame_id = "odom_combined".into();
        c.on_odom(o, t).unwrap();
        c.on_goal(goal("odom_combined", 4.0, 0.0, 0.0)).unwrap();
        assert_eq!(c.goal.unwrap().x, 4.0);
    }

    #[test]
    fn sim_time_acts_once_per_interval_of_scan_stamps_after_its_odometry() {
        let mut c = controller(&["--use-sim-time"]);
        let t = Instant::now();
        c.on_goal(goal("odom", 2.0, 0.0, 0.0)).unwrap();
        c.on_odom(odom(0.0, 0.0, 0.0, 0.0), t).unwrap();
        c.on_scan(scan(3.0, 0.0), t);
        assert!(c.sim_due(t));
        assert_eq!(c.decide(t).1.state, "acting");
        assert!(!c.sim_due(t), "one action per scan stamp");
        // The next scan before its odometry: not yet, unless the odometry is late.
        c.on_scan(scan(3.0, 0.5), t);
        assert!(!c.sim_due(t));
        assert!(c.sim_due(t + ODOM_WAIT));
        c.on_odom(odom(0.1, 0.0, 0.0, 0.5), t).unwrap();
        assert!(c.sim_due(t));
        // Stale never applies in sim time.
        assert_eq!(c.decide(t + Duration::from_secs(60)).1.state, "acting");
        // A scan stamped less than an interval later is not a new interval.
        c.on_scan(scan(3.0, 0.7), t);
        c.on_odom(odom(0.1, 0.0, 0.0, 0.7), t).unwrap();
        assert!(!c.sim_due(t));
    }
}
