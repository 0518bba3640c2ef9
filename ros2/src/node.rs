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

mod args;
mod controller;
pub use args::NodeArgs;
pub use controller::{Controller, ODOM_WAIT, Refused};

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

/// A `sensor_msgs/LaserScan` as `escape serve`'s request carries it.
pub(crate) fn proto_scan(s: &LaserScan) -> pb::LaserScan {
    pb::LaserScan {
        angle_min: s.angle_min,
        angle_max: s.angle_max,
        angle_increment: s.angle_increment,
        range_min: s.range_min,
        range_max: s.range_max,
        ranges: s.ranges.clone(),
        time_increment: s.time_increment,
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
    // The body parameters are checked before anything starts.
    let config = args.config(config)?;
    escape_proto::service::init_logs_or(crate::LOG_FILTER);
    let rt = escape_proto::service::runtime()?;
    rt.block_on(node_loop(args, config))
}

async fn node_loop(args: NodeArgs, config: Config) -> Result<()> {
    let bus = &args.bus;
    let mut node = bus.node(&args.node_name)?;
    let scan_t = topic(&mut node, &bus.scan_topic, msgs::laser_scan_type(), &bus.scan_qos.profile())?;
    let odom_t = topic(&mut node, &bus.odom_topic, msgs::odometry_type(), &bus.odom_qos.profile())?;
    let goal_t = topic(&mut node, &bus.goal_topic, msgs::pose_stamped_type(), &bus.goal_qos.profile())?;
    let cmd_t = topic(&mut node, &bus.cmd_vel_topic, bus.cmd_vel_type(), &default_qos())?;
    let status_t = topic(&mut node, &bus.status_topic, msgs::string_type(), &default_qos())?;
    let err = |what: &str, e: String| anyhow::anyhow!("{what}: {e}");
    let scans =
        node.create_subscription::<LaserScan>(&scan_t, None).map_err(|e| err("scan", format!("{e:?}")))?;
    let odoms =
        node.create_subscription::<Odometry>(&odom_t, None).map_err(|e| err("odom", format!("{e:?}")))?;
    let goals =
        node.create_subscription::<PoseStamped>(&goal_t, None).map_err(|e| err("goal", format!("{e:?}")))?;
    let cmd = if bus.cmd_vel_stamped {
        let p = node.create_publisher::<msgs::TwistStamped>(&cmd_t, None);
        CmdPublisher::Stamped(p.map_err(|e| err("cmd_vel", format!("{e:?}")))?, bus.base_frame.clone())
    } else {
        CmdPublisher::Plain(
            node.create_publisher::<Twist>(&cmd_t, None).map_err(|e| err("cmd_vel", format!("{e:?}")))?,
        )
    };
    let status =
        node.create_publisher::<StringMsg>(&status_t, None).map_err(|e| err("status", format!("{e:?}")))?;

    // --mount-from-tf: the node is on the bus (its readers and writers matched) but drives
    // nothing until the mount is known; the scan and odometry it read meanwhile are handed on.
    let (config, waited) = if args.mount_from_tf {
        let timeout = Duration::from_secs_f64(args.tf_timeout);
        let got = crate::tf::wait_for_mount(&mut node, bus, &scans, &odoms, timeout).await?;
        let mut with = args.clone();
        with.body.push(format!("lidar.mount=[{:?}, {:?}, {:?}]", got.mount[0], got.mount[1], got.mount[2]));
        (with.config(&config).map_err(|e| e.context("the lidar mount from /tf_static"))?, Some(got))
    } else {
        (config, None)
    };
    let config = &config;
    let server = Server::with_mode(
        config,
        args.method,
        args.checkpoint.as_deref(),
        args.mode,
        args.temperature,
        args.safety,
    )?;
    let mut ctl = Controller::new(Arc::clone(&server), config, &args);
    if let Some(got) = waited {
        if let Some(odom) = got.odom
            && let Err(e) = ctl.on_odom(odom, Instant::now())
        {
            tracing::warn!("odometry: {e}");
        }
        if let Some(scan) = got.scan {
            ctl.on_scan(scan, Instant::now());
        }
    }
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
        escape_proto::service::metrics_flag(args.metrics.as_deref(), "ros2", f, shutdown.clone()).await?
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
    let publish = |twist: Twist, stamp: msgs::Time, st: &Status, throttle: &mut Throttle| {
        if let Err(e) = cmd.publish(twist, stamp) {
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
                        Err(e) => throttle.warn("odom", &e.to_string()),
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
                    if let Err(e) = cmd.publish(current, command_stamp(&ctl)) {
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
                publish(twist, command_stamp(&ctl), &st, &mut throttle);
                current = twist;
                repeat.reset();
            }
        }
    }
    // Stop the robot: a zero Twist (twice, for a best-effort reader), and say why.
    let mut st = ctl.status("shutdown", "the node is stopping".into());
    st.ticks = counters.ticks.load(Ordering::Relaxed);
    for _ in 0..2 {
        publish(Twist::default(), command_stamp(&ctl), &st, &mut throttle);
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

/// /cmd_vel's writer: geometry_msgs/Twist, or TwistStamped in the base frame
/// (`--cmd-vel-stamped`).
enum CmdPublisher {
    Plain(ros2_client::Publisher<Twist>),
    Stamped(ros2_client::Publisher<msgs::TwistStamped>, String),
}

impl CmdPublisher {
    fn publish(&self, twist: Twist, stamp: msgs::Time) -> Result<(), String> {
        match self {
            Self::Plain(p) => p.publish(twist).map_err(|e| format!("{e:?}")),
            Self::Stamped(p, frame) => p
                .publish(msgs::TwistStamped {
                    header: msgs::Header { stamp, frame_id: frame.clone() },
                    twist,
                })
                .map_err(|e| format!("{e:?}")),
        }
    }
}

/// The stamp of a command: with sim time the stamp of the scan it answers (the clock the
/// robot runs on), else the wall clock.
fn command_stamp(ctl: &Controller) -> msgs::Time {
    if ctl.sim_time {
        return msgs::Time::from_secs(ctl.last_acted.unwrap_or(0.0));
    }
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
    msgs::Time::from_secs(now.as_secs_f64())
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
        let e = resolve(&["--ros-args", "-p", "footprint:=[[0.2, 0.1], oops]"]).unwrap_err().to_string();
        assert!(e.contains("footprint:=") && e.contains("[[x, y], ...]"), "{e}");
    }

    /// The body as Nav2's parameters write it: a round robot, a polygon (as a string), the
    /// lidar's mount; each replaces the config's footprint, and a bad one is named.
    #[test]
    fn the_body_comes_from_parameters_as_nav2_writes_them() {
        let resolve = |a: &[&str]| {
            Cli::try_parse_from(std::iter::once("x").chain(a.iter().copied()))
                .unwrap()
                .node
                .resolve()
                .unwrap()
        };
        let config = Config::load(None, &["robot.length=0.4".into()]).unwrap();
        let round = resolve(&["--ros-args", "-p", "robot_radius:=0.17", "-p", "lidar_mount:=[0.05, 0, 0]"]);
        let c = round.config(&config).unwrap();
        assert_eq!((c.robot.robot_radius, c.lidar.mount), (Some(0.17), [0.05, 0.0, 0.0]));
        assert_eq!(escape_sim::Footprint::from_config(&c.robot).kind(), "circle");
        let poly = resolve(&[
            "--ros-args",
            "-p",
            "footprint:=[[0.2, 0.15], [0.2, -0.15], [-0.15, -0.15], [-0.15, 0.15]]",
        ]);
        let c = poly.config(&c).unwrap();
        assert_eq!(
            (c.robot.robot_radius, escape_sim::Footprint::from_config(&c.robot).kind()),
            (None, "polygon")
        );
        // Unchanged without them.
        assert_eq!(resolve(&[]).config(&config).unwrap(), config);
        let off = resolve(&["--ros-args", "-p", "robot_radius:=0.17", "-p", "lidar_mount:=[0.3, 0, 0]"]);
        let e = format!("{:#}", off.config(&config).unwrap_err());
        assert!(e.contains("lidar.mount") && e.contains("lidar_mount"), "{e}");
        let e =
            format!("{:#}", resolve(&["--ros-args", "-p", "robot_radius:=-1"]).config(&config).unwrap_err());
        assert!(e.contains("robot.robot_radius"), "{e}");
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
        assert!(matches!(e, controller::Refused::NoOdometryYet { .. }), "{e}");
        assert!(e.to_string().contains("no odometry yet"), "{e}");
        c.on_odom(odom(1.0, 2.0, std::f64::consts::FRAC_PI_2, 0.0), t).unwrap();
        // One metre ahead of a robot facing +y at (1, 2): (1, 3) in odom.
        c.on_goal(goal("base_link", 1.0, 0.0, 0.0)).unwrap();
        let g = c.goal.unwrap();
        assert!((g.x - 1.0).abs() < 1e-9 && (g.y - 3.0).abs() < 1e-9, "{g:?}");
        let e = c.on_goal(goal("map", 1.0, 0.0, 0.0)).unwrap_err();
        assert!(matches!(&e, controller::Refused::NoTf { frame, .. } if frame == "map"), "{e}");
        let e = e.to_string();
        assert!(e.contains("no TF") && e.contains("'map'"), "{e}");
        let mut q = goal("odom", 1.0, 0.0, 0.0);
        q.pose.orientation = msgs::Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 0.0 };
        let e = c.on_goal(q).unwrap_err();
        assert!(
            matches!(e, controller::Refused::GoalPose(_)) && e.to_string().contains("not a rotation"),
            "{e}"
        );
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
