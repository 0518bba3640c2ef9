//! `escape ros2`'s command line.

use super::*;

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
    /// Take the lidar's mount (`[lidar] mount`) from `/tf_static`: before it drives, the node
    /// waits for a scan (its `header.frame_id` names the lidar's frame) and the static
    /// transforms from `--base-frame` to that frame (robot_state_publisher's, a
    /// static_transform_publisher's), and refuses to start without them. Not with
    /// `-p lidar_mount` (give one).
    #[arg(long)]
    pub mount_from_tf: bool,
    /// How long `--mount-from-tf` waits, seconds.
    #[arg(long, default_value_t = 10.0)]
    pub tf_timeout: f64,
    #[command(flatten)]
    pub safety: escape_serve::SafetyArgs,
    #[command(flatten)]
    pub bus: BusArgs,
    /// The robot's body from `--ros-args` parameters, as config overrides (`section.key=value`):
    /// `robot_radius`, `footprint` (Nav2's string `"[[x, y], ...]"`), `lidar_mount` (`[x, y,
    /// yaw]`). Applied over the config by [`NodeArgs::config`].
    #[arg(skip)]
    pub body: Vec<String>,
}

impl NodeArgs {
    /// `config` with the body parameters (`robot_radius`, `footprint`, `lidar_mount`) applied
    /// and validated; `config` itself when there are none.
    pub fn config(&self, config: &Config) -> Result<Config> {
        if self.body.is_empty() {
            return Ok(config.clone());
        }
        let mut sets = self.body.clone();
        // A footprint given here replaces the config's: the rectangle goes back to its
        // default size (validation refuses two footprints), the other shape is dropped.
        let default = escape_sim::config::RobotConfig::default();
        if sets.iter().any(|s| s.starts_with("robot.robot_radius=") || s.starts_with("robot.footprint=")) {
            sets.insert(0, format!("robot.length={:?}", default.length));
            sets.insert(1, format!("robot.width={:?}", default.width));
        }
        let mut base = config.clone();
        if sets.iter().any(|s| s.starts_with("robot.robot_radius=")) {
            base.robot.footprint = None;
        }
        if sets.iter().any(|s| s.starts_with("robot.footprint=")) {
            base.robot.robot_radius = None;
        }
        Config::load_text(Some(("the node's config", &base.to_toml())), &sets)
            .map_err(|e| e.context("--ros-args robot_radius / footprint / lidar_mount"))
    }

    /// Applies `--ros-args` (remaps and parameters) and checks the values.
    pub fn resolve(mut self) -> Result<Self> {
        for (name, value) in self.bus.apply_ros_args(&self.node_name.clone())? {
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
                "mount_from_tf" => self.mount_from_tf = param(&name, &value)?,
                "tf_timeout" => self.tf_timeout = param(&name, &value)?,
                // The body, as Nav2's costmap parameters write it.
                "robot_radius" => {
                    let r: f64 = param(&name, &value)?;
                    self.body.push(format!("robot.robot_radius={r:?}"));
                }
                "footprint" => {
                    let points: Vec<[f64; 2]> = serde_json::from_str(value.trim()).map_err(|e| {
                        anyhow::anyhow!(
                            "--ros-args -p footprint:={value}: not a list of points \"[[x, y], ...]\" ({e})"
                        )
                    })?;
                    let text: Vec<String> =
                        points.iter().map(|p| format!("[{:?}, {:?}]", p[0], p[1])).collect();
                    self.body.push(format!("robot.footprint=[{}]", text.join(", ")));
                }
                "lidar_mount" => {
                    let m: [f64; 3] = serde_json::from_str(value.trim()).map_err(|e| {
                        anyhow::anyhow!("--ros-args -p lidar_mount:={value}: not \"[x, y, yaw]\" ({e})")
                    })?;
                    self.body.push(format!("lidar.mount=[{:?}, {:?}, {:?}]", m[0], m[1], m[2]));
                }
                "mode" => {
                    self.mode = <ServeMode as clap::ValueEnum>::from_str(&value, true)
                        .map_err(|e| anyhow::anyhow!("--ros-args -p mode:={value}: {e}"))?
                }
                _ => bail!(
                    "--ros-args -p {name}:={value}: not a parameter of this node (use_sim_time, scan_timeout, \
                     odom_timeout, temperature, repeat_hz, hold_latency, min_valid_fraction, min_beams, \
                     yaw_goal_tolerance, xy_goal_tolerance, ignore_goal_yaw, checkpoint, \
                     mode, odom_frame, base_frame, domain_id, scan_qos, odom_qos, goal_qos, cmd_vel_stamped, \
                     robot_radius, footprint, lidar_mount, mount_from_tf, tf_timeout)"
                ),
            }
        }
        if self.mount_from_tf && self.body.iter().any(|s| s.starts_with("lidar.mount=")) {
            bail!("--mount-from-tf and -p lidar_mount: the mount comes from one of them; give one");
        }
        if !(self.tf_timeout.is_finite() && self.tf_timeout > 0.0 && self.tf_timeout <= 3600.0) {
            bail!("--tf-timeout {}: must be a positive number of seconds, at most 3600", self.tf_timeout);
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
