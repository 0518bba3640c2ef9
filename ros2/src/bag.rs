//! `escape eval --bag FILE`: shadow evaluation on a robot's own recorded data.
//!
//! A rosbag2 MCAP (what `ros2 bag record -s mcap` writes: schemas `ros2msg`, messages
//! `cdr`) is read for its `sensor_msgs/msg/LaserScan` and `nav_msgs/msg/Odometry`; every
//! scan goes, open loop, through exactly what `escape ros2` does with it — the node's scan
//! fusion while the robot stands still, `escape_serve::Server::act` (REP 117, resampling,
//! the noise filter, the swept mask from odometry's twist, the policy) — and the answers are
//! tallied against what the robot really did next:
//!
//! - how often the scan was blind, or masked every action;
//! - the valid actions per scan;
//! - of the scans after which the robot moved, how often its real motion (odometry's mean
//!   twist over the next control interval, as the nearest action of the set) would have been
//!   masked, or cut short (allowed only slower than it went);
//! - the commands the policy would have sent, towards where the robot really went
//!   (`--bag-horizon` seconds later in odometry) or towards `--bag-target`.
//!
//! Nothing drives: it is what the policy makes of a lidar before it is let near a robot.

use crate::msgs::{LaserScan, Odometry};
use crate::node::Pose2;
use anyhow::{Context, Result, bail};
use escape_config::Config;
use escape_proto::v1 as pb;
use escape_serve::{SafetyArgs, ServeMode, Server};
use serde::Serialize;
use std::path::{Path, PathBuf};

pub const SCAN_SCHEMA: &str = "sensor_msgs/msg/LaserScan";
pub const ODOM_SCHEMA: &str = "nav_msgs/msg/Odometry";

/// The options of `escape eval --bag`.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct BagArgs {
    /// Shadow-evaluate the policy on this recorded rosbag2 MCAP (sensor_msgs/LaserScan and
    /// nav_msgs/Odometry, CDR): the scan handling, the mask and the policy run open loop on
    /// every scan, and a table says how often the scan was blind or masked everything, how
    /// many actions were valid, how often the motion the robot really made would have been
    /// masked or cut short, and what the policy would have commanded. Nothing is simulated.
    #[arg(long, value_name = "FILE.mcap")]
    pub bag: Option<PathBuf>,
    /// With --bag: the LaserScan topic (default: the bag's only one).
    #[arg(long, requires = "bag", value_name = "TOPIC")]
    pub bag_scan_topic: Option<String>,
    /// With --bag: the Odometry topic (default: the bag's only one; none: the mask is swept
    /// from rest and the target is 1 m ahead).
    #[arg(long, requires = "bag", value_name = "TOPIC")]
    pub bag_odom_topic: Option<String>,
    /// With --bag: the policy's target, `X,Y[,YAW]` in odometry's frame. Default: where the
    /// robot really was --bag-horizon seconds later.
    #[arg(long, requires = "bag", value_name = "X,Y[,YAW]")]
    pub bag_target: Option<String>,
    /// With --bag: seconds ahead in odometry that give the target (see --bag-target).
    #[arg(long, default_value_t = 3.0, value_name = "SECONDS")]
    pub bag_horizon: f64,
    /// With --bag: write one row per scan here (CSV): time, blind, all-masked, valid
    /// actions, the real motion, its nearest action and that action's safe fraction, the
    /// policy's command.
    #[arg(long, requires = "bag", value_name = "FILE.csv")]
    pub bag_csv: Option<PathBuf>,
}

/// A bag's scans and odometry, by log time (nanoseconds).
#[derive(Debug, Default)]
pub struct Bag {
    pub scan_topic: String,
    pub odom_topic: Option<String>,
    pub scans: Vec<(u64, LaserScan)>,
    pub odom: Vec<(u64, Odometry)>,
    /// Messages on the chosen topics that did not decode (counted, the first named).
    pub undecodable: usize,
    pub first_error: Option<String>,
}

/// Why a message of a bag did not decode ([`decode_cdr`]).
#[derive(Debug, thiserror::Error)]
pub enum CdrError {
    #[error("{len} bytes: shorter than the 4-byte CDR encapsulation header")]
    Short { len: usize },
    #[error("encapsulation {kind:#06x} is not plain CDR (0x0000 / 0x0001)")]
    Encapsulation { kind: u16 },
    #[error("{0}")]
    Body(String),
}

