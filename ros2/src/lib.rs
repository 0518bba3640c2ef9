//! # escape-ros2
//!
//! `escape ros2`: the trained policy as a ROS 2 node, in pure Rust (`ros2-client` on
//! RustDDS: no ROS installation, no C++ toolchain). It subscribes to the robot's
//! `sensor_msgs/LaserScan` (`/scan`), its `nav_msgs/Odometry` (`/odom`) and the escape target
//! as a `geometry_msgs/PoseStamped` (`/goal_pose`, what RViz's "2D Goal Pose" publishes), and
//! publishes one `geometry_msgs/Twist` per control interval on `/cmd_vel` and a JSON
//! `std_msgs/String` on `/escape/status`. The scan goes through the same code as
//! `escape serve` (`escape_serve::Server::act`: REP 117, any beam count, resampled, the
//! action mask), so the node answers what the gRPC endpoint answers.
//!
//! `escape ros2 sim`: a simulated robot on the same bus (scan, odometry and goal out,
//! `/cmd_vel` in), stepping the evaluation episodes, so that the node can be watched (and
//! measured) escaping with nothing but this project. docs/ROS2.md has the topics, frames,
//! QoS, parameters and discovery settings.
//!
//! Invariants: the node never panics on a message; a message it cannot use is counted,
//! logged (throttled) and named in the status; whenever it cannot act (no goal, no fresh
//! scan, no odometry for a goal in the odom frame, every action masked, shutdown) it
//! publishes a zero Twist, never a stale command.

pub mod bag;
pub mod msgs;
pub mod node;
pub mod sim;
pub mod tf;

pub use node::{Controller, NodeArgs, run_node};
pub use sim::{SimArgs, run_sim};

use anyhow::{Context, Result, bail};

/// The default log filter of `escape ros2` (RUST_LOG replaces it): RustDDS and ros2-client
/// log every discovery event at info; their warnings and errors still show, except RustDDS's
/// `pubsub` module, which reports the writers ros2-client drops after its participant at
/// every exit as errors ("Cannot remove Writer GUID"); a failed write reaches the node as an
/// error of its own, logged and counted.
pub const LOG_FILTER: &str = "info,rustdds=warn,rustdds::dds::pubsub=off,ros2_client=warn";

/// `escape ros2`: the node, or (`escape ros2 sim`) the simulated robot.
#[derive(clap::Args, Debug, Clone)]
#[command(args_conflicts_with_subcommands = true)]
pub struct Ros2Args {
    #[command(subcommand)]
    pub command: Option<Ros2Command>,
    #[command(flatten)]
    pub node: NodeArgs,
}

#[derive(clap::Subcommand, Debug, Clone)]
pub enum Ros2Command {
    /// A simulated robot on the same bus: publishes the simulator's scan, odometry and goal
    /// for each evaluation episode (in simulated time) and drives on /cmd_vel; prints the
    /// success table (as `escape eval`) and the scan-to-Twist latency. Start `escape ros2
    /// --use-sim-time` beside it.
    Sim(SimArgs),
}

/// Runs `escape ros2 [sim]`.
pub fn run(args: &Ros2Args, config: &escape_config::Config) -> Result<std::process::ExitCode> {
    match &args.command {
        Some(Ros2Command::Sim(s)) => run_sim(s.clone(), config)?,
        None => run_node(args.node.clone(), config)?,
    }
    Ok(std::process::ExitCode::SUCCESS)
}

