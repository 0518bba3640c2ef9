"""An independent ROS 2 peer for `escape ros2`: Eclipse Cyclone DDS (the `cyclonedds` wheel,
no ROS install) speaking the ROS 2 wire names (topic `rt/scan`, type
`sensor_msgs::msg::dds_::LaserScan_`, ...).

It publishes odometry, goals and scans of several lidar layouts in simulated time (the node
runs with --use-sim-time, so each scan stamp is one control interval), collects the Twist
and the status the node answers for each, and writes them as JSON for tests/ros2.rs, which
asks `escape serve` for the same scans and targets. Last, it prints READY and waits for the
zero Twist and "shutdown" status the node publishes when it is stopped.

With `wall` it checks the node on the wall clock instead (tests/ros2.rs says what).

usage: ros2_peer.py DOMAIN OUT.json [wall]
"""

import json
import math
import random
import sys
import time
from dataclasses import dataclass

from cyclonedds.core import Qos, Policy
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float32, float64, int32, sequence, uint32
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class LaserScan(IdlStruct, typename="sensor_msgs::msg::dds_::LaserScan_"):
    header: Header
    angle_min: float32
    angle_max: float32
    angle_increment: float32
    time_increment: float32
    scan_time: float32
    range_min: float32
    range_max: float32
    ranges: sequence[float32]
    intensities: sequence[float32]


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point
    orientation: Quaternion


@dataclass
class PoseStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseStamped_"):
    header: Header
    pose: Pose


@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose
    covariance: array[float64, 36]


@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3
    angular: Vector3


@dataclass
class TwistWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::TwistWithCovariance_"):
    twist: Twist
    covariance: array[float64, 36]


@dataclass
class Odometry(IdlStruct, typename="nav_msgs::msg::dds_::Odometry_"):
    header: Header
    child_frame_id: str
    pose: PoseWithCovariance
    twist: TwistWithCovariance


@dataclass
class String(IdlStruct, typename="std_msgs::msg::dds_::String_"):
    data: str


@dataclass
class Transform(IdlStruct, typename="geometry_msgs::msg::dds_::Transform_"):
    translation: Vector3
    rotation: Quaternion


@dataclass
class TransformStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TransformStamped_"):
    header: Header
    child_frame_id: str
    transform: Transform


@dataclass
class TFMessage(IdlStruct, typename="tf2_msgs::msg::dds_::TFMessage_"):
    transforms: sequence[TransformStamped]


def stamp(t):
    sec = math.floor(t)
    return Time(sec=sec, nanosec=int(round((t - sec) * 1e9)))


def quat(yaw):
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def pose(x, y, yaw):
    return Pose(position=Point(x=x, y=y, z=0.0), orientation=quat(yaw))


def odometry(t, x, y, yaw):
    """The robot at (x, y, yaw) in odom at time t, standing still."""
    zero = Vector3(x=0.0, y=0.0, z=0.0)
    return Odometry(header=Header(stamp=t, frame_id="odom"), child_frame_id="base_link",
                    pose=PoseWithCovariance(pose=pose(x, y, yaw), covariance=[0.0] * 36),
                    twist=TwistWithCovariance(twist=Twist(linear=zero, angular=zero), covariance=[0.0] * 36))


def wait_for(cond, what, timeout=30.0):
    t = time.time()
    while not cond():
        if time.time() - t > timeout:
            sys.exit(f"ros2_peer: timed out waiting for {what}")
        time.sleep(0.05)


# Lidar layouts robots have: (beams, angle_min, angle_increment, range_max).
LAYOUTS = [
    (360, -math.pi, 2 * math.pi / 360, 8.0),  # a 360-degree scan starting behind
    (500, 0.0, 2 * math.pi / 500, 5.0),  # the simulator's own
    (1081, -2.356, 4.712 / 1080, 10.0),  # a 270-degree scan
    (720, 0.0, -2 * math.pi / 720, 12.0),  # clockwise
]