/// Decodes one CDR message (its 4-byte encapsulation header first: CDR, either byte order).
pub fn decode_cdr<T: serde::de::DeserializeOwned>(data: &[u8]) -> Result<T, CdrError> {
    if data.len() < 4 {
        return Err(CdrError::Short { len: data.len() });
    }
    let (kind, body) = (u16::from_be_bytes([data[0], data[1]]), &data[4..]);
    let r = match kind {
        0x0001 => cdr_encoding::from_bytes::<T, byteorder::LittleEndian>(body),
        0x0000 => cdr_encoding::from_bytes::<T, byteorder::BigEndian>(body),
        kind => return Err(CdrError::Encapsulation { kind }),
    };
    r.map(|(m, _)| m).map_err(|e| CdrError::Body(e.to_string()))
}

fn choose(
    kind: &str,
    flag: &str,
    wanted: Option<&str>,
    found: &[String],
    required: bool,
) -> Result<Option<String>> {
    match wanted {
        Some(t) if found.iter().any(|f| f == t) => Ok(Some(t.to_string())),
        Some(t) => {
            bail!("{flag} {t}: the bag has no {kind} on that topic (it has {kind} on: {})", list(found))
        }
        None => match found {
            [one] => Ok(Some(one.clone())),
            [] if required => bail!("the bag has no {kind} channel (schema {kind}, encoding cdr)"),
            [] => Ok(None),
            many => bail!("the bag has {kind} on {}: choose one with {flag}", list(many)),
        },
    }
}

fn list(v: &[String]) -> String {
    if v.is_empty() { "none".into() } else { v.join(", ") }
}

/// Reads the bag's scans and odometry.
pub fn read(path: &Path, scan_topic: Option<&str>, odom_topic: Option<&str>) -> Result<Bag> {
    let bytes = std::fs::read(path).with_context(|| format!("--bag {}: cannot read it", path.display()))?;
    let what = || format!("--bag {}", path.display());
    // The channels first (topic, schema, encoding), from the whole file.
    let mut scans_on = Vec::new();
    let mut odom_on = Vec::new();
    let mut channels = std::collections::BTreeSet::new();
    if !bytes.starts_with(mcap::MAGIC) {
        bail!(
            "{}: not an MCAP file (no MCAP magic at its start; rosbag2's sqlite3 .db3 files are not read: convert with `ros2 bag convert` to mcap)",
            what()
        );
    }
    let stream = mcap::MessageStream::new(&bytes).with_context(|| format!("{}: not an MCAP file", what()))?;
    let mut seen = std::collections::BTreeSet::new();
    for m in stream {
        let m = m.with_context(|| format!("{}: a damaged record", what()))?;
        let c = &m.channel;
        if !seen.insert(c.id) {
            continue;
        }
        let schema = c.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default();
        let cdr = c.message_encoding == "cdr";
        match schema.as_str() {
            SCAN_SCHEMA if cdr => scans_on.push(c.topic.clone()),
            ODOM_SCHEMA if cdr => odom_on.push(c.topic.clone()),
            _ => {}
        }
        channels.insert(format!("{} ({schema}, {})", c.topic, c.message_encoding));
    }
    scans_on.dedup();
    odom_on.dedup();
    let scan_topic = choose(SCAN_SCHEMA, "--bag-scan-topic", scan_topic, &scans_on, true)
        .map_err(|e| e.context(format!("{}{}", what(), listed(&channels))))?
        .unwrap_or_default();
    let odom_topic =
        choose(ODOM_SCHEMA, "--bag-odom-topic", odom_topic, &odom_on, false).with_context(what)?;
    let mut bag = Bag { scan_topic, odom_topic, ..Bag::default() };
    for m in mcap::MessageStream::new(&bytes).with_context(what)? {
        let m = m.with_context(what)?;
        let topic = &m.channel.topic;
        let schema = m.channel.schema.as_ref().map(|s| s.name.as_str()).unwrap_or_default();
        let result = if *topic == bag.scan_topic && schema == SCAN_SCHEMA {
            decode_cdr::<LaserScan>(&m.data).map(|s| bag.scans.push((m.log_time, s)))
        } else if bag.odom_topic.as_ref() == Some(topic) && schema == ODOM_SCHEMA {
            decode_cdr::<Odometry>(&m.data).map(|o| bag.odom.push((m.log_time, o)))
        } else {
            Ok(())
        };
        if let Err(e) = result {
            bag.undecodable += 1;
            bag.first_error.get_or_insert_with(|| format!("{topic} at {} ns: {e}", m.log_time));
        }
    }
    bag.scans.sort_by_key(|s| s.0);
    bag.odom.sort_by_key(|o| o.0);
    if bag.scans.is_empty() {
        bail!(
            "{}: no LaserScan on {} decoded{}",
            what(),
            bag.scan_topic,
            bag.first_error.as_ref().map(|e| format!(" (first error: {e})")).unwrap_or_default()
        );
    }
    Ok(bag)
}

