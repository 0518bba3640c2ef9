"""rosbag2 MCAP files for `escape eval --bag`, written without the project's code.

  ros2_bag.py record DOMAIN OUT.mcap
      Records /scan (sensor_msgs/msg/LaserScan) and /odom (nav_msgs/msg/Odometry) from a DDS
      domain with Eclipse Cyclone DDS, as `ros2 bag record -s mcap --use-sim-time` does: each
      message's serialized CDR as it came, schemas in ros2msg, zstd chunks, log time from the
      header stamp. Stops 3 s after the last message (or after 300 s); prints the counts.

  ros2_bag.py synthetic OUT.mcap corridor|wall|two-scans|no-scan
      A recording with a real lidar's conventions, serialized by mcap_ros2's own CDR writer:
      a 270-degree lidar (angle_min -135 deg, 1 deg steps, 0.12-3.5 m), no return as +inf,
      dropouts as 0 (LDS-0x drivers), 1 cm of Gaussian noise, at 10 Hz; odometry at 20 Hz.
      `corridor`: 0.8 m wide, the robot drives down it at 0.2 m/s for 10 s.
      `wall`: a wall 0.3 m ahead of the centre while odometry says 0.25 m/s forward (the
      motion the mask must refuse). `two-scans`: the corridor on /scan and /scan_front.
      `no-scan`: odometry only.
"""

import math
import random
import sys
import time

