"""An acceleration-limited robot base for `escape ros2`, written without any of the project's
code: Eclipse Cyclone DDS (the `cyclonedds` wheel) speaking the ROS 2 wire names, its own
world of chair legs in a room, its own 360-beam ray cast (an LDS-like lidar: 0.12-3.5 m,
beam 0 behind the robot, +inf for no return) and its own unicycle, which ramps to each
Twist at TurtleBot3's Nav2 limits (2.5 m/s², 3.2 rad/s², up and down) and starts it
100 ms late, the previous Twist running meanwhile. Nothing enforces a mask: a footprint
that touches a leg or a wall ends the episode as a collision.

Per episode: a chair (four legs 2 cm across, 0.46 m apart) over the robot, a few more legs
around, a goal 1.0-1.4 m away in a random direction; in simulated time (the node runs with
--use-sim-time), per 0.5 s interval it publishes odometry (pose and the base's actual
twist) and a scan, waits for /cmd_vel, and drives it. It writes every episode's outcome
and step count as JSON and prints one line per episode and a summary.

With --mount X,Y,YAW the lidar sits there on the robot (frame "laser", latched on /tf_static
as base_link -> lidar_mount (turned a quarter further) -> laser (turned back), the way a
robot description chains links), and with
--scan-time T it turns once in T seconds: beam i is cast from where the robot was when the
beam was taken, the scan stamped at its first beam, time_increment = T / beams (what a
rotating lidar's driver reports).

usage: ros2_base.py DOMAIN OUT.json [EPISODES] [SEED] [--mount X,Y,YAW] [--scan-time T]
"""

import argparse
import json
import math
import random
import sys
import time

from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

from ros2_peer import (Header, LaserScan, Odometry, PoseStamped, PoseWithCovariance, String, TFMessage, Transform,
                       TransformStamped, Twist, TwistWithCovariance, Vector3, pose, quat, stamp, wait_for)


HALF = 0.175  # the robot: a 0.35 m square, rotation centre at its middle
ACCEL_V, ACCEL_W = 2.5, 3.2  # TurtleBot3's velocity_smoother limits, m/s² and rad/s²
LATENCY = 0.1  # s from the scan until its Twist takes effect
DT = 0.5  # the node's control interval
H = 0.005  # integration step, s
BEAMS, RANGE_MIN, RANGE_MAX = 360, 0.12, 3.5
ROOM = 1.6  # walls at +-ROOM m


def world(rng):
    legs = [(sx * 0.23, sy * 0.23, 0.01) for sx in (-1, 1) for sy in (-1, 1)]
    for _ in range(3):
        a, d = rng.uniform(-math.pi, math.pi), rng.uniform(0.6, 1.1)
        legs.append((d * math.cos(a), d * math.sin(a), 0.012))
    return legs


def collides(x, y, yaw, legs):
    c, s = math.cos(yaw), math.sin(yaw)
    for lx, ly, r in legs:
        dx, dy = lx - x, ly - y
        px, py = c * dx + s * dy, -s * dx + c * dy  # the leg in the robot's frame
        qx, qy = max(abs(px) - HALF, 0.0), max(abs(py) - HALF, 0.0)
        if qx * qx + qy * qy < r * r:
            return True
    for cx, cy in ((HALF, HALF), (HALF, -HALF), (-HALF, HALF), (-HALF, -HALF)):
        wx, wy = x + c * cx - s * cy, y + s * cx + c * cy
        if abs(wx) > ROOM or abs(wy) > ROOM:
            return True
    return False


def cast(x, y, a, legs):
    dx, dy = math.cos(a), math.sin(a)
    best = math.inf
    for lx, ly, r in legs:  # ray-circle
        fx, fy = x - lx, y - ly
        b = fx * dx + fy * dy
        q = b * b - (fx * fx + fy * fy - r * r)
        if q >= 0:
            d = -b - math.sqrt(q)
            if d > 0:
                best = min(best, d)
    for o, dd in ((x, dx), (y, dy)):  # the room's walls
        if abs(dd) > 1e-9:
            d = ((ROOM if dd > 0 else -ROOM) - o) / dd
            best = min(best, d)
    return best if RANGE_MIN <= best <= RANGE_MAX else math.inf


