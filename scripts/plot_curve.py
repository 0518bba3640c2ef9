"""Plots a learning curve written by `escape train` (runs/<name>/curve.csv) to PNG.

usage: python3 scripts/plot_curve.py runs/NAME/curve.csv OUT.png [TITLE]
The periodic test-set evaluations in runs/NAME/eval.csv, when present, are drawn too.
Needs matplotlib (pip install matplotlib); a development tool, not part of the build.
"""
import csv
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main() -> None:
    path, out = sys.argv[1], sys.argv[2]
    title = sys.argv[3] if len(sys.argv) > 3 else path
    rows = list(csv.DictReader(open(path)))
    t = [float(r["seconds"]) / 60 for r in rows]
    steps = [int(r["env_steps"]) / 1000 for r in rows]
    succ = [float(r["success_recent"]) for r in rows]
    ent = [float(r["entropy"]) for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    axes[0].plot(t, succ, label="training episodes (last 200)")
    # The periodic evaluations, when eval.csv sits beside the curve: today's layout
    # (trained_seconds, set, mode, success, spl) or the old test-set one (seconds, total).
    evals = os.path.join(os.path.dirname(path), "eval.csv")
    if os.path.exists(evals):
        rows_e = list(csv.DictReader(open(evals)))
        if rows_e and "trained_seconds" in rows_e[0]:
            te = [float(r["trained_seconds"]) / 60 for r in rows_e]
            what = f"{os.path.basename(rows_e[0]['set'])}, {rows_e[0]['mode']}"
            axes[0].plot(te, [float(r["success"]) for r in rows_e], "o--", label=f"eval success ({what})")
            axes[0].plot(te, [float(r["spl"]) for r in rows_e], "s:", label=f"eval SPL ({what})")
        else:
            te = [float(r["seconds"]) / 60 for r in rows_e]
            for key, style in [("simple", "^"), ("N", "s"), ("total", "o")]:
                if rows_e and key in rows_e[0]:
                    axes[0].plot(te, [float(r[key]) for r in rows_e], style + "--", label=f"test set {key}, greedy")
        axes[0].legend(fontsize=7, loc="lower right")
    axes[0].set_xlabel("wall clock (min)")
    axes[0].set_ylabel("success, last 200 training episodes")
    axes[0].set_ylim(0, 1)
    axes[1].plot(steps, succ)
    axes[1].set_xlabel("environment steps (thousands)")
    axes[1].set_ylim(0, 1)
    axes[2].plot(steps, ent, color="tab:orange")
    axes[2].set_xlabel("environment steps (thousands)")
    axes[2].set_ylabel("policy entropy (nats; ln 42 = 3.74)")
    for a in axes:
        a.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=90)


if __name__ == "__main__":
    main()