fn listed(channels: &std::collections::BTreeSet<String>) -> String {
    if channels.is_empty() {
        " (it has no channels)".into()
    } else {
        format!(" (its channels: {})", channels.iter().cloned().collect::<Vec<_>>().join(", "))
    }
}

/// One scan's answer.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// Seconds since the bag's first scan.
    pub t: f64,
    pub blind: bool,
    pub all_masked: bool,
    pub valid: usize,
    /// The real motion over the next control interval (None: no odometry then).
    pub real_v: Option<f32>,
    pub real_w: Option<f32>,
    /// The action of the set nearest the real motion, and its safe fraction.
    pub nearest: Option<usize>,
    pub nearest_fraction: Option<f32>,
    pub cmd_v: f32,
    pub cmd_w: f32,
    pub refused: Option<String>,
}

/// The shadow evaluation's table.
#[derive(Debug, Clone, Serialize, Default)]
pub struct Report {
    pub bag: String,
    pub scan_topic: String,
    pub odom_topic: Option<String>,
    pub scans: usize,
    pub seconds: f64,
    pub undecodable: usize,
    pub refused: usize,
    pub blind: usize,
    pub all_masked: usize,
    pub valid_mean: f64,
    pub valid_p10: usize,
    /// Scans after which the robot moved (odometry over the next interval).
    pub moving: usize,
    pub real_masked: usize,
    pub real_cut_short: usize,
    pub cmd_forward: usize,
    pub cmd_reverse: usize,
    pub cmd_turn: usize,
    pub cmd_stop: usize,
    /// Of the moving scans where the policy moved: it drove the real motion's way (the
    /// sign of the linear speed, or of the turn when the robot turned in place).
    pub agrees: usize,
    pub compared: usize,
    pub target: String,
}

fn planar(o: &Odometry) -> Option<Pose2> {
    let p = &o.pose.pose;
    let yaw = p.orientation.yaw()?;
    (p.position.x.is_finite() && p.position.y.is_finite()).then_some(Pose2 {
        x: p.position.x,
        y: p.position.y,
        yaw,
    })
}

/// The last odometry at or before `t` (within `max_age` ns).
fn odom_at(odom: &[(u64, Odometry)], t: u64, max_age: u64) -> Option<&Odometry> {
    let i = odom.partition_point(|o| o.0 <= t);
    (i > 0 && t - odom[i - 1].0 <= max_age).then(|| &odom[i - 1].1)
}

/// The mean twist over (t, t + dt], else the first odometry after t within `max_age`.
fn motion_after(odom: &[(u64, Odometry)], t: u64, dt: u64, max_age: u64) -> Option<(f32, f32)> {
    let i = odom.partition_point(|o| o.0 <= t);
    let window: Vec<&Odometry> = odom[i..].iter().take_while(|o| o.0 <= t + dt).map(|o| &o.1).collect();
    let picked: Vec<&Odometry> = if window.is_empty() {
        odom.get(i).filter(|o| o.0 - t <= max_age).map(|o| &o.1).into_iter().collect()
    } else {
        window
    };
    if picked.is_empty() {
        return None;
    }
    let n = picked.len() as f64;
    let v = picked.iter().map(|o| o.twist.twist.linear.x).sum::<f64>() / n;
    let w = picked.iter().map(|o| o.twist.twist.angular.z).sum::<f64>() / n;
    (v.is_finite() && w.is_finite()).then_some((v as f32, w as f32))
}

