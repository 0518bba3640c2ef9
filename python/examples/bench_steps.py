#!/usr/bin/env python3
"""Environment steps per second from Python (BENCHMARKS.md, "From Python"): one EscapeEnv,
and EscapeVectorEnv at 8 and 32 robots (and 32 on two threads), on family:room, for a few seconds each. The action
is the first allowed one in the mask (numpy argmax: no per-step Python choice), so the
figure is the environment's and the binding's, not an agent's.

    python3 python/examples/bench_steps.py [--seconds 5]
"""
import argparse
import time

import numpy as np

import escape_gym


def single(seconds):
    env = escape_gym.EscapeEnv(scenes="family:room")
    obs, info = env.reset(seed=1)
    n, end = 0, time.perf_counter() + seconds
    t = time.perf_counter()
    while time.perf_counter() < end:
        obs, r, term, trunc, info = env.step(int(np.argmax(info["action_mask"])))
        n += 1
        if term or trunc:
            obs, info = env.reset()
    return n / (time.perf_counter() - t)


def vector(num, seconds, threads=1):
    env = escape_gym.EscapeVectorEnv(num_envs=num, scenes="family:room", seed=1, threads=threads)
    obs, info = env.reset(seed=1)
    n, end = 0, time.perf_counter() + seconds
    t = time.perf_counter()
    while time.perf_counter() < end:
        obs, r, term, trunc, info = env.step(np.argmax(info["action_mask"], axis=1))
        n += num
    return n / (time.perf_counter() - t)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0)
    a = ap.parse_args()
    print("| environment | env steps/s |\n|---|---|")
    print(f"| EscapeEnv (one robot) | {single(a.seconds):,.0f} |")
    for num in (8, 32):
        print(f"| EscapeVectorEnv({num}) | {vector(num, a.seconds):,.0f} |")
    print(f"| EscapeVectorEnv(32, threads=2) | {vector(32, a.seconds, 2):,.0f} |")


if __name__ == "__main__":
    main()