def room_scan(rng, layout, t):
    n, amin, inc, rmax = layout
    # A rectangular room around the robot, a few readings dropped (REP 117: +inf, NaN).
    hx, hy = rng.uniform(0.5, 2.0), rng.uniform(0.5, 2.0)
    ox, oy = rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2)
    ranges = []
    for i in range(n):
        a = amin + i * inc
        c, s = math.cos(a), math.sin(a)
        d = min((hx - ox) / c if c > 1e-9 else (-hx - ox) / c if c < -1e-9 else 1e9,
                (hy - oy) / s if s > 1e-9 else (-hy - oy) / s if s < -1e-9 else 1e9)
        r = rng.random()
        ranges.append(math.inf if r < 0.02 else math.nan if r < 0.03 else min(d, rmax))
    return LaserScan(header=Header(stamp=stamp(t), frame_id="base_scan"), angle_min=amin,
                     angle_max=amin + (n - 1) * inc, angle_increment=inc, time_increment=0.0,
                     scan_time=0.1, range_min=0.05, range_max=rmax, ranges=ranges, intensities=[])


def wall_clock(dp, scan_w, odom_w, goal_w, cmd_r, status_r, out):
    """The node on the wall clock: a status and a Twist every control interval; zero until
    there is a goal, acting while scans come at 10 Hz, zero again once they stop."""
    rng = random.Random(3)
    log = []  # (seconds since start, phase, state, linear.x, angular.z)
    t0 = time.time()

    def collect(phase, seconds, feed):
        end = time.time() + seconds
        twists = []
        next_feed = time.time()
        while time.time() < end:
            if feed and time.time() >= next_feed:
                now = time.time() - t0 + 100.0
                odom_w.write(odometry(stamp(now), 0.0, 0.0, 0.0))
                scan_w.write(room_scan(rng, LAYOUTS[0], now))
                next_feed += 0.1
            for tw in cmd_r.take(N=10):
                twists.append((tw.linear.x, tw.angular.z))
            for st in status_r.take(N=10):
                st = json.loads(st.data)
                log.append((time.time() - t0, phase, st["state"]))
            time.sleep(0.005)
        return twists

    idle = collect("no_goal", 1.6, False)
    goal_w.write(PoseStamped(header=Header(stamp=stamp(1.0), frame_id="odom"), pose=pose(1.5, 0.5, 0.0)))
    acting = collect("acting", 2.6, True)
    stale = collect("stale", 2.1, False)
    with open(out, "w") as f:
        json.dump({"log": log, "twists": {"no_goal": idle, "acting": acting, "stale": stale}}, f)
    print("READY", flush=True)