/// Topic names, the frames and the DDS domain: what the node and the simulated robot share.
#[derive(clap::Args, Debug, Clone)]
pub struct BusArgs {
    /// DDS domain (ROS_DOMAIN_ID): 0 to 232. Only participants of the same domain see each other.
    #[arg(long, env = "ROS_DOMAIN_ID", default_value_t = 0)]
    pub domain_id: u16,
    /// The robot's scan (sensor_msgs/LaserScan).
    #[arg(long, default_value = "/scan")]
    pub scan_topic: String,
    /// The robot's odometry (nav_msgs/Odometry, pose in --odom-frame).
    #[arg(long, default_value = "/odom")]
    pub odom_topic: String,
    /// The escape target (geometry_msgs/PoseStamped, in --odom-frame or --base-frame).
    #[arg(long, default_value = "/goal_pose")]
    pub goal_topic: String,
    /// The velocity command (geometry_msgs/Twist; TwistStamped with --cmd-vel-stamped).
    #[arg(long, default_value = "/cmd_vel")]
    pub cmd_vel_topic: String,
    /// The velocity command as geometry_msgs/TwistStamped: what ros2_control's
    /// diff_drive_controller takes on Jazzy and later. The header's stamp is the stamp of the
    /// scan the command answers with --use-sim-time, else the wall clock; its frame is
    /// --base-frame. `escape ros2 sim` reads the same type with the same flag.
    #[arg(long)]
    pub cmd_vel_stamped: bool,
    /// The node's status (std_msgs/String, one JSON object per control interval).
    #[arg(long, default_value = "/escape/status")]
    pub status_topic: String,
    /// The odometry frame (REP 105): goals stamped in it are kept there as the robot moves.
    #[arg(long, default_value = "odom")]
    pub odom_frame: String,
    /// The robot's frame (REP 105): goals stamped in it are relative to the robot when received.
    #[arg(long, default_value = "base_link")]
    pub base_frame: String,
    /// QoS the node reads the scan with: `sensor-data` (best effort, the last 5: matches
    /// best-effort and reliable lidar drivers alike) or `reliable` (only reliable writers).
    #[arg(long, value_enum, default_value_t = Qos::SensorData)]
    pub scan_qos: Qos,
    /// QoS the node reads odometry with (as --scan-qos).
    #[arg(long, value_enum, default_value_t = Qos::SensorData)]
    pub odom_qos: Qos,
    /// QoS the node reads goals with: `reliable` (what RViz publishes) or `sensor-data` (best
    /// effort: also matches a best-effort goal publisher).
    #[arg(long, value_enum, default_value_t = Qos::Reliable)]
    pub goal_qos: Qos,
    /// ROS 2 arguments, as `ros2 run` takes them: `--ros-args -r /scan:=/base_scan
    /// -p use_sim_time:=true --params-file params.yaml`. Remaps (`-r FROM:=TO`) rename the
    /// five topics; parameters (`-p NAME:=VALUE`, or a ROS 2 parameter file: `NODE:
    /// ros__parameters: {NAME: VALUE}`, the node's name or `/**`) set the node's flags by name
    /// (scan_timeout, use_sim_time, odom_frame, cmd_vel_stamped, ...), later ones winning.
    /// Must come last.
    #[arg(long = "ros-args", num_args = 0.., allow_hyphen_values = true, value_name = "ARGS")]
    pub ros_args: Vec<String>,
}

