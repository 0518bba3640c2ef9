//! The lidar's mount from `/tf_static` (`escape ros2 --mount-from-tf`): the static transforms
//! a robot's `robot_state_publisher` (or a `static_transform_publisher`) latches, chained from
//! the base frame to the scan's `header.frame_id`, projected onto the floor as `[x, y, yaw]`
//! — what `[lidar] mount` takes.

use crate::msgs::{self, LaserScan, Odometry, TfMessage, TransformStamped};
use crate::{BusArgs, topic};
use anyhow::{Result, bail};
use futures::StreamExt;
use std::collections::HashMap;
use std::time::Duration;

/// Longest chain of frames followed (a robot description nests a few links; a loop stops).
const MAX_DEPTH: usize = 32;

/// The static transforms seen so far: each child frame's parent and pose in it.
#[derive(Debug, Clone, Default)]
pub struct StaticTf {
    parent: HashMap<String, (String, [f64; 3])>,
    /// Why a transform on the chain could not be used (tilted, not finite), by child frame.
    refused: HashMap<String, String>,
}

/// `frame` without a leading `/` (tf2 refuses it; older publishers still write it).
fn name(frame: &str) -> &str {
    frame.strip_prefix('/').unwrap_or(frame)
}

impl StaticTf {
    /// Takes the transforms of one `/tf_static` message (a later one for the same child
    /// replaces the earlier, as tf2's buffer does).
    pub fn add(&mut self, msg: &TfMessage) {
        for t in &msg.transforms {
            self.add_one(t);
        }
    }

    fn add_one(&mut self, t: &TransformStamped) {
        let child = name(&t.child_frame_id).to_string();
        let parent = name(&t.header.frame_id).to_string();
        let tr = t.transform.translation;
        let q = t.transform.rotation;
        let norm = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt();
        let planar = norm.is_finite() && norm > 1e-9 && (q.x.abs() + q.y.abs()) / norm < 1e-3;
        match q.yaw() {
            Some(yaw) if planar && tr.x.is_finite() && tr.y.is_finite() => {
                self.refused.remove(&child);
                self.parent.insert(child, (parent, [tr.x, tr.y, yaw]));
            }
            _ => {
                let why = if planar || !norm.is_finite() {
                    format!("{parent} -> {child}: not finite ({tr:?}, {q:?})")
                } else {
                    format!(
                        "{parent} -> {child}: rotated about x or y ({q:?}): a tilted or upside-down lidar's \
                         scan is not a floor-plane scan; give lidar_mount as a parameter"
                    )
                };
                self.parent.remove(&child);
                self.refused.insert(child, why);
            }
        }
    }

    /// `frame`'s pose in `base` (`[x, y, yaw]`, metres and radians) when the chain between
    /// them is known; an error when a transform on it was refused or the chain loops.
    pub fn mount(&self, base: &str, frame: &str) -> Result<Option<[f64; 3]>> {
        let (base, mut at) = (name(base), name(frame));
        // frame in base = T(base, p1) ∘ ... ∘ T(pk, frame): built from the frame upwards.
        let (mut x, mut y, mut yaw) = (0.0f64, 0.0f64, 0.0f64);
        for _ in 0..MAX_DEPTH {
            if at == base {
                return Ok(Some([x, y, yaw.sin().atan2(yaw.cos())]));
            }
            if let Some(why) = self.refused.get(at) {
                bail!("/tf_static {why}");
            }
            let Some((parent, [px, py, pyaw])) = self.parent.get(at) else { return Ok(None) };
            let (s, c) = pyaw.sin_cos();
            (x, y, yaw) = (px + c * x - s * y, py + s * x + c * y, pyaw + yaw);
            at = parent;
        }
        bail!("/tf_static: more than {MAX_DEPTH} frames from {frame} without reaching {base} (a loop?)")
    }

    /// The frames known, for an error message.
    pub fn frames(&self) -> Vec<String> {
        let mut v: Vec<String> = self.parent.iter().map(|(c, (p, _))| format!("{p} -> {c}")).collect();
        v.sort();
        v
    }
}

/// `/tf_static`'s QoS (as tf2_ros' StaticTransformBroadcaster): reliable, transient local,
/// so a node that starts later still gets the transforms.
pub fn static_qos() -> ros2_client::QosProfile {
    ros2_client::QosProfile::publisher_default()
        .durability(ros2_client::qos::Durability::TransientLocal)
        .history(ros2_client::qos::History::KeepLast { depth: 100 })
}

/// The `/tf_static` message that puts `frame` at `mount` (`[x, y, yaw]`) on `base`.
pub fn mount_message(base: &str, frame: &str, mount: [f32; 3], height: f64) -> TfMessage {
    TfMessage {
        transforms: vec![TransformStamped {
            header: msgs::Header { frame_id: base.into(), ..msgs::Header::default() },
            child_frame_id: frame.into(),
            transform: msgs::Transform {
                translation: msgs::Vector3 { x: mount[0] as f64, y: mount[1] as f64, z: height },
                rotation: msgs::Quaternion::from_yaw(mount[2] as f64),
            },
        }],
    }
}

/// What [`wait_for_mount`] found: the mount, and the newest scan and odometry it read while
/// waiting (for the controller, so that nothing the robot sent is lost).
pub struct Waited {
    pub mount: [f64; 3],
    pub scan: Option<LaserScan>,
    pub odom: Option<Odometry>,
}

