#!/usr/bin/env python3
"""Hand-drawn rooms as ROS map_server maps, imported as escape scenarios.

Five rooms of a flat, furniture measured off real pieces (an IKEA-sized bed, kitchen table
and chairs, a sofa with a coffee table, a bathroom, a desk with pedestals and an office
chair), drawn as ROS map_server maps (PGM + YAML, 2 cm cells, as `map_saver` writes them)
at the height of a robot vacuum's lidar: legs and bases, not table tops. Each room has a
few start/target pairs where a robot vacuum gets stuck (under the bed, in the kneehole of a
desk, behind the sofa, between the toilet and the bath). The maps are written to
`<out>/maps/`, and each pair is imported with `escape scenarios import-map` to
`<out>/<room>-<n>.json`, so that the folder evaluates with
`escape eval --scenarios <out>`, one row per room (the `family` field).

    python3 scripts/draw_rooms.py --escape target/release/escape --out scenarios/rooms
"""

import argparse
import math
import os
import subprocess
import sys

RES = 0.02  # metres per cell
WALL = 0.1


class Map:
    def __init__(self, name, w, h):
        self.name, self.w, self.h = name, w, h
        self.nx, self.ny = int(round(w / RES)), int(round(h / RES))
        self.px = bytearray([254]) * (self.nx * self.ny)
        # The room's walls.
        self.rect(0, 0, w, WALL)
        self.rect(0, h - WALL, w, h)
        self.rect(0, 0, WALL, h)
        self.rect(w - WALL, 0, w, h)
        self.pairs = []

    def _set(self, i, j):
        if 0 <= i < self.nx and 0 <= j < self.ny:
            # Row 0 of the image is the top (largest y).
            self.px[(self.ny - 1 - j) * self.nx + i] = 0

    def rect(self, x0, y0, x1, y1):
        """A filled axis-aligned rectangle, metres."""
        for j in range(int(math.floor(y0 / RES)), int(math.ceil(y1 / RES))):
            for i in range(int(math.floor(x0 / RES)), int(math.ceil(x1 / RES))):
                self._set(i, j)

    def box(self, cx, cy, sx, sy):
        self.rect(cx - sx / 2, cy - sy / 2, cx + sx / 2, cy + sy / 2)

    def leg(self, cx, cy, d=0.04):
        """A square leg of side d (a round one draws the same at 2 cm)."""
        self.box(cx, cy, d, d)

    def legs(self, cx, cy, sx, sy, d=0.04):
        """Four legs at the corners of an sx x sy piece centred at (cx, cy)."""
        for a in (-1, 1):
            for b in (-1, 1):
                self.leg(cx + a * (sx / 2 - d / 2), cy + b * (sy / 2 - d / 2), d)

    def pair(self, start, target):
        self.pairs.append((start, target))

    def write(self, folder):
        os.makedirs(folder, exist_ok=True)
        pgm = os.path.join(folder, self.name + ".pgm")
        with open(pgm, "wb") as f:
            f.write(b"P5\n# escape: drawn by scripts/draw_rooms.py\n%d %d\n255\n" % (self.nx, self.ny))
            f.write(bytes(self.px))
        with open(os.path.join(folder, self.name + ".yaml"), "w") as f:
            f.write(
                "image: %s.pgm\nmode: trinary\nresolution: %.3f\norigin: [0.0, 0.0, 0.0]\n"
                "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.25\n" % (self.name, RES)
            )


def bedroom():
    m = Map("bedroom", 4.2, 3.6)
    # A 1.6 x 2.0 m bed, headboard on the top wall, legs at the corners and a centre rail
    # foot; under it is free at lidar height.
    bx, by = 1.6, 3.5 - 1.0
    m.box(bx, 3.5 - 0.04, 1.6, 0.08)  # headboard
    m.legs(bx, by, 1.6, 2.0, 0.06)
    m.leg(bx, by - 0.98, 0.06)  # middle leg of the foot
    m.box(bx + 0.8 + 0.25 + 0.05, 3.25, 0.45, 0.4)  # nightstand, a 5 cm gap from the bed
    m.box(0.1 + 0.2, 3.25, 0.4, 0.4)  # the other nightstand against the left wall
    m.box(4.1 - 0.3, 1.2, 0.6, 1.6)  # wardrobe
    m.legs(3.0, 0.45, 0.9, 0.5, 0.04)  # a bench at the foot of the wardrobe
    m.pair((1.3, 2.6, 1.57), (2.6, 1.2, 0.0))  # under the bed, facing the headboard
    m.pair((2.0, 1.9, -1.2), (1.0, 0.6, 3.0))  # under the bed's foot, between the legs
    m.pair((3.0, 0.45, 0.0), (1.2, 1.0, 1.57))  # under the bench
    return m


