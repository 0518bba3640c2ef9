//! The ROS 2 messages the node speaks, as plain serde structs in the field order of their
//! IDL (that order is the CDR wire layout), each with the type name ROS 2 gives it.
//! Only what the node and the simulated robot use: `sensor_msgs/LaserScan`,
//! `nav_msgs/Odometry`, `geometry_msgs/{PoseStamped, Twist, TwistStamped}`, `std_msgs/String`,
//! `tf2_msgs/TFMessage`.

use ros2_client::MessageTypeName;
use serde::{Deserialize, Serialize};

/// `builtin_interfaces/Time`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    pub fn from_secs(s: f64) -> Self {
        let s = s.max(0.0);
        let sec = s.floor();
        Self { sec: sec.min(i32::MAX as f64) as i32, nanosec: (((s - sec) * 1e9) as u32).min(999_999_999) }
    }

    pub fn secs(&self) -> f64 {
        self.sec as f64 + self.nanosec as f64 * 1e-9
    }
}

/// `std_msgs/Header`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `sensor_msgs/LaserScan` (REP 117 for the special range values).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LaserScan {
    pub header: Header,
    pub angle_min: f32,
    pub angle_max: f32,
    pub angle_increment: f32,
    pub time_increment: f32,
    pub scan_time: f32,
    pub range_min: f32,
    pub range_max: f32,
    pub ranges: Vec<f32>,
    pub intensities: Vec<f32>,
}

/// `geometry_msgs/Point` and `geometry_msgs/Vector3` (the same layout).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Self { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }
    }
}

impl Quaternion {
    /// A rotation about z (REP 103: counter-clockwise seen from above).
    pub fn from_yaw(yaw: f64) -> Self {
        let h = yaw * 0.5;
        Self { x: 0.0, y: 0.0, z: h.sin(), w: h.cos() }
    }

    /// The heading about z, radians in (-pi, pi]; None when the quaternion is not finite
    /// or is zero (not a rotation).
    pub fn yaw(&self) -> Option<f64> {
        let Quaternion { x, y, z, w } = *self;
        let n = x * x + y * y + z * z + w * w;
        if !n.is_finite() || n < 1e-12 {
            return None;
        }
        Some((2.0 * (w * z + x * y)).atan2(n - 2.0 * (y * y + z * z)))
    }
}

/// `geometry_msgs/Pose`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: Vector3,
    pub orientation: Quaternion,
}

/// `geometry_msgs/PoseStamped` (what RViz's "2D Goal Pose" publishes on `/goal_pose`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Pose,
}

/// A `float64[36]` row-major covariance (serde's arrays stop at 32, so in two parts; the
/// CDR layout is the same 36 doubles).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Covariance(pub [f64; 32], pub [f64; 4]);

impl Default for Covariance {
    fn default() -> Self {
        Self([0.0; 32], [0.0; 4])
    }
}

/// `geometry_msgs/PoseWithCovariance`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseWithCovariance {
    pub pose: Pose,
    pub covariance: Covariance,
}

/// `geometry_msgs/Twist` (REP 103: linear.x forward m/s, angular.z counter-clockwise rad/s).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Twist {
    pub linear: Vector3,
    pub angular: Vector3,
}

impl Twist {
    pub fn new(linear_x: f64, angular_z: f64) -> Self {
        Self {
            linear: Vector3 { x: linear_x, ..Vector3::default() },
            angular: Vector3 { z: angular_z, ..Vector3::default() },
        }
    }

    pub fn is_zero(&self) -> bool {
        [self.linear.x, self.linear.y, self.linear.z, self.angular.x, self.angular.y, self.angular.z]
            .iter()
            .all(|v| *v == 0.0)
    }
}

/// `geometry_msgs/TwistStamped`: the command as ros2_control's diff_drive_controller takes it
/// on Jazzy and later (`escape ros2 --cmd-vel-stamped`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TwistStamped {
    pub header: Header,
    pub twist: Twist,
}

/// `geometry_msgs/TwistWithCovariance`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct TwistWithCovariance {
    pub twist: Twist,
    pub covariance: Covariance,
}

/// `nav_msgs/Odometry`: the pose in `header.frame_id` (odom, REP 105), the twist in
/// `child_frame_id` (base_link).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Odometry {
    pub header: Header,
    pub child_frame_id: String,
    pub pose: PoseWithCovariance,
    pub twist: TwistWithCovariance,
}

/// `std_msgs/String`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StringMsg {
    pub data: String,
}

/// `geometry_msgs/Transform`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

/// `geometry_msgs/TransformStamped`: `child_frame_id`'s pose in `header.frame_id`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}

/// `tf2_msgs/TFMessage` (what `/tf_static` carries).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TfMessage {
    pub transforms: Vec<TransformStamped>,
}

pub fn tf_message_type() -> MessageTypeName {
    MessageTypeName::new("tf2_msgs", "TFMessage")
}
pub fn laser_scan_type() -> MessageTypeName {
    MessageTypeName::new("sensor_msgs", "LaserScan")
}
pub fn odometry_type() -> MessageTypeName {
    MessageTypeName::new("nav_msgs", "Odometry")
}
pub fn pose_stamped_type() -> MessageTypeName {
    MessageTypeName::new("geometry_msgs", "PoseStamped")
}
pub fn twist_type() -> MessageTypeName {
    MessageTypeName::new("geometry_msgs", "Twist")
}
pub fn twist_stamped_type() -> MessageTypeName {
    MessageTypeName::new("geometry_msgs", "TwistStamped")
}
pub fn string_type() -> MessageTypeName {
    MessageTypeName::new("std_msgs", "String")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yaw_round_trips_and_bad_quaternions_are_refused() {
        for yaw in [-3.0, -1.0, 0.0, 0.5, 3.1] {
            let q = Quaternion::from_yaw(yaw);
            assert!((q.yaw().unwrap() - yaw).abs() < 1e-12, "{yaw}");
        }
        // Not normalised: the same heading.
        let q = Quaternion::from_yaw(1.0);
        let q2 = Quaternion { x: q.x * 3.0, y: q.y * 3.0, z: q.z * 3.0, w: q.w * 3.0 };
        assert!((q2.yaw().unwrap() - 1.0).abs() < 1e-12);
        assert_eq!(Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 0.0 }.yaw(), None);
        assert_eq!(Quaternion { x: f64::NAN, ..Quaternion::default() }.yaw(), None);
    }

    #[test]
    fn time_from_seconds() {
        let t = Time::from_secs(12.25);
        assert_eq!((t.sec, t.nanosec), (12, 250_000_000));
        assert!((t.secs() - 12.25).abs() < 1e-9);
        assert_eq!(Time::from_secs(-1.0), Time::default());
    }
}