def scan(path, legs, t, mount, scan_time):
    """The scan finished at time t; path(tau) is the robot's pose tau seconds before."""
    amin, inc = -math.pi, 2 * math.pi / BEAMS
    mx, my, myaw = mount
    ranges = []
    for i in range(BEAMS):
        x, y, yaw = path(scan_time * (BEAMS - 1 - i) / BEAMS)
        c, s = math.cos(yaw), math.sin(yaw)
        ranges.append(cast(x + c * mx - s * my, y + s * mx + c * my, yaw + myaw + amin + i * inc, legs))
    first = t - scan_time * (BEAMS - 1) / BEAMS
    return LaserScan(header=Header(stamp=stamp(first), frame_id="laser" if any(mount) else "base_scan"),
                     angle_min=amin, angle_max=amin + (BEAMS - 1) * inc, angle_increment=inc,
                     time_increment=scan_time / BEAMS, scan_time=DT, range_min=RANGE_MIN, range_max=RANGE_MAX,
                     ranges=ranges, intensities=[]), first


def toward(cur, target, rate, h):
    return cur + max(-rate * h, min(rate * h, target - cur))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("domain", type=int)
    ap.add_argument("out")
    ap.add_argument("episodes", type=int, nargs="?", default=16)
    ap.add_argument("seed", type=int, nargs="?", default=11)
    ap.add_argument("--mount", default="0,0,0")
    ap.add_argument("--scan-time", type=float, default=0.0)
    opts = ap.parse_args()
    domain, out, episodes = opts.domain, opts.out, opts.episodes
    rng = random.Random(opts.seed)
    mount = tuple(float(v) for v in opts.mount.split(","))
    dp = DomainParticipant(domain)
    if any(mount):
        latched = Qos(Policy.Reliability.Reliable(max_blocking_time=duration(seconds=1)),
                      Policy.Durability.TransientLocal, Policy.History.KeepLast(1))
        tf_w = DataWriter(dp, Topic(dp, "rt/tf_static", TFMessage), qos=latched)
        zero = Vector3(x=0.0, y=0.0, z=0.0)
        tf_w.write(TFMessage(transforms=[
            TransformStamped(header=Header(stamp=stamp(0.0), frame_id="base_link"), child_frame_id="lidar_mount",
                             transform=Transform(translation=Vector3(x=mount[0], y=mount[1], z=0.15),
                                                 rotation=quat(mount[2] + math.pi / 2))),
            TransformStamped(header=Header(stamp=stamp(0.0), frame_id="lidar_mount"), child_frame_id="laser",
                             transform=Transform(translation=zero, rotation=quat(-math.pi / 2))),
        ]))
    reliable = Qos(Policy.Reliability.Reliable(max_blocking_time=duration(seconds=1)), Policy.History.KeepLast(10))
    scan_w = DataWriter(dp, Topic(dp, "rt/scan", LaserScan), qos=reliable)
    odom_w = DataWriter(dp, Topic(dp, "rt/odom", Odometry), qos=reliable)
    goal_w = DataWriter(dp, Topic(dp, "rt/goal_pose", PoseStamped), qos=reliable)
    keep = Qos(Policy.Reliability.Reliable(max_blocking_time=duration(seconds=1)), Policy.History.KeepLast(100))
    cmd_r = DataReader(dp, Topic(dp, "rt/cmd_vel", Twist), qos=keep)
    status_r = DataReader(dp, Topic(dp, "rt/escape/status", String), qos=keep)
    for name, e in [("the node's scan reader", scan_w), ("its odometry reader", odom_w), ("its goal reader", goal_w)]:
        wait_for(lambda: e.get_publication_matched_status().current_count > 0, name)
    for name, e in [("the node's cmd_vel writer", cmd_r), ("its status writer", status_r)]:
        wait_for(lambda: e.get_subscription_matched_status().current_count > 0, name)
    t = 10.0
    if any(mount):
        # A real lidar streams from boot: one scan of the empty room before the first episode
        # (a node that takes its mount from /tf_static learns the lidar's frame from it).
        scan_w.write(scan(lambda tau: (0.0, 0.0, 0.0), [], t - DT, mount, opts.scan_time)[0])
    time.sleep(0.5)

    results = []
    for ep in range(episodes):
        legs = world(rng)
        x, y, yaw = rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), rng.uniform(-math.pi, math.pi)
        while True:
            a, d = rng.uniform(-math.pi, math.pi), rng.uniform(1.0, 1.4)
            goal = (d * math.cos(a), d * math.sin(a), rng.uniform(-math.pi, math.pi))
            if not collides(*goal, legs):
                break
        v = w = 0.0  # the base's actual velocity
        prev = (0.0, 0.0)  # the Twist it holds
        trail = [(x, y, yaw)]  # the last interval's poses, H apart, the newest last
        status_r.take(N=100)
        goal_w.write(PoseStamped(header=Header(stamp=stamp(t), frame_id="odom"), pose=pose(*goal)))
        t0 = time.time()
        confirmed = False
        while not confirmed:
            if time.time() - t0 > 10:
                sys.exit(f"ros2_base: no status for the goal of episode {ep}")
            for s in status_r.take(N=10):
                st = json.loads(s.data)
                confirmed = confirmed or (st.get("goal_stamp") is not None and abs(st["goal_stamp"] - t) < 1e-6)
            time.sleep(0.001)
        t += DT
        outcome, steps = "timeout", 0
        while steps < 120:
            cmd_r.take(N=100)
            status_r.take(N=100)
            zero = Vector3(x=0.0, y=0.0, z=0.0)
            twist = Twist(linear=Vector3(x=v, y=0.0, z=0.0), angular=Vector3(x=0.0, y=0.0, z=w))
            odom_w.write(Odometry(header=Header(stamp=stamp(t), frame_id="odom"), child_frame_id="base_link",
                                  pose=PoseWithCovariance(pose=pose(x, y, yaw), covariance=[0.0] * 36),
                                  twist=TwistWithCovariance(twist=twist if steps else Twist(linear=zero, angular=zero),
                                                            covariance=[0.0] * 36)))
            path = lambda tau: trail[max(0, len(trail) - 1 - round(tau / H))]
            msg, scan_stamp = scan(path, legs, t, mount, opts.scan_time)
            scan_w.write(msg)
            got, state, t0 = None, None, time.time()
            while got is None or state is None:
                if time.time() - t0 > 10:
                    sys.exit(f"ros2_base: no Twist for the scan of episode {ep} step {steps}")
                if got is None:
                    g = cmd_r.take(N=1)
                    got = (g[0].linear.x, g[0].angular.z) if g else None
                for s in status_r.take(N=10):
                    st = json.loads(s.data)
                    if st.get("scan_stamp") is not None and abs(st["scan_stamp"] - scan_stamp) < 1e-6:
                        state = st["state"]
                time.sleep(0.0005)
            if state == "reached":
                outcome = "success"
                break
            steps += 1
            hit = False
            trail = [(x, y, yaw)]
            for i in range(round(DT / H)):
                target = prev if i * H < LATENCY else got
                nv, nw = toward(v, target[0], ACCEL_V, H), toward(w, target[1], ACCEL_W, H)
                vm, wm = 0.5 * (v + nv), 0.5 * (w + nw)
                x += vm * math.cos(yaw + 0.5 * wm * H) * H
                y += vm * math.sin(yaw + 0.5 * wm * H) * H
                yaw += wm * H
                v, w = nv, nw
                trail.append((x, y, yaw))
                if collides(x, y, yaw, legs):
                    hit = True
                    break
            prev = got
            t += DT
            if hit:
                outcome = "collision"
                break
        results.append({"episode": ep, "outcome": outcome, "steps": steps})
        print(f"episode {ep}: {outcome} after {steps} steps", flush=True)
        t += DT
    summary = {k: sum(r["outcome"] == k for r in results) for k in ("success", "collision", "timeout")}
    with open(out, "w") as f:
        json.dump({"results": results, "summary": summary}, f)
    print(f"ros2_base: {episodes} episodes: {summary}", flush=True)


if __name__ == "__main__":
    main()
