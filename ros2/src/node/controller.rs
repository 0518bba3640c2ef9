//! The controller: scans, odometry and goals in, a held-safe Twist out, the safety checks
//! between them.

use super::*;

/// An input the controller refused, and why (counted, and said in the status and the log).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refused {
    /// An odometry pose that is not finite or whose orientation is not a rotation.
    #[error("odometry pose {0} is not finite or not a rotation")]
    OdometryPose(String),
    /// A goal pose that is not finite or whose orientation is not a rotation.
    #[error("goal pose {0} is not finite or not a rotation")]
    GoalPose(String),
    /// A goal in the robot's frame before any odometry places the robot.
    #[error("goal in {frame}: no odometry yet to place it in {odom_frame}")]
    NoOdometryYet { frame: String, odom_frame: String },
    /// A goal in a frame this node cannot transform from (it has no TF).
    #[error(
        "goal in frame '{frame}': this node has no TF; publish goals in '{odom_frame}' or '{base_frame}' (or pass \
         --odom-frame {frame} if the odometry is in it)"
    )]
    NoTf { frame: String, odom_frame: String, base_frame: String },
}

/// The node's decisions, without the bus.
pub struct Controller {
    pub(super) server: Arc<Server>,
    pub(super) footprint: Footprint,
    pub(super) success_iou: f32,
    /// None: the goal's yaw is ignored (--ignore-goal-yaw).
    pub(super) yaw_tolerance: Option<f64>,
    /// 0: the footprint IoU rule.
    pub(super) xy_tolerance: f64,
    pub(super) dt: f64,
    pub(super) odom_frame: String,
    pub(super) base_frame: String,
    pub(super) scan_timeout: Duration,
    pub(super) odom_timeout: Duration,
    pub(super) sim_time: bool,
    pub(super) scan: Option<Received<LaserScan>>,
    pub(super) odom: Option<Received<(Pose2, String)>>,
    /// The latest odometry's twist (linear x, angular z), when finite: the base's actual
    /// velocity, which the safe commands are swept from (`ActRequest.measured_*`).
    pub(super) odom_twist: Option<(f32, f32)>,
    /// The scans of a robot standing still, averaged for the mask (`[mask] fuse`, a noisy
    /// lidar only), as the simulator does; and the odometry pose of the last decision.
    pub(super) fusion: escape_sim::sensing::Fusion,
    pub(super) decided_at: Option<Pose2>,
    pub(super) goal: Option<Pose2>,
    pub(super) goal_stamp: Option<f64>,
    pub(super) reached: bool,
    /// Sim time: the stamp of the last scan acted on.
    pub(super) last_acted: Option<f64>,
    /// The last Twist decided (what the base is executing: `ActRequest.previous_*`).
    pub(super) last_cmd: Twist,
    pub(super) seq: u64,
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
            odom_twist: None,
            fusion: escape_sim::sensing::Fusion::default(),
            decided_at: None,
            goal: None,
            goal_stamp: None,
            reached: false,
            last_acted: None,
            last_cmd: Twist::default(),
            seq: 0,
            counters: Arc::default(),
        }
    }

    /// What the base is doing, for the safe commands: odometry's twist (else the last
    /// command) and the last command, which runs through the latency.
    fn motion(&self) -> escape_sim::Motion {
        let previous =
            escape_sim::Action { w: self.last_cmd.angular.z as f32, v: self.last_cmd.linear.x as f32 };
        let velocity = self.odom_twist.map_or(previous, |(v, w)| escape_sim::Action { w, v });
        escape_sim::Motion { velocity, previous, latency: 0.0 }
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

    pub fn on_odom(&mut self, odom: Odometry, at: Instant) -> Result<(), Refused> {
        self.counters.odoms.fetch_add(1, Ordering::Relaxed);
        let Some(pose) = Pose2::of(&odom.pose.pose) else {
            self.counters.refused_odoms.fetch_add(1, Ordering::Relaxed);
            return Err(Refused::OdometryPose(format!("{:?}", odom.pose.pose)));
        };
        let stamp = odom.header.stamp.secs();
        let t = odom.twist.twist;
        self.odom_twist = (t.linear.x.is_finite() && t.angular.z.is_finite())
            .then_some((t.linear.x as f32, t.angular.z as f32));
        self.odom = Some(Received { msg: (pose, odom.header.frame_id), stamp, at });
        Ok(())
    }

    /// A new goal: kept in the odometry frame. Stamped in the robot's frame, it is placed
    /// in the odometry frame at the robot's latest pose.
    pub fn on_goal(&mut self, goal: PoseStamped) -> Result<(), Refused> {
        self.counters.goals.fetch_add(1, Ordering::Relaxed);
        let refuse = |c: &NodeCounters, why: Refused| {
            c.refused_goals.fetch_add(1, Ordering::Relaxed);
            Err(why)
        };
        let Some(p) = Pose2::of(&goal.pose) else {
            return refuse(&self.counters, Refused::GoalPose(format!("{:?}", goal.pose)));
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
                    let (frame, odom_frame) = (frame.to_string(), self.odom_frame.clone());
                    return refuse(&self.counters, Refused::NoOdometryYet { frame, odom_frame });
                }
            }
        } else {
            let (frame, odom_frame, base_frame) =
                (frame.to_string(), self.odom_frame.clone(), self.base_frame.clone());
            return refuse(&self.counters, Refused::NoTf { frame, odom_frame, base_frame });
        };
        self.goal = Some(g);
        // A new episode: the robot may be anywhere; the scans fused so far are not of it.
        self.fusion.reset();
        self.decided_at = None;
        if self.sim_time {
            // In simulated time a new goal is a new episode of a simulator that resets the
            // robot at rest (escape ros2 sim, escape eval). On the wall clock the base keeps
            // the command it holds, and the next decision must know it.
            self.last_cmd = Twist::default();
        }
        self.goal_stamp = Some(goal.header.stamp.secs());
        self.reached = false;
        Ok(())
    }

    /// A goal, and the status that answers it at once — `new_goal` or `goal_refused` — so
    /// that its sender (RViz, a behaviour tree, `escape ros2 sim`) can match it by
    /// `goal_stamp`.
    pub(super) fn answer_goal(
        &mut self,
        goal: PoseStamped,
        odom_frame: &str,
        throttle: &mut Throttle,
    ) -> Status {
        let stamp = goal.header.stamp.secs();
        match self.on_goal(goal) {
            Ok(()) => {
                if let Some(g) = self.goal {
                    tracing::info!("new goal: ({:.3}, {:.3}) yaw {:.3} in {odom_frame}", g.x, g.y, g.yaw);
                }
                self.status("new_goal", String::new())
            }
            Err(e) => {
                let e = e.to_string();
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

    pub(super) fn decide_inner(&mut self, now: Instant) -> (Twist, Status) {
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
        // The scan the server reads: while the robot stands still, the mean of the last
        // scans (a noisy lidar's), as escape_sim::Env senses.
        let config = &self.server.spec().config;
        let mut sent = proto_scan(&scan.msg);
        if escape_sim::sensing::Fusion::applies(config) {
            let at_rest = self.odom_twist.is_some_and(|(v, w)| {
                if self.sim_time { v == 0.0 && w == 0.0 } else { v.abs() < 1e-3 && w.abs() < 2e-3 }
            });
            let same_place = self.decided_at.is_some_and(|p| {
                if self.sim_time {
                    p == robot
                } else {
                    (p.x - robot.x).abs() < 1e-3
                        && (p.y - robot.y).abs() < 1e-3
                        && (p.yaw - robot.yaw).abs() < 2e-3
                }
            });
            let mut fused = Vec::new();
            let (min, max) = (scan.msg.range_min, scan.msg.range_max);
            self.fusion.add(&scan.msg.ranges, min, max, at_rest && same_place, config.mask.fuse, &mut fused);
            sent.ranges = fused;
        }
        self.decided_at = Some(robot);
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
                    let motion = self.motion();
                    return match self.server.turn_in_place(&sent, target.yaw as f32, motion) {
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
            scan: Some(sent),
            target: Some(pb::Pose2D { x: target.x as f32, y: target.y as f32, theta: target.yaw as f32 }),
            stochastic: false,
            seq: self.seq,
            mode: pb::ActMode::Default as i32,
            previous_linear_x: self.last_cmd.linear.x as f32,
            previous_angular_z: self.last_cmd.angular.z as f32,
            measured_linear_x: self.odom_twist.map(|t| t.0),
            measured_angular_z: self.odom_twist.map(|t| t.1),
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