fn parse_target(s: &str) -> Result<Pose2> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| anyhow::anyhow!("--bag-target {s}: not numbers X,Y[,YAW] ({e})"))?;
    match v[..] {
        [x, y] if x.is_finite() && y.is_finite() => Ok(Pose2 { x, y, yaw: 0.0 }),
        [x, y, yaw] if x.is_finite() && y.is_finite() && yaw.is_finite() => Ok(Pose2 { x, y, yaw }),
        _ => bail!("--bag-target {s}: give X,Y or X,Y,YAW, finite"),
    }
}

/// Runs the shadow evaluation of `server` on `bag`.
pub fn shadow(server: &Server, bag: &Bag, args: &BagArgs) -> Result<(Report, Vec<Row>)> {
    if !(args.bag_horizon.is_finite() && args.bag_horizon > 0.0) {
        bail!("--bag-horizon {}: must be a positive number of seconds", args.bag_horizon);
    }
    let fixed = args.bag_target.as_deref().map(parse_target).transpose()?;
    let spec = server.spec();
    let config = &spec.config;
    let dt_s = spec.actions.dt() as f64;
    let dt = (dt_s * 1e9) as u64;
    let max_age = (0.5e9) as u64;
    let horizon = (args.bag_horizon * 1e9) as u64;
    let t0 = bag.scans[0].0;
    let mut fusion = escape_sim::sensing::Fusion::default();
    let mut last_pose: Option<Pose2> = None;
    let mut rows = Vec::with_capacity(bag.scans.len());
    let (v_max, w_max) = (config.robot.v_max, config.robot.w_max);
    for (seq, (t, scan)) in bag.scans.iter().enumerate() {
        let odom = odom_at(&bag.odom, *t, max_age);
        let pose = odom.and_then(planar);
        let twist = odom.map(|o| (o.twist.twist.linear.x as f32, o.twist.twist.angular.z as f32));
        let mut sent = crate::node::proto_scan(scan);
        if escape_sim::sensing::Fusion::applies(config) {
            let still = twist.is_some_and(|(v, w)| v.abs() < 1e-3 && w.abs() < 2e-3)
                && matches!((pose, last_pose), (Some(p), Some(q))
                    if (p.x - q.x).abs() < 1e-3 && (p.y - q.y).abs() < 1e-3 && (p.yaw - q.yaw).abs() < 2e-3);
            let mut fused = Vec::new();
            fusion.add(&scan.ranges, scan.range_min, scan.range_max, still, config.mask.fuse, &mut fused);
            sent.ranges = fused;
        }
        last_pose = pose;
        // The target in the robot's frame: the fixed one, or where odometry has it later.
        let target = match (pose, fixed) {
            (Some(p), Some(goal)) => p.relative(&goal),
            (Some(p), None) => {
                let later = odom_at(&bag.odom, t + horizon, u64::MAX).and_then(planar).unwrap_or(p);
                p.relative(&later)
            }
            (None, _) => Pose2 { x: 1.0, y: 0.0, yaw: 0.0 },
        };
        let (v, w) = twist.unwrap_or((0.0, 0.0));
        let req = pb::ActRequest {
            scan: Some(sent),
            target: Some(pb::Pose2D { x: target.x as f32, y: target.y as f32, theta: target.yaw as f32 }),
            seq: seq as u64,
            mode: pb::ActMode::Default as i32,
            previous_linear_x: v,
            previous_angular_z: w,
            measured_linear_x: twist.map(|t| t.0),
            measured_angular_z: twist.map(|t| t.1),
            ..Default::default()
        };
        let real = motion_after(&bag.odom, *t, dt, max_age);
        let mut row = Row {
            t: (t - t0) as f64 * 1e-9,
            blind: false,
            all_masked: false,
            valid: 0,
            real_v: real.map(|r| r.0),
            real_w: real.map(|r| r.1),
            nearest: None,
            nearest_fraction: None,
            cmd_v: 0.0,
            cmd_w: 0.0,
            refused: None,
        };
        match server.act(&req) {
            Err(e) => row.refused = Some(e.message().to_string()),
            Ok(r) => {
                row.blind = r.blind;
                row.all_masked = r.all_masked;
                row.valid = r.mask.iter().filter(|m| **m > 0.0).count();
                if !r.blind && !r.all_masked {
                    row.cmd_v = r.linear_x;
                    row.cmd_w = r.angular_z;
                }
                if let Some((rv, rw)) = real
                    && !r.blind
                {
                    let nearest = spec
                        .actions
                        .actions()
                        .iter()
                        .enumerate()
                        .min_by(|a, b| {
                            let d = |x: &escape_sim::Action| {
                                ((x.v - rv) / v_max).powi(2) + ((x.w - rw) / w_max).powi(2)
                            };
                            d(a.1).total_cmp(&d(b.1))
                        })
                        .map(|(i, _)| i);
                    row.nearest = nearest;
                    row.nearest_fraction = nearest.and_then(|i| r.mask.get(i).copied());
                }
            }
        }
        rows.push(row);
    }
    let mut rep = Report {
        bag: args.bag.as_ref().map(|p| p.display().to_string()).unwrap_or_default(),
        scan_topic: bag.scan_topic.clone(),
        odom_topic: bag.odom_topic.clone(),
        scans: rows.len(),
        seconds: rows.last().map_or(0.0, |r| r.t),
        undecodable: bag.undecodable,
        target: match (&fixed, bag.odom.is_empty()) {
            (Some(g), false) => format!("({}, {}) in odometry's frame (--bag-target)", g.x, g.y),
            (None, false) => {
                format!("where odometry has the robot {} s later (--bag-horizon)", args.bag_horizon)
            }
            (_, true) => "1 m ahead (no odometry)".into(),
        },
        ..Report::default()
    };
    let mut valid: Vec<usize> = Vec::new();
    for r in &rows {
        if r.refused.is_some() {
            rep.refused += 1;
            continue;
        }
        rep.blind += r.blind as usize;
        rep.all_masked += r.all_masked as usize;
        if !r.blind {
            valid.push(r.valid);
        }
        let moving_cmd = r.cmd_v.abs() > 1e-3 || r.cmd_w.abs() > 1e-3;
        match (r.cmd_v, r.cmd_w) {
            (v, _) if v > 1e-3 => rep.cmd_forward += 1,
            (v, _) if v < -1e-3 => rep.cmd_reverse += 1,
            (_, w) if w.abs() > 1e-3 => rep.cmd_turn += 1,
            _ => rep.cmd_stop += 1,
        }
        let (Some(rv), Some(rw)) = (r.real_v, r.real_w) else { continue };
        if rv.abs() <= 0.01 && rw.abs() <= 0.05 {
            continue;
        }
        rep.moving += 1;
        if let (Some(a), Some(f)) = (r.nearest.and_then(|i| spec.actions.get(i)), r.nearest_fraction) {
            if f <= 0.0 {
                rep.real_masked += 1;
            } else if f < 1.0
                && (f * a.v.abs() + 1e-3 < rv.abs().min(v_max) || f * a.w.abs() + 1e-3 < rw.abs().min(w_max))
            {
                rep.real_cut_short += 1;
            }
        }
        if moving_cmd && !r.blind {
            rep.compared += 1;
            let same = if rv.abs() > 0.01 {
                rv.signum() == r.cmd_v.signum() && r.cmd_v.abs() > 1e-3
            } else {
                r.cmd_v.abs() <= 1e-3 && rw.signum() == r.cmd_w.signum()
            };
            rep.agrees += same as usize;
        }
    }
    if !valid.is_empty() {
        rep.valid_mean = valid.iter().sum::<usize>() as f64 / valid.len() as f64;
        valid.sort_unstable();
        rep.valid_p10 = valid[valid.len() / 10];
    }
    Ok((rep, rows))
}