impl BusArgs {
    /// Applies `--ros-args` of the node `node_name`: remaps to the topic names; parameters
    /// (`-p` and `--params-file`, in order) are returned (name, value) for the caller's own
    /// flags, after the ones this struct owns are applied.
    pub fn apply_ros_args(&mut self, node_name: &str) -> Result<Vec<(String, String)>> {
        let mut params = Vec::new();
        let mut args = Vec::new();
        let mut it = std::mem::take(&mut self.ros_args).into_iter();
        while let Some(a) = it.next() {
            if a == "--params-file" {
                let Some(file) = it.next() else { bail!("--ros-args --params-file: missing the file") };
                for (name, value) in params_file(std::path::Path::new(&file), node_name)? {
                    args.push("-p".to_string());
                    args.push(format!("{name}:={value}"));
                }
            } else {
                args.push(a);
            }
        }
        let mut it = args.into_iter();
        while let Some(a) = it.next() {
            let (kind, value) = match a.as_str() {
                "-r" | "--remap" => ("r", it.next()),
                "-p" | "--param" => ("p", it.next()),
                other => bail!(
                    "--ros-args {other}: only -r FROM:=TO, -p NAME:=VALUE and --params-file FILE are understood"
                ),
            };
            let Some(value) = value else { bail!("--ros-args {a}: missing its FROM:=TO / NAME:=VALUE") };
            let Some((from, to)) = value.split_once(":=") else {
                bail!("--ros-args {a} {value}: expected the form NAME:=VALUE")
            };
            if kind == "r" {
                let from = absolute(from);
                let slot = [
                    &mut self.scan_topic,
                    &mut self.odom_topic,
                    &mut self.goal_topic,
                    &mut self.cmd_vel_topic,
                    &mut self.status_topic,
                ]
                .into_iter()
                .find(|t| **t == from);
                match slot {
                    Some(t) => *t = absolute(to),
                    None => bail!(
                        "--ros-args -r {value}: {from} is not one of this node's topics ({}, {}, {}, {}, {})",
                        self.scan_topic,
                        self.odom_topic,
                        self.goal_topic,
                        self.cmd_vel_topic,
                        self.status_topic
                    ),
                }
            } else {
                match from {
                    "scan_qos" | "odom_qos" | "goal_qos" => {
                        let q = <Qos as clap::ValueEnum>::from_str(to, true)
                            .map_err(|e| anyhow::anyhow!("--ros-args -p {value}: {e}"))?;
                        *match from {
                            "scan_qos" => &mut self.scan_qos,
                            "odom_qos" => &mut self.odom_qos,
                            _ => &mut self.goal_qos,
                        } = q;
                    }
                    "cmd_vel_stamped" => {
                        self.cmd_vel_stamped =
                            to.parse().with_context(|| format!("--ros-args -p {value}: true or false"))?
                    }
                    "odom_frame" => self.odom_frame = to.to_string(),
                    "base_frame" => self.base_frame = to.to_string(),
                    "domain_id" => {
                        self.domain_id = to.parse().with_context(|| format!("--ros-args -p {value}"))?
                    }
                    _ => params.push((from.to_string(), to.to_string())),
                }
            }
        }
        if self.domain_id > 232 {
            bail!("--domain-id {}: DDS domains go from 0 to 232", self.domain_id);
        }
        Ok(params)
    }

    /// The DDS participant and a node named `name` on it.
    /// The type of `cmd_vel_topic`.
    pub fn cmd_vel_type(&self) -> ros2_client::MessageTypeName {
        if self.cmd_vel_stamped { msgs::twist_stamped_type() } else { msgs::twist_type() }
    }

    pub fn node(&self, name: &str) -> Result<ros2_client::Node> {
        let context =
            ros2_client::Context::with_options(ros2_client::ContextOptions::new().domain_id(self.domain_id))
                .map_err(|e| anyhow::anyhow!("starting DDS on domain {}: {e:?}", self.domain_id))?;
        let name =
            ros2_client::NodeName::new("/", name).map_err(|e| anyhow::anyhow!("node name {name}: {e:?}"))?;
        context
            .new_node(name, ros2_client::NodeOptions::new())
            .map_err(|e| anyhow::anyhow!("creating the ROS 2 node: {e:?}"))
    }
}