def kitchen():
    m = Map("kitchen", 4.0, 3.6)
    m.box(0.4, 1.8, 0.6, 3.4)  # counter along the left wall
    m.box(2.0, 3.5 - 0.3, 3.0, 0.6)  # counter along the top
    tx, ty = 2.4, 1.5
    m.legs(tx, ty, 1.2, 0.8, 0.05)  # table
    # Four chairs pushed in, 0.50 m square, legs 3 cm (drawn 4-6 cm at 2 cm cells).
    for cx, cy in ((tx - 0.3, ty + 0.55), (tx + 0.3, ty + 0.55), (tx - 0.3, ty - 0.55), (tx + 0.3, ty - 0.55)):
        m.legs(cx, cy, 0.50, 0.50, 0.03)
    m.pair((tx, ty, 0.3), (1.1, 0.5, -1.57))  # under the table among eight chair legs
    m.pair((tx + 0.3, ty - 0.55, 1.57), (3.4, 2.4, 0.0))  # under a chair
    m.pair((tx - 0.62, ty, 0.0), (3.5, 0.4, 0.0))  # between the table's end and two chairs
    return m


def living():
    m = Map("living", 5.6, 4.0)
    # Sofa 2.1 x 0.9 with its back 0.46 m off the top wall: a vacuum goes in behind it.
    m.box(2.4, 3.9 - 0.46 - 0.45, 2.1, 0.9)
    m.box(4.4, 3.0, 0.85, 0.85)  # armchair
    m.legs(2.4, 1.9, 1.1, 0.55, 0.05)  # coffee table
    m.box(2.6, 0.1 + 0.2, 1.8, 0.4)  # TV stand on the bottom wall
    m.legs(0.6, 1.2, 0.5, 0.5, 0.03)  # side table
    m.box(0.45, 3.4, 0.5, 0.5)  # plant pot in the corner
    m.pair((2.2, 3.9 - 0.23, 0.0), (2.8, 1.3, 0.0))  # behind the sofa, along the wall
    m.pair((2.4, 1.9, 1.0), (4.6, 1.2, -1.57))  # under the coffee table
    m.pair((0.6, 1.2, 2.0), (3.6, 1.2, 0.0))  # under the side table
    return m


def bathroom():
    m = Map("bathroom", 2.6, 2.6)
    m.box(0.1 + 0.36, 1.45, 0.72, 1.7)  # bath along the left wall
    m.box(0.82 + 0.44 + 0.2, 2.5 - 0.35, 0.4, 0.7)  # toilet, 0.44 m from the bath
    m.box(2.5 - 0.25, 2.5 - 0.3, 0.5, 0.6)  # basin cabinet
    m.rect(1.8, 0.0, 2.6, 0.1)  # (the door is open in the bottom wall: closed here)
    m.pair((1.04, 2.2, 1.57), (1.6, 0.6, -1.57))  # between the bath and the toilet, facing the wall
    m.pair((1.04, 1.9, -1.57), (2.1, 0.9, 0.0))  # the same, facing out
    m.pair((2.0, 1.2, 3.1), (1.3, 0.4, 0.0))  # in front of the cabinet
    return m


def office():
    m = Map("office", 4.0, 3.4)
    # Desk against the top wall: two 0.4 m pedestals leave a 0.55 m kneehole, 0.6 deep.
    dy = 3.3 - 0.35
    m.box(1.2, dy, 0.4, 0.7)
    m.box(1.2 + 0.2 + 0.55 + 0.2, dy, 0.4, 0.7)
    # The office chair, pulled out beside the desk: five casters on a 0.40 m circle (the
    # gaps between them just let the robot through).
    ccx, ccy = 1.675 + 0.95, dy - 0.8
    for k in range(5):
        a = 2 * math.pi * k / 5 + 0.3
        m.leg(ccx + 0.40 * math.cos(a), ccy + 0.40 * math.sin(a), 0.05)
    m.box(3.9 - 0.2, 1.5, 0.4, 1.6)  # bookcase
    m.legs(0.7, 0.8, 0.9, 0.5, 0.04)  # a small side desk
    m.pair((1.675, dy + 0.05, 1.57), (2.8, 0.7, 0.0))  # in the kneehole, facing the wall
    m.pair((ccx, ccy, 0.5), (1.2, 1.9, 1.57))  # among the chair's casters
    m.pair((0.7, 0.8, 0.0), (2.4, 1.2, 0.0))  # under the side desk
    return m


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--escape", required=True, help="the escape binary")
    ap.add_argument("--out", default="scenarios/rooms")
    args = ap.parse_args()
    maps = os.path.join(args.out, "maps")
    failed = 0
    for room in (bedroom(), kitchen(), living(), bathroom(), office()):
        room.write(maps)
        for n, (s, t) in enumerate(room.pairs):
            out = os.path.join(args.out, "%s-%d.json" % (room.name, n))
            cmd = [args.escape, "scenarios", "import-map", os.path.join(maps, room.name + ".yaml"),
                   "--start", "%g,%g,%g" % s, "--target", "%g,%g,%g" % t, "--family", "map:" + room.name,
                   "--out", out]
            r = subprocess.run(cmd, capture_output=True, text=True)
            if r.returncode != 0:
                failed += 1
                print("%s-%d: %s" % (room.name, n, r.stderr.strip()), file=sys.stderr)
            else:
                print("wrote", out)
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