# The definitions a message's own refer to, as rosbag2 writes them after it.
HEADER = """================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""

LASER_SCAN = """std_msgs/Header header
float32 angle_min
float32 angle_max
float32 angle_increment
float32 time_increment
float32 scan_time
float32 range_min
float32 range_max
float32[] ranges
float32[] intensities
""" + HEADER

ODOMETRY = """std_msgs/Header header
string child_frame_id
geometry_msgs/PoseWithCovariance pose
geometry_msgs/TwistWithCovariance twist
""" + HEADER + """================================================================================
MSG: geometry_msgs/PoseWithCovariance
geometry_msgs/Pose pose
float64[36] covariance
================================================================================
MSG: geometry_msgs/Pose
geometry_msgs/Point position
geometry_msgs/Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
================================================================================
MSG: geometry_msgs/TwistWithCovariance
geometry_msgs/Twist twist
float64[36] covariance
================================================================================
MSG: geometry_msgs/Twist
geometry_msgs/Vector3 linear
geometry_msgs/Vector3 angular
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
"""


def record(domain, out):
    from cyclonedds.core import Policy, Qos
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic
    from cyclonedds.util import duration
    from mcap.writer import Writer

    sys.path.insert(0, __file__.rsplit("/", 1)[0])
    from ros2_peer import LaserScan, Odometry

    dp = DomainParticipant(int(domain))
    qos = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(50))
    readers = {
        "/scan": (DataReader(dp, Topic(dp, "rt/scan", LaserScan), qos=qos), "sensor_msgs/msg/LaserScan", LASER_SCAN),
        "/odom": (DataReader(dp, Topic(dp, "rt/odom", Odometry), qos=qos), "nav_msgs/msg/Odometry", ODOMETRY),
    }
    f = open(out, "wb")
    w = Writer(f)
    w.start(profile="ros2", library="tests/ros2_bag.py")
    channels = {}
    for topic, (_, name, text) in readers.items():
        schema = w.register_schema(name=name, encoding="ros2msg", data=text.encode())
        channels[topic] = w.register_channel(topic=topic, message_encoding="cdr", schema_id=schema)
    counts = {t: 0 for t in readers}
    start, last = time.monotonic(), None
    while time.monotonic() - start < 300:
        got = False
        for topic, (reader, _, _) in readers.items():
            for m in reader.take(N=50):
                if not hasattr(m, "header"):
                    continue  # an InvalidSample: a writer went away, not a message
                s = m.header.stamp
                t = s.sec * 1_000_000_000 + s.nanosec
                w.add_message(channel_id=channels[topic], log_time=t, publish_time=t, data=m.serialize(),
                              sequence=counts[topic])
                counts[topic] += 1
                got = True
        if got:
            last = time.monotonic()
        elif last is not None and time.monotonic() - last > 3.0:
            break
        time.sleep(0.005)
    w.finish()
    f.close()
    print(f"recorded {counts['/scan']} scans, {counts['/odom']} odometry")


def quat(yaw):
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}


def header(t, frame):
    sec = math.floor(t)
    return {"stamp": {"sec": sec, "nanosec": int(round((t - sec) * 1e9))}, "frame_id": frame}


def ray_segments(x, y, a, segments):
    """Nearest hit of the ray from (x, y) at angle a on the segments, or inf."""
    dx, dy = math.cos(a), math.sin(a)
    best = math.inf
    for (x1, y1, x2, y2) in segments:
        ex, ey = x2 - x1, y2 - y1
        den = dx * ey - dy * ex
        if abs(den) < 1e-12:
            continue
        t = ((x1 - x) * ey - (y1 - y) * ex) / den
        u = ((x1 - x) * dy - (y1 - y) * dx) / den
        if t > 0 and 0 <= u <= 1:
            best = min(best, t)
    return best


def synthetic(out, kind):
    from mcap_ros2.writer import Writer

    rng = random.Random(5)
    beams, amin, inc = 271, -0.75 * math.pi, math.radians(1.0)
    rmin, rmax = 0.12, 3.5
    segments = [(-1.0, 0.4, 8.0, 0.4), (-1.0, -0.4, 8.0, -0.4), (-1.0, -0.4, -1.0, 0.4)]
    speed, seconds = 0.2, 10.0
    if kind == "wall":
        segments.append((0.3, -0.4, 0.3, 0.4))
        speed, seconds = 0.25, 3.0
    with open(out, "wb") as f:
        w = Writer(f)
        scan_schema = w.register_msgdef("sensor_msgs/msg/LaserScan", LASER_SCAN)
        odom_schema = w.register_msgdef("nav_msgs/msg/Odometry", ODOMETRY)
        t0 = 1_700_000_000.0
        for i in range(int(seconds * 20) + 1):
            t = i / 20
            # The wall bag's robot does not get anywhere (odometry reports the wheels).
            x = 0.0 if kind == "wall" else speed * t
            stamp_ns = int((t0 + t) * 1e9)
            odom = {
                "header": header(t0 + t, "odom"), "child_frame_id": "base_link",
                "pose": {"pose": {"position": {"x": x, "y": 0.0, "z": 0.0}, "orientation": quat(0.0)},
                         "covariance": [0.0] * 36},
                "twist": {"twist": {"linear": {"x": speed, "y": 0.0, "z": 0.0},
                                    "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
                          "covariance": [0.0] * 36},
            }
            w.write_message("/odom", odom_schema, odom, log_time=stamp_ns, publish_time=stamp_ns)
            if kind == "no-scan" or i % 2:
                continue
            ranges = []
            for j in range(beams):
                r = ray_segments(x, 0.0, amin + j * inc, segments)
                if rng.random() < 0.02:
                    r = 0.0  # a dropout, as LDS-0x drivers report it
                elif r > rmax:
                    r = math.inf  # no return (REP 117)
                else:
                    r = max(rmin, r + rng.gauss(0.0, 0.01))
                ranges.append(r)
            scan = {
                "header": header(t0 + t, "base_scan"), "angle_min": amin, "angle_max": amin + (beams - 1) * inc,
                "angle_increment": inc, "time_increment": 0.0, "scan_time": 0.1, "range_min": rmin,
                "range_max": rmax, "ranges": ranges, "intensities": [],
            }
            w.write_message("/scan", scan_schema, scan, log_time=stamp_ns, publish_time=stamp_ns)
            if kind == "two-scans":
                w.write_message("/scan_front", scan_schema, scan, log_time=stamp_ns, publish_time=stamp_ns)
        w.finish()
    print(f"wrote {out} ({kind})")


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "record":
        record(sys.argv[2], sys.argv[3])
    elif len(sys.argv) == 4 and sys.argv[1] == "synthetic":
        synthetic(sys.argv[2], sys.argv[3])
    else:
        sys.exit(__doc__)
