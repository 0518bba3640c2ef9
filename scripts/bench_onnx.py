#!/usr/bin/env python3
"""onnxruntime latency of the exported models (`escape export onnx`): batch 1 and 32, one
intra-op thread, CPU execution provider, each model alone and the two in a row, on a
random scan between 0.3 and 4 m (the input of `escape bench serve`).

    escape export onnx --out /tmp/x/policy.onnx && python3 scripts/bench_onnx.py /tmp/x/policy.onnx /tmp/x/mask.onnx
"""
import sys
import time

import numpy as np
import onnxruntime as ort


def timeit(fn, seconds=2.0):
    for _ in range(50):
        fn()
    out = []
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    out = np.array(out) * 1e6
    return np.percentile(out, 50), np.percentile(out, 99), len(out)


def main():
    policy_path, mask_path = sys.argv[1:3]
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    pol = ort.InferenceSession(policy_path, opts, providers=["CPUExecutionProvider"])
    msk = ort.InferenceSession(mask_path, opts, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(3)
    print(f"onnxruntime {ort.__version__}, CPUExecutionProvider, 1 thread; p50 / p99 in microseconds")
    print("| batch | mask.onnx | policy.onnx | mask + policy |\n|---|---|---|---|")
    for b in (1, 32):
        ranges = rng.uniform(0.3, 4.0, (b, 500)).astype(np.float32)
        lidar = ranges / np.float32(8.0)
        target = np.tile(np.array([0.22, 0.89, 0.45, 0.96, 0.3], np.float32), (b, 1))
        mask = msk.run(None, {"ranges": ranges})[0]
        m = timeit(lambda: msk.run(None, {"ranges": ranges}))
        p = timeit(lambda: pol.run(None, {"lidar": lidar, "target": target, "mask": mask}))

        def both():
            mm = msk.run(None, {"ranges": ranges})[0]
            pol.run(None, {"lidar": lidar, "target": target, "mask": mm})

        t = timeit(both)
        print(f"| {b} | {m[0]:.0f} / {m[1]:.0f} | {p[0]:.0f} / {p[1]:.0f} | {t[0]:.0f} / {t[1]:.0f} |")


if __name__ == "__main__":
    main()