/// The parameters a ROS 2 parameter file gives the node `node` (its name, `/name` or the
/// wildcard `/**`; sections in file order), nested names joined with `.`, each value as
/// `-p` would spell it. An error names the file and what is wrong.
pub fn params_file(path: &std::path::Path, node: &str) -> Result<Vec<(String, String)>> {
    use serde_yaml_ng::Value;
    let text = std::fs::read_to_string(path).with_context(|| format!("--params-file {}", path.display()))?;
    let doc: Value = serde_yaml_ng::from_str(&text)
        .with_context(|| format!("--params-file {}: not YAML", path.display()))?;
    let bad = |why: String| anyhow::anyhow!("--params-file {}: {why}", path.display());
    let Value::Mapping(top) = doc else {
        return Err(bad("expected `NODE: {ros__parameters: {...}}` at the top".into()));
    };
    fn flatten(prefix: &str, v: &Value, out: &mut Vec<(String, String)>) -> std::result::Result<(), String> {
        let text = match v {
            Value::Mapping(m) => {
                for (k, v) in m {
                    let Some(k) = k.as_str() else {
                        return Err(format!("{prefix}: a parameter name that is not a string"));
                    };
                    let name = if prefix.is_empty() { k.to_string() } else { format!("{prefix}.{k}") };
                    flatten(&name, v, out)?;
                }
                return Ok(());
            }
            Value::Bool(b) => b.to_string(),
            Value::Number(n) => n.to_string(),
            Value::String(s) => s.clone(),
            _ => {
                return Err(format!(
                    "{prefix}: only booleans, numbers and strings are parameters of this node"
                ));
            }
        };
        out.push((prefix.into(), text));
        Ok(())
    }
    let mut out = Vec::new();
    let mut matched = false;
    for (key, section) in &top {
        let Some(key) = key.as_str() else { continue };
        if !(key == "/**" || key.trim_start_matches('/') == node.trim_start_matches('/')) {
            continue;
        }
        matched = true;
        let Some(params) = section.get("ros__parameters") else {
            return Err(bad(format!("{key}: no ros__parameters")));
        };
        flatten("", params, &mut out).map_err(bad)?;
    }
    if !matched {
        return Err(bad(format!("no section for node {node:?} (nor /**)")));
    }
    Ok(out)
}

fn absolute(name: &str) -> String {
    if name.starts_with('/') { name.to_string() } else { format!("/{name}") }
}

/// A topic of the node: its ROS name parsed (the error names the flag's value).
pub fn topic(
    node: &mut ros2_client::Node,
    name: &str,
    ty: ros2_client::MessageTypeName,
    qos: &ros2_client::QosProfile,
) -> Result<ros2_client::dds::rustdds::Topic> {
    let parsed = ros2_client::Name::parse(name).map_err(|e| anyhow::anyhow!("topic {name}: {e:?}"))?;
    node.create_topic(&parsed, ty, qos).map_err(|e| anyhow::anyhow!("topic {name}: {e:?}"))
}

/// A reader QoS of the node's inputs.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Qos {
    /// ROS 2's sensor-data profile: best effort, the last 5.
    SensorData,
    /// ROS 2's default profile: reliable, volatile, the last 10.
    Reliable,
}

impl Qos {
    pub fn profile(self) -> ros2_client::QosProfile {
        match self {
            Qos::SensorData => sensor_qos(),
            Qos::Reliable => default_qos(),
        }
    }
}

/// QoS of ROS 2's sensor-data profile (`rmw_qos_profile_sensor_data`): best effort, the
/// last 5. A best-effort reader matches reliable and best-effort writers alike.
pub fn sensor_qos() -> ros2_client::QosProfile {
    ros2_client::QosProfile::subscription_default()
        .reliability_best_effort()
        .history(ros2_client::qos::History::KeepLast { depth: 5 })
}

/// QoS of ROS 2's default profile: reliable, volatile, the last 10.
pub fn default_qos() -> ros2_client::QosProfile {
    ros2_client::QosProfile::publisher_default().history(ros2_client::qos::History::KeepLast { depth: 10 })
}

