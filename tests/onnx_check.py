#!/usr/bin/env python3
"""The exported ONNX models, read by onnx and onnxruntime (independent of the project),
against what `escape serve` answered (tests/onnx.rs records it).

    onnx_check.py policy.onnx mask.onnx observations.jsonl

The first line of the observations holds serve's config_hash and weights version; each
other line one raw request (a LaserScan's fields, the target in the robot frame) and serve's
answer (action, probabilities, mask). This script applies the preprocessing contract of
docs/ONROBOT.md itself, in float32 as the server does, so it checks the document as well
as the models. Exit status 1 on the first kind of disagreement, with what disagreed.
"""
import json
import math
import sys
import time

import numpy as np
import onnx
import onnxruntime as ort

F = np.float32
TAU = F(2.0 * math.pi)  # Rust's std::f32::consts::TAU


def round_half_away(x):
    """Rust's f32::round for x >= 0 (numpy rounds half to even)."""
    fl = np.floor(x)
    return int(fl) + (1 if x - fl >= F(0.5) else 0)


def read_scan(scan, beams, range_max, unknown):
    """The scan as the network sees it (ranges / range_max) and as the mask reads it
    (metres), in `beams` beams, beam 0 ahead, counter-clockwise (docs/ONROBOT.md)."""
    rmax = F(range_max)
    unknown = F(min(max(unknown, 0.0), range_max))
    step = F(TAU / F(beams))
    inc = F(scan["angle_increment"])
    amin = F(scan["angle_min"])
    lo, hi = F(scan["range_min"]), F(scan["range_max"])
    bins = np.full(beams, np.nan, dtype=F)
    for j, r in enumerate(scan["ranges"]):
        r = F(r)
        if r == np.inf:
            d = rmax
        elif r == -np.inf:
            d = F(0.0)
        elif np.isnan(r) or r < lo or r > hi:
            continue
        else:
            d = min(r, rmax)
        a = F(amin + F(F(j) * inc))
        a = F(np.fmod(a, TAU))
        if a < 0:
            a = F(a + TAU)
        k = round_half_away(F(a / step)) % beams
        bins[k] = d if np.isnan(bins[k]) else min(bins[k], d)
    reach = max(int(math.ceil(F(abs(inc) / step))), 1)
    bridge = max(reach, beams // 100, 1)
    network = np.empty(beams, dtype=F)
    mask = np.empty(beams, dtype=F)
    for k in range(beams):
        if not np.isnan(bins[k]):
            network[k] = F(bins[k] / rmax)
            mask[k] = bins[k]
            continue
        near = None
        for off in range(1, reach + 1):
            for kk in ((k + off) % beams, (k + beams - off % beams) % beams):
                if not np.isnan(bins[kk]):
                    near = bins[kk]
                    break
            if near is not None:
                break
        network[k] = F((near if near is not None else rmax) / rmax)
        left = right = None
        for off in range(1, min(bridge, beams) + 1):
            l, r = bins[(k + off) % beams], bins[(k + beams - off % beams) % beams]
            if left is None and not np.isnan(l):
                left = l
            if right is None and not np.isnan(r):
                right = r
            if left is not None and right is not None:
                break
        mask[k] = min(left, right) if left is not None and right is not None else unknown
    return network, mask


def encode_target(x, y, theta, scale):
    d = math.hypot(x, y)
    b = math.atan2(y, x) if d > 0 else 0.0
    return np.array([d / scale, math.cos(b), math.sin(b), math.cos(theta), math.sin(theta)], dtype=F)


def main():
    policy_path, mask_path, obs_path = sys.argv[1:4]
    for p in (policy_path, mask_path):
        onnx.checker.check_model(onnx.load(p), full_check=True)
    model = onnx.load(policy_path)
    meta = {p.key: p.value for p in model.metadata_props}
    with open(obs_path) as f:
        header = json.loads(f.readline())
        rows = [json.loads(line) for line in f if line.strip()]
    if meta.get("escape.config_hash") != header["config_hash"]:
        sys.exit(f"config_hash: the model says {meta.get('escape.config_hash')}, serve {header['config_hash']}")
    if int(meta["escape.weights_version"]) != header["weights_version"]:
        sys.exit(f"weights_version: the model says {meta['escape.weights_version']}, serve {header['weights_version']}")
    for key in ("action_angular_z", "action_linear_x"):
        ours, served = np.array(json.loads(meta[f"escape.{key}"])), np.array(header[key])
        if ours.shape != served.shape or np.max(np.abs(ours - served)) > 1e-6:
            sys.exit(f"{key}: the model's action table {ours.tolist()} is not serve's {served.tolist()}")
    if abs(float(meta["escape.duration_s"]) - header["duration_s"]) > 1e-6:
        sys.exit(f"duration_s: the model says {meta['escape.duration_s']}, serve {header['duration_s']}")
    lidar_meta = json.loads(meta["escape.lidar"])
    if abs(lidar_meta["range_max"] - header["range_max"]) > 1e-6:
        sys.exit(f"range_max: the model says {lidar_meta['range_max']}, serve {header['range_max']}")
    beams, range_max = lidar_meta["beams"], lidar_meta["range_max"]
    unknown = float(meta["escape.mask_unknown_m"])
    scale = float(meta["escape.distance_scale"])
    actions = len(json.loads(meta["escape.action_angular_z"]))

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    pol = ort.InferenceSession(policy_path, opts, providers=["CPUExecutionProvider"])
    msk = ort.InferenceSession(mask_path, opts, providers=["CPUExecutionProvider"])

    worst_p, worst_m, argmax_ok, masked = 0.0, 0.0, 0, 0
    times = []
    for i, row in enumerate(rows):
        lidar, ranges = read_scan(row, beams, range_max, unknown)
        target = encode_target(*row["target"], scale)
        t0 = time.perf_counter()
        (m,) = msk.run(None, {"ranges": ranges[None, :]})
        logits, probs = pol.run(None, {"lidar": lidar[None, :], "target": target[None, :], "mask": m})
        times.append(time.perf_counter() - t0)
        served_mask = np.array(row["mask"], dtype=F)
        served_p = np.array(row["probabilities"], dtype=F)
        if m.shape != (1, actions) or probs.shape != (1, actions):
            sys.exit(f"observation {i}: shapes {m.shape}, {probs.shape}, expected (1, {actions})")
        dm = float(np.max(np.abs(m[0] - served_mask)))
        worst_m = max(worst_m, dm)
        if dm > 1e-6:
            sys.exit(f"observation {i}: the mask differs from serve's by {dm}:\n onnx {m[0].tolist()}\n serve {served_mask.tolist()}")
        dp = float(np.max(np.abs(probs[0] - served_p)))
        worst_p = max(worst_p, dp)
        if dp > 1e-4:
            sys.exit(f"observation {i}: probabilities differ from serve's by {dp}")
        if row["all_masked"]:
            masked += 1
            if np.any(probs[0] != 0):
                sys.exit(f"observation {i}: every action is masked but the model's probabilities are not all 0")
        else:
            a = int(np.argmax(probs[0]))
            if a != row["action"]:
                sys.exit(f"observation {i}: argmax {a}, serve chose {row['action']} (p {probs[0][a]} vs {probs[0][row['action']]})")
            argmax_ok += 1
    times = np.array(times) * 1e6
    print(f"onnx.checker: both models valid; metadata config_hash {meta['escape.config_hash']}, weights version "
          f"{meta['escape.weights_version']}, the action table and range_max are serve's")
    print(f"{len(rows)} observations: masks equal (max difference {worst_m:.2e}), {argmax_ok} argmax equal "
          f"({masked} with every action masked: all probabilities 0), probabilities within {worst_p:.2e}")
    print(f"onnxruntime {ort.__version__}, batch 1, one thread, mask + policy: p50 {np.percentile(times, 50):.0f} us, "
          f"p99 {np.percentile(times, 99):.0f} us")


if __name__ == "__main__":
    main()