def main():
    domain, out = int(sys.argv[1]), sys.argv[2]
    wall = len(sys.argv) > 3 and sys.argv[3] == "wall"
    dp = DomainParticipant(domain)
    reliable = Qos(Policy.Reliability.Reliable(max_blocking_time=duration(seconds=1)), Policy.History.KeepLast(10))
    scan_w = DataWriter(dp, Topic(dp, "rt/scan", LaserScan), qos=reliable)
    odom_w = DataWriter(dp, Topic(dp, "rt/odom", Odometry), qos=reliable)
    goal_w = DataWriter(dp, Topic(dp, "rt/goal_pose", PoseStamped), qos=reliable)
    cmd_r = DataReader(dp, Topic(dp, "rt/cmd_vel", Twist), qos=Qos(Policy.Reliability.Reliable(max_blocking_time=duration(seconds=1)), Policy.History.KeepLast(100)))
    status_r = DataReader(dp, Topic(dp, "rt/escape/status", String), qos=Qos(Policy.Reliability.Reliable(max_blocking_time=duration(seconds=1)), Policy.History.KeepLast(100)))
    for name, e in [("the node's scan reader", scan_w), ("its odometry reader", odom_w), ("its goal reader", goal_w)]:
        wait_for(lambda: e.get_publication_matched_status().current_count > 0, name)
    for name, e in [("the node's cmd_vel writer", cmd_r), ("its status writer", status_r)]:
        wait_for(lambda: e.get_subscription_matched_status().current_count > 0, name)
    time.sleep(0.5)
    if wall:
        wall_clock(dp, scan_w, odom_w, goal_w, cmd_r, status_r, out)
        return

    rng = random.Random(7)
    cases = []
    t = 10.0
    goal = None

    def exchange(scan, odom_pose):
        # Odometry, then the scan of the same stamp; the node answers once per stamp.
        cmd_r.take(N=100)
        status_r.take(N=100)
        odom_w.write(odometry(scan.header.stamp, *odom_pose))
        scan_w.write(scan)
        want = scan.header.stamp.sec + scan.header.stamp.nanosec * 1e-9
        twist, status, t0 = None, None, time.time()
        while twist is None or status is None:
            if time.time() - t0 > 10:
                sys.exit(f"ros2_peer: no answer for the scan stamped {want}")
            for s in status_r.take(N=10):
                st = json.loads(s.data)
                if st.get("scan_stamp") is not None and abs(st["scan_stamp"] - want) < 1e-6:
                    status = st
            if twist is None:
                got = cmd_r.take(N=1)
                if got:
                    twist = got[0]
            time.sleep(0.001)
        return twist, status

    def send_goal(frame, g, t):
        # The node answers a goal at once with a status naming it by its stamp.
        status_r.take(N=100)
        goal_w.write(PoseStamped(header=Header(stamp=stamp(t), frame_id=frame), pose=pose(*g)))
        t0 = time.time()
        while time.time() - t0 < 10:
            for s in status_r.take(N=10):
                st = json.loads(s.data)
                if st.get("goal_stamp") is not None and abs(st["goal_stamp"] - t) < 1e-6:
                    return st
            time.sleep(0.001)
        sys.exit(f"ros2_peer: no status for the goal stamped {t}")

    for i in range(40):
        if i % 8 == 0:
            goal = (rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-math.pi, math.pi))
            cases.append({"kind": "goal", "status": send_goal("odom", goal, t), "goal": goal})
        odom_pose = (rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-math.pi, math.pi))
        layout = LAYOUTS[i % len(LAYOUTS)]
        scan = room_scan(rng, layout, t)
        twist, status = exchange(scan, odom_pose)
        cases.append({
            "kind": "room",
            "angle_min": scan.angle_min, "angle_increment": scan.angle_increment,
            "range_min": scan.range_min, "range_max": scan.range_max,
            "ranges": [r if math.isfinite(r) else ("inf" if r == math.inf else "nan") for r in scan.ranges],
            "odom": odom_pose, "goal": goal,
            "twist": [twist.linear.x, twist.angular.z, twist.linear.y, twist.angular.x],
            "status": status,
        })
        t += 0.5

    # Walls closer than the robot all around: every action masked, a zero Twist.
    n, amin, inc, rmax = LAYOUTS[0]
    tight = LaserScan(header=Header(stamp=stamp(t), frame_id="base_scan"), angle_min=amin,
                      angle_max=amin + (n - 1) * inc, angle_increment=inc, time_increment=0.0, scan_time=0.1,
                      range_min=0.05, range_max=rmax, ranges=[0.06] * n, intensities=[])
    twist, status = exchange(tight, (0.0, 0.0, 0.0))
    cases.append({"kind": "masked", "twist": [twist.linear.x, twist.angular.z, 0.0, 0.0], "status": status})
    t += 0.5

    # A goal in a frame the node cannot place (no TF): refused, and it keeps the old goal.
    cases.append({"kind": "goal_refused", "status": send_goal("map", (5.0, 5.0, 0.0), t)})
    twist, status = exchange(room_scan(rng, LAYOUTS[1], t), (0.0, 0.0, 0.0))
    cases.append({"kind": "map_goal", "twist": [twist.linear.x, twist.angular.z, 0.0, 0.0], "status": status})

    with open(out, "w") as f:
        json.dump({"cases": cases}, f)
    print("READY", flush=True)
    # The node's last words when it is stopped: a zero Twist and the shutdown status.
    t0, stopped, zero = time.time(), False, False
    while not (stopped and zero):
        if time.time() - t0 > 20:
            sys.exit(f"ros2_peer: no shutdown status/zero Twist from the node (status {stopped}, zero {zero})")
        for s in status_r.take(N=10):
            stopped = stopped or json.loads(s.data)["state"] == "shutdown"
        for tw in cmd_r.take(N=10):
            zero = zero or (tw.linear.x == 0.0 and tw.angular.z == 0.0)
        time.sleep(0.01)
    print("SHUTDOWN-SEEN", flush=True)


if __name__ == "__main__":
    main()