/// Parses a ROS parameter value as `T`, naming it on error.
pub fn param<T: std::str::FromStr>(name: &str, value: &str) -> Result<T>
where
    T::Err: std::fmt::Display,
{
    value.parse().map_err(|e| anyhow::anyhow!("--ros-args -p {name}:={value}: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        bus: BusArgs,
    }

    fn bus(args: &[&str]) -> Result<(BusArgs, Vec<(String, String)>)> {
        let mut b = Cli::try_parse_from(std::iter::once("x").chain(args.iter().copied()))?.bus;
        let p = b.apply_ros_args("escape")?;
        Ok((b, p))
    }

    #[test]
    fn ros_args_remap_topics_and_pass_parameters_on() {
        let (b, p) = bus(&[
            "--ros-args",
            "-r",
            "scan:=/base_scan",
            "-r",
            "/cmd_vel:=nav/cmd_vel",
            "-p",
            "use_sim_time:=true",
            "-p",
            "odom_frame:=odom_combined",
            "-p",
            "goal_qos:=sensor-data",
        ])
        .unwrap();
        assert_eq!((b.scan_topic.as_str(), b.cmd_vel_topic.as_str()), ("/base_scan", "/nav/cmd_vel"));
        assert_eq!(b.odom_frame, "odom_combined");
        assert_eq!((b.scan_qos, b.goal_qos), (Qos::SensorData, Qos::SensorData));
        assert_eq!(p, vec![("use_sim_time".to_string(), "true".to_string())]);
    }

    #[test]
    fn a_parameter_file_sets_flags_and_later_arguments_win() {
        let dir = std::env::temp_dir().join(format!("escape-params-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("params.yaml");
        std::fs::write(
            &file,
            "/**:\n  ros__parameters:\n    use_sim_time: true\n    base_frame: base_footprint\n\
             other_node:\n  ros__parameters:\n    odom_frame: wrong\n\
             /escape:\n  ros__parameters:\n    cmd_vel_stamped: true\n    scan_timeout: 0.5\n    limits:\n      hz: 2\n",
        )
        .unwrap();
        let f = file.to_str().unwrap();
        let (b, p) = bus(&["--ros-args", "--params-file", f, "-p", "scan_timeout:=0.8"]).unwrap();
        assert!(b.cmd_vel_stamped);
        assert_eq!((b.base_frame.as_str(), b.odom_frame.as_str()), ("base_footprint", "odom"));
        let p: Vec<(&str, &str)> = p.iter().map(|(a, b)| (a.as_str(), b.as_str())).collect();
        assert_eq!(
            p,
            vec![
                ("use_sim_time", "true"),
                ("scan_timeout", "0.5"),
                ("limits.hz", "2"),
                ("scan_timeout", "0.8")
            ]
        );
        // No section for this node, a missing file, a list: each named.
        std::fs::write(&file, "other:\n  ros__parameters:\n    x: 1\n").unwrap();
        let e = bus(&["--ros-args", "--params-file", f]).unwrap_err().to_string();
        assert!(e.contains("no section for node \"escape\""), "{e}");
        std::fs::write(&file, "escape:\n  ros__parameters:\n    x: [1, 2]\n").unwrap();
        let e = bus(&["--ros-args", "--params-file", f]).unwrap_err().to_string();
        assert!(e.contains("x: only booleans, numbers and strings"), "{e}");
        let e = bus(&["--ros-args", "--params-file", "/no/such.yaml"]).unwrap_err().to_string();
        assert!(e.contains("/no/such.yaml"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn bad_ros_args_are_named() {
        let e = bus(&["--ros-args", "-r", "/lidar:=/scan2"]).unwrap_err().to_string();
        assert!(e.contains("/lidar is not one of this node's topics"), "{e}");
        let e = bus(&["--ros-args", "-x"]).unwrap_err().to_string();
        assert!(e.contains("only -r FROM:=TO"), "{e}");
        let e = bus(&["--ros-args", "-p", "use_sim_time"]).unwrap_err().to_string();
        assert!(e.contains("NAME:=VALUE"), "{e}");
        let e = bus(&["--domain-id", "300"]).unwrap_err().to_string();
        assert!(e.contains("0 to 232"), "{e}");
    }
}
