//! `escape ros2 sim`: a simulated robot on the ROS 2 bus. For each evaluation episode it
//! publishes the goal, then per control interval its odometry and its scan (stamped in
//! simulated time), waits for the next `/cmd_vel`, and drives the action whose
//! (linear.x, angular.z) it is for one interval. The episodes, their seeds and the
//! simulator are `escape eval`'s, so its success rates compare with `escape eval
//! --checkpoint` on the same scenes and episode count.

use crate::msgs::{self, LaserScan, Odometry, PoseStamped, Twist};
use crate::{BusArgs, default_qos, sensor_qos, topic};
use anyhow::{Context as _, Result, bail};
use escape_config::Config;
use escape_eval::method::{EpisodeContext, Method};
use escape_eval::run::{EpisodeResult, Specs, run_episode};
use escape_sim::robot::Footprint;
use escape_sim::{ActionSet, Env};
use serde::Serialize;
use std::path::PathBuf;
use std::time::{Duration, Instant};

#[derive(clap::Args, Debug, Clone)]
pub struct SimArgs {
    /// A scenario file, or a folder of them (and its sub-folders), as `escape eval
    /// --scenarios`. Default: the fixed test set generated from the config.
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Episodes per category (per family for scenario files), as `escape eval --per-category`.
    #[arg(long, default_value_t = 20)]
    pub per_category: usize,
    /// Run only the first N episodes of that list.
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Seconds to wait for the node's answer on /cmd_vel before publishing the scan again
    /// (three tries, then the run stops: no node is answering).
    #[arg(long, default_value_t = 5.0)]
    pub answer_timeout: f64,
    /// Seconds to wait at the start for a node subscribed to the scan topic.
    #[arg(long, default_value_t = 30.0)]
    pub discovery_timeout: f64,
    /// Zero Twists in a row (the node not acting: no goal yet, say) after which the
    /// episode is counted as not answered and the next one starts.
    #[arg(long, default_value_t = 20)]
    pub max_idle: u32,
    /// How the simulated robot executes the node's Twists: `masked` drives the action each
    /// Twist is for and stops it at its last safe sub-step, as training does; `hold`
    /// behaves like a real base — each Twist held for the whole interval (after the
    /// previous one for --latency), nothing enforcing the mask, a collision ends the
    /// episode; `accel` is such a base that also ramps to each Twist at its acceleration
    /// limits (--base-accel) and reports the velocity it has in odometry's twist. Run the
    /// node with the same --hold-latency.
    #[arg(long, value_enum, default_value_t = BaseArg::Masked)]
    pub base: BaseArg,
    /// With --base hold / accel: seconds into each interval at which its Twist takes effect
    /// (the previous Twist runs until then): control latency.
    #[arg(long, default_value_t = 0.0)]
    pub latency: f32,
    /// With --base accel: the base's limits as `LINEAR,ANGULAR` (m/s², rad/s²), e.g.
    /// TurtleBot3's `2.5,3.2`. Default: `[robot] max_accel` / `max_decel`.
    #[arg(long)]
    pub base_accel: Option<String>,
    /// Publish scans of this many beams over the turn (another lidar, e.g. 360 or 720; the
    /// node resamples them to the policy's beams as it would a real one's), with the
    /// config's noise and dropout. Default: the simulator's own beams (`lidar.beams`).
    #[arg(long)]
    pub scan_beams: Option<usize>,
    /// Write the results (each episode's outcome, the table, scan-to-Twist latency) as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Record every episode to MCAP in this folder (one file per episode; Foxglove schemas,
    /// as `escape eval --mcap`).
    #[arg(long)]
    pub mcap: Option<PathBuf>,
    #[command(flatten)]
    pub bus: BusArgs,
}

pub use escape_eval::run::BaseArg;

/// What `--json` writes.
#[derive(Debug, Serialize)]
pub struct SimReport {
    pub scenes: String,
    pub episodes: usize,
    pub report: escape_eval::report::MethodReport,
    pub results: Vec<EpisodeResult>,
    /// Episodes the node never acted in (counted as failures).
    pub not_answered: usize,
    /// Twists that were not one of the action set's (driven as the nearest).
    pub off_set_twists: u64,
    /// From publishing a scan to receiving its Twist, milliseconds.
    pub latency_ms_p50: f64,
    pub latency_ms_p99: f64,
    pub latency_samples: usize,
}

