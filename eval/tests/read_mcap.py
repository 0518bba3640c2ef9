"""Reads an escape MCAP log with the independent Python `mcap` reader (and the protobuf
decoder of `mcap-protobuf-support`) and checks it against what the simulator wrote.

usage: python3 read_mcap.py LOG.mcap EXPECTED.json
EXPECTED: {"steps": [n per episode], "first_scan": [500 ranges], "beams": 500,
           "footprint": ["cube" | "cylinder" | "line_loop", [numbers]] (optional)}
Prints a JSON summary on success; exits non-zero with a message on any mismatch.
"""
import json
import math
import sys

from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


class JsonDecoderFactory(McapDecoderFactory):
    """JSON messages (our numeric channels) decode to dicts."""

    def decoder_for(self, message_encoding, schema):
        if message_encoding != "json":
            return None
        return lambda data: json.loads(data)


def footprint_of(entity):
    """("cube", [x, y]) / ("cylinder", [diameter]) / ("line_loop", [x0, y0, x1, y1, ...])."""
    if entity.cubes:
        return ("cube", [entity.cubes[0].size.x, entity.cubes[0].size.y])
    if entity.cylinders:
        return ("cylinder", [entity.cylinders[0].size.x])
    if entity.lines:
        line = entity.lines[0]
        kind = "line_loop" if line.type == 1 else f"line type {line.type}"
        return (kind, [c for p in line.points for c in (p.x, p.y)])
    return ("nothing", [])


def main() -> int:
    path, expected_path = sys.argv[1], sys.argv[2]
    expected = json.load(open(expected_path))
    counts = {}
    schemas = {}
    encodings = {}
    first_scan = None
    tf_parent = set()
    scene_ids = set()
    rewards = []
    shapes = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        summary = reader.get_summary()
        for ch in summary.channels.values():
            schemas[ch.topic] = summary.schemas[ch.schema_id].name
            encodings[ch.topic] = ch.message_encoding
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/scan" and first_scan is None:
                first_scan = list(decoded.ranges)
                assert decoded.frame_id == "base_link", decoded.frame_id
                assert abs(decoded.start_angle) < 1e-12
                n = expected["beams"]
                assert abs(decoded.end_angle - 2 * math.pi * (n - 1) / n) < 1e-9, decoded.end_angle
            elif channel.topic == "/tf":
                tf_parent.add((decoded.parent_frame_id, decoded.child_frame_id))
            elif channel.topic == "/scene":
                for e in decoded.entities:
                    scene_ids.add(e.id)
                    if e.id in ("robot", "target"):
                        shapes[e.id] = footprint_of(e)
            elif channel.topic == "/reward":
                rewards.append(decoded["total"])
            elif channel.topic == "/mask":
                assert len(decoded["values"]) == 42, len(decoded["values"])

    want_schemas = {
        "/scan": "foxglove.LaserScan",
        "/tf": "foxglove.FrameTransform",
        "/scene": "foxglove.SceneUpdate",
        "/reward": "escape.Reward",
        "/action": "escape.Action",
        "/mask": "escape.Mask",
        "/episode": "escape.Episode",
    }
    for topic, name in want_schemas.items():
        if schemas.get(topic) != name:
            print(f"topic {topic}: schema {schemas.get(topic)!r}, expected {name!r}", file=sys.stderr)
            return 1
    for topic in ["/scan", "/tf", "/scene"]:
        if encodings[topic] != "protobuf":
            print(f"topic {topic}: encoding {encodings[topic]!r}", file=sys.stderr)
            return 1
    steps = expected["steps"]
    want = {
        "/scan": sum(s + 1 for s in steps),
        "/tf": sum(s + 1 for s in steps),
        "/mask": sum(s + 1 for s in steps),
        "/action": sum(steps),
        "/reward": sum(steps),
        "/scene": len(steps),
        "/episode": len(steps),
    }
    for topic, n in want.items():
        if counts.get(topic, 0) != n:
            print(f"topic {topic}: {counts.get(topic, 0)} messages, expected {n}", file=sys.stderr)
            return 1
    if first_scan is None or len(first_scan) != len(expected["first_scan"]):
        print("first scan missing or of the wrong length", file=sys.stderr)
        return 1
    worst = max(abs(a - b) for a, b in zip(first_scan, expected["first_scan"]))
    if worst > 1e-6:
        print(f"decoded scan differs from the simulator's by {worst}", file=sys.stderr)
        return 1
    if ("map", "base_link") not in tf_parent:
        print(f"no map -> base_link transform: {tf_parent}", file=sys.stderr)
        return 1
    for needed in ["obstacles", "target", "robot"]:
        if needed not in scene_ids:
            print(f"scene entity {needed!r} missing: {scene_ids}", file=sys.stderr)
            return 1
    # The footprint, as the robot and the target are drawn: a cube (rectangle, its size), a
    # cylinder (circle, its diameter) or a line loop (polygon, its points).
    want_shape = expected.get("footprint")
    if want_shape is not None:
        for who in ["robot", "target"]:
            got = shapes.get(who)
            if got is None or got[0] != want_shape[0] or max(abs(a - b) for a, b in zip(got[1], want_shape[1])) > 1e-5 \
                    or len(got[1]) != len(want_shape[1]):
                print(f"{who}'s footprint {got}, expected {want_shape}", file=sys.stderr)
                return 1
    print(json.dumps({"counts": counts, "schemas": schemas, "scan_max_diff": worst, "rewards": len(rewards),
                      "footprint": shapes.get("robot")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