fn pct(n: usize, of: usize) -> String {
    if of == 0 { "—".into() } else { format!("{:.1} % ({n})", 100.0 * n as f64 / of as f64) }
}

impl Report {
    /// The Markdown table `escape eval --bag` prints.
    pub fn markdown(&self, actions: usize) -> String {
        let mut s = format!(
            "Shadow evaluation of {}: {} scans on {} over {:.1} s, odometry {}; target {}.\n\n",
            self.bag,
            self.scans,
            self.scan_topic,
            self.seconds,
            self.odom_topic.as_deref().unwrap_or("none"),
            self.target
        );
        s += "| measure | value |\n|---|---|\n";
        let answered = self.scans - self.refused;
        let mut row = |k: &str, v: String| s += &format!("| {k} | {v} |\n");
        row("scans refused (bad fields)", pct(self.refused, self.scans));
        row("blind (zero command)", pct(self.blind, answered));
        row("every action masked", pct(self.all_masked, answered));
        row(
            "valid actions per scan, mean / 10th percentile",
            format!("{:.1} / {} of {actions}", self.valid_mean, self.valid_p10),
        );
        row("scans after which the robot moved", format!("{}", self.moving));
        row("its real motion would have been masked", pct(self.real_masked, self.moving));
        row("its real motion would have been cut short", pct(self.real_cut_short, self.moving));
        let n = answered.max(1);
        row(
            "the policy's command: forward / reverse / turn in place / stop",
            format!(
                "{:.1} / {:.1} / {:.1} / {:.1} %",
                100.0 * self.cmd_forward as f64 / n as f64,
                100.0 * self.cmd_reverse as f64 / n as f64,
                100.0 * self.cmd_turn as f64 / n as f64,
                100.0 * self.cmd_stop as f64 / n as f64
            ),
        );
        row("it moved the way the robot did (moving scans)", pct(self.agrees, self.compared));
        if self.undecodable > 0 {
            row("messages that did not decode (skipped)", format!("{}", self.undecodable));
        }
        s
    }
}