/// The action `t` is a slowed copy of — `t = s · (w, v)` with `s` in (0, 1], as `escape
/// serve` answers an action its mask allows for part of the interval — and how far `t` is
/// from that line (0 for a Twist of the set or a slowed one).
pub fn nearest_action(actions: &ActionSet, t: &Twist) -> (usize, f64) {
    actions
        .actions()
        .iter()
        .enumerate()
        .map(|(i, a)| {
            let (w, v) = (a.w as f64, a.v as f64);
            let s = ((w * t.angular.z + v * t.linear.x) / (w * w + v * v).max(1e-12)).clamp(0.0, 1.0);
            (i, (s * w - t.angular.z).hypot(s * v - t.linear.x))
        })
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap_or((0, f64::INFINITY))
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// `escape ros2 sim`: runs the episodes through the bus and prints the table.
pub fn run_sim(mut args: SimArgs, config: &Config) -> Result<()> {
    let params = args.bus.apply_ros_args("escape_sim")?;
    if let Some((n, v)) = params.first() {
        bail!("--ros-args -p {n}:={v}: the simulated robot takes no parameters (only -r remaps)");
    }
    if args.per_category == 0 {
        bail!("--per-category must be at least 1");
    }
    if !(args.answer_timeout.is_finite() && args.answer_timeout > 0.0) {
        bail!("--answer-timeout {}: must be a positive number of seconds", args.answer_timeout);
    }
    escape_proto::service::init_logs_or(crate::LOG_FILTER);
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let (test, worlds) = escape_eval::episodes::test_set(config, args.scenario.as_deref(), threads)?;
    let footprint = Footprint::from_config(&config.robot);
    let actions = ActionSet::new(&config.robot, &config.actions);
    let mut eps =
        escape_eval::episodes::episodes(&test, args.per_category, config.eval.seed, &actions, &footprint);
    if let Some(n) = args.episodes {
        eps.truncate(n);
    }
    let sim_config = config.sim();
    if !(args.latency.is_finite() && (0.0..=actions.dt()).contains(&args.latency)) {
        bail!(
            "--latency {}: must be within [0, {}] seconds (one control interval)",
            args.latency,
            actions.dt()
        );
    }
    if let Some(n) = args.scan_beams
        && !(1..=escape_sim::laserscan::MAX_BEAMS).contains(&n)
    {
        bail!("--scan-beams {n}: must be from 1 to {}", escape_sim::laserscan::MAX_BEAMS);
    }
    let limits = escape_eval::run::accel_limits(args.base_accel.as_deref(), &config.robot)?;
    if args.base_accel.is_some() && args.base != BaseArg::Accel {
        bail!("--base-accel is the accel base's: add --base accel");
    }
    let base = args.base.base(args.latency, limits);
    let specs = Specs::new(&sim_config)?.with_base(base);
    eprintln!("escape ros2 sim: base {base}");
    if let Some(dir) = &args.mcap {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let files = escape_eval::files::EpisodeFiles::new(
        "ros2-sim",
        (args.mcap.as_deref(), None, false),
        &test,
        &footprint,
        &sim_config,
    );
    let scenes = match &args.scenario {
        Some(p) => p.display().to_string(),
        None => format!("the test set ({} scenarios, seed {})", test.len(), config.scenarios.seed),
    };

    let bus = &args.bus;
    let mut node = bus.node("escape_sim")?;
    let scan_t = topic(&mut node, &bus.scan_topic, msgs::laser_scan_type(), &sensor_qos())?;
    let odom_t = topic(&mut node, &bus.odom_topic, msgs::odometry_type(), &sensor_qos())?;
    let goal_t = topic(&mut node, &bus.goal_topic, msgs::pose_stamped_type(), &default_qos())?;
    let cmd_t = topic(&mut node, &bus.cmd_vel_topic, bus.cmd_vel_type(), &default_qos())?;
    let status_t = topic(&mut node, &bus.status_topic, msgs::string_type(), &default_qos())?;
    let e = |what: &'static str| move |e: ros2_client::CreateError| anyhow::anyhow!("{what}: {e:?}");
    // The robot's own writers are reliable (a driver on loopback may be); the node reads
    // them best-effort, which matches.
    let scan_pub = node.create_publisher::<LaserScan>(&scan_t, Some(default_qos())).map_err(e("scan"))?;
    let odom_pub = node.create_publisher::<Odometry>(&odom_t, Some(default_qos())).map_err(e("odom"))?;
    let goal_pub = node.create_publisher::<PoseStamped>(&goal_t, None).map_err(e("goal"))?;
    let cmd_sub = if bus.cmd_vel_stamped {
        CmdSubscription::Stamped(
            node.create_subscription::<msgs::TwistStamped>(&cmd_t, None).map_err(e("cmd_vel"))?,
        )
    } else {
        CmdSubscription::Plain(node.create_subscription::<Twist>(&cmd_t, None).map_err(e("cmd_vel"))?)
    };
    let status_sub = node.create_subscription::<msgs::StringMsg>(&status_t, None).map_err(e("status"))?;
    // Where the lidar sits, latched on /tf_static as robot_state_publisher does
    // (`escape ros2 --mount-from-tf` reads it).
    let tf_t = topic(&mut node, "/tf_static", msgs::tf_message_type(), &crate::tf::static_qos())?;
    let tf_pub = node
        .create_publisher::<msgs::TfMessage>(&tf_t, Some(crate::tf::static_qos()))
        .map_err(e("tf_static"))?;
    tf_pub
        .publish(crate::tf::mount_message(&bus.base_frame, "base_scan", sim_config.lidar.mount, 0.1))
        .map_err(|e| anyhow::anyhow!("/tf_static: {e:?}"))?;

    eprintln!(
        "escape ros2 sim on domain {}: {} episodes of {scenes}; waiting for a node on {} ...",
        bus.domain_id,
        eps.len(),
        bus.scan_topic
    );
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let found = rt.block_on(async {
        tokio::time::timeout(Duration::from_secs_f64(args.discovery_timeout), async {
            scan_pub.wait_for_subscription(&node).await;
            goal_pub.wait_for_subscription(&node).await;
        })
        .await
    });
    if found.is_err() {
        bail!(
            "no node subscribed to {} on domain {} within {} s: start `escape ros2 --use-sim-time` (same \
             --domain-id / ROS_DOMAIN_ID)",
            bus.scan_topic,
            bus.domain_id,
            args.discovery_timeout
        );
    }
    // Discovery of our readers by the node's writers runs on its own; a moment for it.
    std::thread::sleep(Duration::from_millis(300));

    let mut robot = BusRobot {
        args: &args,
        dt: actions.dt() as f64,
        clock: 1.0,
        scan_pub,
        odom_pub,
        goal_pub,
        cmd_sub,
        status_sub,
        latencies: Vec::new(),
        last: escape_sim::Action { w: 0.0, v: 0.0 },
        hold: base != escape_eval::run::Base::Masked,
        lidar: match args.scan_beams {
            Some(n) => {
                let mut l = config.lidar.clone();
                l.beams = n;
                Some((escape_sim::Lidar::new(&l), rand::SeedableRng::seed_from_u64(config.eval.seed)))
            }
            None => None,
        },
        off_set: 0,
        not_answered: 0,
        error: None,
    };
    let mut results = Vec::with_capacity(eps.len());
    let start = Instant::now();
    for ep in &eps {
        // escape eval's own episode runner, with the bus as the method.
        let (result, trace) =
            run_episode(&mut robot, &specs, &test[ep.scenario], &worlds[ep.scenario], ep, files.wanted());
        if let Some(e) = robot.error.take() {
            return Err(e.context(format!("episode {}", ep.index)));
        }
        if let Some(t) = trace {
            files.episode(&result, t);
        }
        results.push(result);
        let done = results.len();
        if done % 10 == 0 || done == eps.len() {
            let ok = results.iter().filter(|r| r.success()).count();
            eprintln!(
                "  {done}/{} episodes, {ok} escaped, {:.0} s",
                eps.len(),
                start.elapsed().as_secs_f64()
            );
        }
    }
    let BusRobot { mut latencies, off_set, not_answered, .. } = robot;
    for e in files.finish()? {
        eprintln!("warning: not written: {e}");
    }
    latencies.sort_by(f64::total_cmp);
    drop(node);
    let step_length = config.robot.v_max * config.actions.dt;
    let refs = escape_eval::efficiency::references(&test, &worlds, &eps, &footprint, step_length, threads);
    escape_eval::efficiency::attach(&mut results, &refs);
    let report = escape_eval::report::summarize("ros2-sim", &results);
    let (p50, p99) = (quantile(&latencies, 0.5), quantile(&latencies, 0.99));
    let per: Vec<String> = report
        .per_category
        .iter()
        .map(|c| format!("{} {:.3} ({})", c.category, c.success, c.episodes))
        .collect();
    println!(
        "escape ros2 sim: {} episodes of {scenes} through the bus in {:.1} s: success {:.3} (collision {:.3}, stuck \
         {:.3}, timeout {:.3}), SPL {}; {}",
        results.len(),
        start.elapsed().as_secs_f64(),
        report.total,
        report.collision,
        report.stuck,
        report.timeout,
        report.spl.map_or("–".into(), |v| format!("{v:.3}")),
        per.join(", ")
    );
    println!(
        "scan-to-Twist latency over {} intervals: p50 {p50:.3} ms, p99 {p99:.3} ms; not answered {not_answered}, \
         Twists off the action set {off_set}",
        latencies.len()
    );
    if let Some(path) = &args.json {
        let r = SimReport {
            scenes,
            episodes: results.len(),
            report,
            results,
            not_answered,
            off_set_twists: off_set,
            latency_ms_p50: p50,
            latency_ms_p99: p99,
            latency_samples: latencies.len(),
        };
        escape_sim::files::write_atomic(path, (serde_json::to_string_pretty(&r)? + "\n").as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// The node behind the bus as an evaluation method: `begin` publishes the episode's goal
/// and waits for the node to confirm it; each `act` publishes the robot's odometry and scan
/// (stamped one interval later each time), waits for the node's Twist and names its action.
struct BusRobot<'a> {
    args: &'a SimArgs,
    dt: f64,
    /// Simulated time, seconds.
    clock: f64,
    scan_pub: ros2_client::Publisher<LaserScan>,
    odom_pub: ros2_client::Publisher<Odometry>,
    goal_pub: ros2_client::Publisher<PoseStamped>,
    cmd_sub: CmdSubscription,
    status_sub: ros2_client::Subscription<msgs::StringMsg>,
    latencies: Vec<f64>,
    /// The last Twist received, as the base holds it (`--base hold`).
    last: escape_sim::Action,
    /// `--base hold`: every Twist is driven, a zero one included (the robot stands still).
    hold: bool,
    /// `--scan-beams`: the lidar whose scans are published (None: the simulator's own), and
    /// its noise.
    lidar: Option<(escape_sim::Lidar, rand_chacha::ChaCha8Rng)>,
    off_set: u64,
    not_answered: usize,
    /// Why the run must stop (the node went away); the episode ends at once.
    error: Option<anyhow::Error>,
}

/// /cmd_vel's reader: geometry_msgs/Twist, or TwistStamped (`--cmd-vel-stamped`; a
/// stamped command in another frame than the robot's is refused, as ros2_control would).
enum CmdSubscription {
    Plain(ros2_client::Subscription<Twist>),
    Stamped(ros2_client::Subscription<msgs::TwistStamped>),
}

impl CmdSubscription {
    /// The next command, if one came: Ok(None) when none is waiting.
    fn take(&self, base_frame: &str) -> Result<Option<Twist>, String> {
        match self {
            Self::Plain(s) => s.take().map(|m| m.map(|(t, _)| t)).map_err(|e| format!("undecodable: {e:?}")),
            Self::Stamped(s) => match s.take() {
                Ok(Some((m, _))) if m.header.frame_id != base_frame && !m.header.frame_id.is_empty() => {
                    Err(format!(
                        "a TwistStamped in frame {:?}, not the robot's {base_frame:?}: ignored",
                        m.header.frame_id
                    ))
                }
                Ok(m) => Ok(m.map(|(m, _)| m.twist)),
                Err(e) => Err(format!("undecodable: {e:?}")),
            },
        }
    }
}

/// An action index no action has: the episode runner ends the episode (as stuck).
const NO_ACTION: usize = usize::MAX;

impl BusRobot<'_> {
    fn twist(&self, deadline: Instant) -> Option<Twist> {
        loop {
            match self.cmd_sub.take(&self.args.bus.base_frame) {
                Ok(Some(t)) => return Some(t),
                Ok(None) => {}
                Err(e) => tracing::warn!("cmd_vel: {e}"),
            }
            if Instant::now() >= deadline {
                return None;
            }
            std::thread::sleep(Duration::from_micros(200));
        }
    }

    /// Publishes the goal until the node confirms it on the status topic (three tries).
    fn send_goal(&mut self, target: &escape_sim::Pose) -> Result<()> {
        let bus = &self.args.bus;
        let stamp = msgs::Time::from_secs(self.clock);
        self.clock += self.dt;
        let goal = PoseStamped {
            header: msgs::Header { stamp, frame_id: bus.odom_frame.clone() },
            pose: pose_msg(target),
        };
        for _ in 0..3 {
            self.goal_pub.publish(goal.clone()).map_err(|e| anyhow::anyhow!("publishing the goal: {e:?}"))?;
            let deadline = Instant::now() + Duration::from_secs_f64(self.args.answer_timeout);
            while Instant::now() < deadline {
                match self.status_sub.take() {
                    Ok(Some((m, _))) => {
                        let v: serde_json::Value = serde_json::from_str(&m.data).unwrap_or_default();
                        if v["goal_stamp"].as_f64().is_some_and(|s| (s - stamp.secs()).abs() < 1e-6) {
                            if v["state"] == "goal_refused" {
                                bail!("the node refused the goal: {}", v["detail"]);
                            }
                            if v["state"] == "new_goal" {
                                return Ok(());
                            }
                        }
                    }
                    Ok(None) => std::thread::sleep(Duration::from_micros(200)),
                    Err(e) => tracing::warn!("status: undecodable: {e:?}"),
                }
            }
            tracing::warn!("the node did not confirm the goal on {}; again", bus.status_topic);
        }
        bail!(
            "no node confirmed the goal on {} (is `escape ros2` running on domain {}?)",
            bus.status_topic,
            bus.domain_id
        )
    }

    fn step(&mut self, env: &Env) -> Result<usize> {
        let bus = &self.args.bus;
        let (mut idle, mut tries) = (0u32, 0u32);
        // What odometry reports: the base's velocity, zero once it has stood still for an
        // interval (the node not acting).
        let mut velocity = env.velocity();
        loop {
            while let Ok(Some(_)) = self.cmd_sub.take(&self.args.bus.base_frame) {} // an answer to an earlier scan
            let stamp = msgs::Time::from_secs(self.clock);
            self.clock += self.dt;
            self.odom_pub
                .publish(odom_msg(&env.pose(), velocity, stamp, bus))
                .map_err(|e| anyhow::anyhow!("publishing odometry: {e:?}"))?;
            let scan = self.scan_msg(env, stamp);
            let sent = Instant::now();
            self.scan_pub.publish(scan).map_err(|e| anyhow::anyhow!("publishing the scan: {e:?}"))?;
            let Some(twist) = self.twist(sent + Duration::from_secs_f64(self.args.answer_timeout)) else {
                tries += 1;
                tracing::warn!(
                    "no Twist on {} within {} s (try {tries} of 3)",
                    bus.cmd_vel_topic,
                    self.args.answer_timeout
                );
                if tries >= 3 {
                    bail!("the node stopped answering on {}", bus.cmd_vel_topic);
                }
                continue;
            };
            self.latencies.push(sent.elapsed().as_secs_f64() * 1e3);
            tries = 0;
            self.last = escape_sim::Action { w: twist.angular.z as f32, v: twist.linear.x as f32 };
            if self.hold && twist.is_zero() {
                // A real base holds a zero Twist too: the robot stands still for the
                // interval, as the node's next `previous` command says (an episode of such
                // intervals ends at the time limit).
                return Ok(0);
            }
            if !twist.is_zero() {
                let (i, d) = nearest_action(&env.spec().actions, &twist);
                if d > 1e-3 {
                    self.off_set += 1;
                }
                return Ok(i);
            }
            if env.mask().all_invalid() {
                return Ok(0); // the simulator ends the episode as stuck, whatever is asked
            }
            // The node is not acting (no goal yet, say): another interval, the robot still.
            velocity = escape_sim::Action { w: 0.0, v: 0.0 };
            idle += 1;
            if idle >= self.args.max_idle {
                self.not_answered += 1;
                tracing::warn!("the node did not act in {idle} intervals; the episode ends");
                return Ok(NO_ACTION);
            }
        }
    }
}

impl Method for BusRobot<'_> {
    fn name(&self) -> String {
        "ros2-sim".into()
    }

    fn begin(&mut self, ctx: &EpisodeContext<'_>) -> Option<bool> {
        if self.error.is_none()
            && let Err(e) = self.send_goal(&ctx.target)
        {
            self.error = Some(e);
        }
        None
    }

    fn act(&mut self, env: &Env, _: &escape_sim::Observation) -> usize {
        if self.error.is_some() {
            return NO_ACTION;
        }
        self.step(env).unwrap_or_else(|e| {
            self.error = Some(e);
            NO_ACTION
        })
    }

    /// The robot stops an action at its last safe sub-step, as the masked methods' does.
    fn enforce_mask(&self) -> bool {
        true
    }

    /// `--base hold` / `accel`: the Twist exactly as the node published it.
    fn command(&mut self, _: &Env, _: usize, _: &escape_sim::SafeCommands) -> escape_sim::Action {
        self.last
    }
}

fn pose_msg(p: &escape_sim::Pose) -> msgs::Pose {
    msgs::Pose {
        position: msgs::Vector3 { x: p.x as f64, y: p.y as f64, z: 0.0 },
        orientation: msgs::Quaternion::from_yaw(p.theta as f64),
    }
}

/// The robot's pose in the odometry frame (the world's frame here: odometry without drift)
/// and its velocity in its own frame (the base's actual one: the ramp's on `--base accel`).
fn odom_msg(
    p: &escape_sim::Pose,
    velocity: escape_sim::Action,
    stamp: msgs::Time,
    bus: &BusArgs,
) -> Odometry {
    let mut twist = msgs::TwistWithCovariance::default();
    twist.twist.linear.x = velocity.v as f64;
    twist.twist.angular.z = velocity.w as f64;
    Odometry {
        header: msgs::Header { stamp, frame_id: bus.odom_frame.clone() },
        child_frame_id: bus.base_frame.clone(),
        pose: msgs::PoseWithCovariance { pose: pose_msg(p), ..Default::default() },
        twist,
    }
}

impl BusRobot<'_> {
    /// The robot's scan as a `sensor_msgs/LaserScan`: beam 0 straight ahead, counter-clockwise
    /// over one turn (REP 103), ranges in metres; no return is +inf (REP 117). The
    /// simulator's own scan, or `--scan-beams`' lidar's of the same world and pose.
    fn scan_msg(&mut self, env: &Env, stamp: msgs::Time) -> LaserScan {
        let lidar = &env.spec().config.lidar;
        let other = match (&mut self.lidar, env.world()) {
            (Some((l, rng)), Some(world)) => {
                let mut out = escape_sim::Scan::default();
                l.scan(world, &env.pose(), rng, &mut out);
                Some(out.ranges)
            }
            _ => None,
        };
        let ranges = other.as_deref().unwrap_or(&env.scan().ranges);
        let n = ranges.len();
        let inc = std::f32::consts::TAU / n.max(1) as f32;
        let max = lidar.range_max;
        LaserScan {
            header: msgs::Header { stamp, frame_id: "base_scan".into() },
            angle_min: 0.0,
            angle_max: inc * (n.saturating_sub(1)) as f32,
            angle_increment: inc,
            // The simulator's own scan is taken over a turn of `[lidar] scan_time`.
            time_increment: if other.is_none() { lidar.noise().scan_time / n.max(1) as f32 } else { 0.0 },
            scan_time: env.spec().actions.dt(),
            range_min: lidar.range_min,
            range_max: max,
            ranges: ranges.iter().map(|&r| if r >= max { f32::INFINITY } else { r }).collect(),
            intensities: Vec::new(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_action_is_its_own_nearest_and_a_stray_twist_is_measured() {
        let config = Config::load(None, &[]).unwrap();
        let actions = ActionSet::new(&config.robot, &config.actions);
        for (i, a) in actions.actions().iter().enumerate() {
            let (j, d) = nearest_action(&actions, &Twist::new(a.v as f64, a.w as f64));
            assert_eq!((i, d < 1e-9), (j, true));
        }
        let (_, d) = nearest_action(&actions, &Twist::new(5.0, 0.0));
        assert!(d > 1.0);
        // A slowed action (serve's answer for a partly allowed one) is that action.
        for (i, a) in actions.actions().iter().enumerate() {
            let (j, d) = nearest_action(&actions, &Twist::new(0.3 * a.v as f64, 0.3 * a.w as f64));
            assert_eq!((i, d < 1e-6), (j, true), "action {i} slowed to 0.3");
        }
    }

    #[test]
    fn quantiles() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!((quantile(&v, 0.5), quantile(&v, 0.99)), (51.0, 99.0));
        assert_eq!(quantile(&[], 0.5), 0.0);
    }
}