/// Waits (at most `timeout`) for a scan on `scans`, to learn its frame, and for
/// `/tf_static` to chain `bus.base_frame` to it; returns the mount, `[x, y, yaw]`.
pub async fn wait_for_mount(
    node: &mut ros2_client::Node,
    bus: &BusArgs,
    scans: &ros2_client::Subscription<LaserScan>,
    odoms: &ros2_client::Subscription<Odometry>,
    timeout: Duration,
) -> Result<Waited> {
    let qos = static_qos();
    let tf_t = topic(node, "/tf_static", msgs::tf_message_type(), &qos)?;
    let tfs = node
        .create_subscription::<TfMessage>(&tf_t, Some(qos))
        .map_err(|e| anyhow::anyhow!("/tf_static: {e:?}"))?;
    let mut tf_s = std::pin::pin!(tfs.async_stream());
    let mut scan_s = std::pin::pin!(scans.async_stream());
    let mut odom_s = std::pin::pin!(odoms.async_stream());
    let mut known = StaticTf::default();
    let (mut scan, mut odom) = (None::<LaserScan>, None);
    let deadline = tokio::time::sleep(timeout);
    tokio::pin!(deadline);
    tracing::info!(
        "--mount-from-tf: waiting up to {:.0} s for a scan on {} and /tf_static from {} to its frame; \
         nothing is driven until then",
        timeout.as_secs_f64(),
        bus.scan_topic,
        bus.base_frame
    );
    loop {
        tokio::select! {
            _ = &mut deadline => {
                let what = match &scan {
                    None => format!("no scan on {} (its header.frame_id names the lidar's frame)", bus.scan_topic),
                    Some(s) => format!(
                        "no transform {} -> {} on /tf_static (static transforms seen: {})",
                        bus.base_frame,
                        s.header.frame_id,
                        if known.frames().is_empty() { "none".to_string() } else { known.frames().join(", ") }
                    ),
                };
                bail!(
                    "--mount-from-tf: {what} within {:.0} s (--tf-timeout); or give -p lidar_mount:=\"[x, y, yaw]\"",
                    timeout.as_secs_f64()
                );
            }
            m = tf_s.next() => match m {
                Some(Ok((msg, _))) => known.add(&msg),
                Some(Err(e)) => tracing::warn!("/tf_static: undecodable: {e:?}"),
                None => bail!("the /tf_static subscription ended"),
            },
            m = scan_s.next() => match m {
                Some(Ok((s, _))) => scan = Some(s),
                Some(Err(e)) => tracing::warn!("{}: undecodable: {e:?}", bus.scan_topic),
                None => bail!("the scan subscription ended"),
            },
            m = odom_s.next() => match m {
                Some(Ok((o, _))) => odom = Some(o),
                Some(Err(e)) => tracing::warn!("{}: undecodable: {e:?}", bus.odom_topic),
                None => bail!("the odometry subscription ended"),
            },
        }
        if let Some(s) = &scan
            && let Some(m) = known.mount(&bus.base_frame, &s.header.frame_id)?
        {
            tracing::info!(
                "lidar mount from /tf_static: {} -> {} = [{:.4}, {:.4}, {:.4}] (x, y m; yaw rad)",
                bus.base_frame,
                s.header.frame_id,
                m[0],
                m[1],
                m[2]
            );
            return Ok(Waited { mount: m, scan, odom });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::{Header, Quaternion, Transform, Vector3};

    fn t(parent: &str, child: &str, x: f64, y: f64, yaw: f64) -> TransformStamped {
        TransformStamped {
            header: Header { frame_id: parent.into(), ..Header::default() },
            child_frame_id: child.into(),
            transform: Transform {
                translation: Vector3 { x, y, z: 0.2 },
                rotation: Quaternion::from_yaw(yaw),
            },
        }
    }

    #[test]
    fn a_chain_of_static_transforms_gives_the_lidars_pose_on_the_base() {
        let mut tf = StaticTf::default();
        // base_footprint -> base_link (up, no offset) -> laser_mount (5 cm ahead, turned a
        // quarter left) -> laser (2 cm ahead of the mount, in the mount's frame: +y of base).
        tf.add(&TfMessage {
            transforms: vec![
                t("base_footprint", "base_link", 0.0, 0.0, 0.0),
                t("base_link", "laser_mount", 0.05, 0.0, std::f64::consts::FRAC_PI_2),
            ],
        });
        assert_eq!(tf.mount("base_footprint", "laser").unwrap(), None, "not yet");
        tf.add(&TfMessage { transforms: vec![t("/laser_mount", "laser", 0.02, 0.0, 0.0)] });
        let m = tf.mount("base_footprint", "laser").unwrap().unwrap();
        assert!((m[0] - 0.05).abs() < 1e-12 && (m[1] - 0.02).abs() < 1e-12, "{m:?}");
        assert!((m[2] - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert_eq!(tf.mount("base_link", "base_link").unwrap(), Some([0.0, 0.0, 0.0]));
        // An upside-down lidar is refused with the reason, not read as a floor scan.
        let mut flipped = t("base_link", "laser", 0.0, 0.0, 0.0);
        flipped.transform.rotation = Quaternion { x: 1.0, y: 0.0, z: 0.0, w: 0.0 };
        tf.add(&TfMessage { transforms: vec![flipped] });
        let e = tf.mount("base_footprint", "laser").unwrap_err().to_string();
        assert!(e.contains("upside-down") && e.contains("lidar_mount"), "{e}");
        // A loop ends.
        let mut lp = StaticTf::default();
        lp.add(&TfMessage { transforms: vec![t("a", "b", 0.0, 0.0, 0.0), t("b", "a", 0.0, 0.0, 0.0)] });
        assert!(lp.mount("base_link", "a").unwrap_err().to_string().contains("loop"));
    }
}
