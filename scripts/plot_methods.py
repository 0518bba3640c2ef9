"""Plots several `escape train` runs side by side: training success and policy entropy
against learner updates and wall clock, one line per run.

usage: python3 scripts/plot_methods.py OUT.png LABEL=runs/NAME [LABEL=runs/NAME ...]
Reads each run's curve.csv. Needs matplotlib; a development tool, not part of the build.
"""
import csv
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main() -> None:
    out, runs = sys.argv[1], [a.split("=", 1) for a in sys.argv[2:]]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for label, run in runs:
        rows = list(csv.DictReader(open(os.path.join(run, "curve.csv"))))
        t = [float(r["seconds"]) / 60 for r in rows]
        succ = [float(r["success_recent"]) for r in rows]
        ent = [float(r["entropy"]) for r in rows]
        if "alpha" in rows[0]:  # SAC runs (PPO counts minibatch updates: wall clock only)
            x = [int(r["updates"]) / 1000 for r in rows]
            axes[0].plot(x, succ, label=label)
            axes[2].plot(x, ent, label=label)
        axes[1].plot(t, succ, label=label)
    axes[0].set_xlabel("SAC updates (thousands)")
    axes[0].set_ylabel("success, last 200 training episodes")
    axes[1].set_xlabel("wall clock (min)")
    axes[2].set_xlabel("SAC updates (thousands)")
    axes[2].set_ylabel("policy entropy (nats; ln 42 = 3.74)")
    for a in axes[:2]:
        a.set_ylim(0, 1)
    for a in axes:
        a.grid(alpha=0.3)
        a.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=90)


if __name__ == "__main__":
    main()