fn write_csv(path: &Path, rows: &[Row]) -> Result<()> {
    let mut out = String::from(
        "t,blind,all_masked,valid,real_v,real_w,nearest_action,nearest_fraction,cmd_v,cmd_w,refused\n",
    );
    let o = |x: Option<f32>| x.map(|v| v.to_string()).unwrap_or_default();
    for r in rows {
        out += &format!(
            "{:.4},{},{},{},{},{},{},{},{},{},{}\n",
            r.t,
            r.blind as u8,
            r.all_masked as u8,
            r.valid,
            o(r.real_v),
            o(r.real_w),
            r.nearest.map(|a| a.to_string()).unwrap_or_default(),
            o(r.nearest_fraction),
            r.cmd_v,
            r.cmd_w,
            r.refused.as_deref().unwrap_or("").replace([',', '\n'], ";")
        );
    }
    escape_sim::files::write_atomic(path, out.as_bytes())
        .with_context(|| format!("--bag-csv {}", path.display()))
}

/// `escape eval --bag`: reads the bag, runs the shadow evaluation, prints the table and
/// writes it as JSON to `json` (and the rows to --bag-csv).
pub fn run(
    args: &BagArgs,
    config: &Config,
    checkpoints: &[std::path::PathBuf],
    method: escape_policy::Method,
    latency: f32,
    json: &Path,
) -> Result<std::process::ExitCode> {
    if checkpoints.len() > 1 {
        bail!("--bag shadows one policy: give at most one --checkpoint (default: the embedded one)");
    }
    let checkpoint = checkpoints.first().map(|p| p.as_path());
    // The node's safety defaults; `--latency` sets the hold latency when given.
    let mut safety = SafetyArgs::default();
    if latency > 0.0 {
        safety.hold_latency = latency;
    }
    let Some(path) = &args.bag else { bail!("--bag: no file given") };
    let bag = read(path, args.bag_scan_topic.as_deref(), args.bag_odom_topic.as_deref())?;
    if bag.undecodable > 0 {
        tracing::warn!(
            "{} messages did not decode and were skipped; the first: {}",
            bag.undecodable,
            bag.first_error.as_deref().unwrap_or("?")
        );
    }
    let server = Server::with_mode(
        config,
        method,
        checkpoint,
        ServeMode::Sample,
        escape_serve::DEFAULT_TEMPERATURE,
        safety,
    )?;
    let (report, rows) = shadow(&server, &bag, args)?;
    println!("{}", report.markdown(server.spec().actions.len()));
    let text = serde_json::to_string_pretty(&report)?;
    escape_sim::files::write_atomic(json, text.as_bytes())
        .with_context(|| format!("--json {}", json.display()))?;
    if let Some(csv) = &args.bag_csv {
        write_csv(csv, &rows)?;
    }
    Ok(std::process::ExitCode::SUCCESS)
}
