"""Tables I and II of the README from an `escape eval --json` file, with the paper's numbers.

usage: python3 scripts/results_tables.py eval.json
Rows: the baselines at their four radii, then the trained runs (sampled and greedy) in
the paper's order SAC, PPO, SAC-AM, SAC-HY, Ours. Runs are recognised by their folder name
(runs/<method>-...), e.g. `sampled:sac-am-80k`.
"""
import json
import sys

CATS = ["simple", "N", "N+C", "N+C+S", "N+C+S+L"]
# Paper, Table I (rows: N+C+S+L, N+C+S, N+C, N, simple there) and Table II totals.
PAPER = {
    "ros-nav@0.18": [0.003, 0.000, 0.003, 0.000, 0.000, 0.003],
    "ros-nav@0.20": [0.344, 0.261, 0.214, 0.211, 0.125, 0.203],
    "ros-nav@0.23": [0.808, 0.469, 0.356, 0.361, 0.283, 0.483],
    "ros-nav@0.25": [0.753, 0.231, 0.222, 0.239, 0.239, 0.372],
    "rrt@0.18": [0.414, 0.272, 0.192, 0.225, 0.194, 0.236],
    "rrt@0.20": [0.722, 0.583, 0.372, 0.386, 0.364, 0.467],
    "rrt@0.23": [0.800, 0.439, 0.353, 0.367, 0.289, 0.464],
    "rrt@0.25": [0.717, 0.214, 0.211, 0.214, 0.233, 0.317],
    "sac": [0.500, 0.420, 0.385, 0.360, 0.200, 0.400],
    "ppo": [0.475, 0.465, 0.310, 0.190, 0.170, 0.292],
    "sac-am": [0.650, 0.625, 0.550, 0.410, 0.235, 0.469],
    "sac-hy": [0.965, 0.895, 0.895, 0.580, 0.290, 0.564],
    "ours": [0.990, 0.995, 0.945, 0.780, 0.751, 0.758],
}
ORDER = ["sac", "ppo", "sac-am", "sac-hy", "ours"]


def method_of(name: str) -> str:
    if ":" not in name:
        return name
    run = name.split(":", 1)[1]
    for m in sorted(ORDER, key=len, reverse=True):
        if run == m or run.startswith(m + "-"):
            return m
    return run


def main() -> None:
    d = json.load(open(sys.argv[1]))
    ms = {m["name"]: m for m in d["methods"]}
    base = [n for n in ms if ":" not in n]
    runs = sorted((n for n in ms if ":" in n), key=lambda n: (ORDER.index(method_of(n)) if method_of(n) in ORDER else 99, not n.startswith("sampled:")))
    cols = base + runs
    rate = lambda n, c: next(x["success"] for x in ms[n]["per_category"] if x["category"] == c)
    print("Table I, success per category, ours (paper's in brackets), one row per method:\n")
    print("| method | " + " | ".join(CATS) + " | total |")
    print("|---|" + "---|" * (len(CATS) + 1))
    for n in cols:
        p = PAPER.get(method_of(n))
        cells = [f"{rate(n, c):.3f}" + (f" ({p[i]:.3f})" if p else "") for i, c in enumerate(CATS)]
        cells.append(f"**{ms[n]['total']:.3f}**" + (f" ({p[5]:.3f})" if p else ""))
        print(f"| {n} | " + " | ".join(cells) + " |")
    print("\nTable II, planning / control / total success (paper's total in brackets), with the failures:\n")
    print("| method | planning | control | total | collision | stuck | timeout |")
    print("|---|---|---|---|---|---|---|")
    f = lambda v: "–" if v is None else f"{v:.3f}"
    for n in cols:
        m, p = ms[n], PAPER.get(method_of(n))
        total = f"{m['total']:.3f}" + (f" ({p[5]:.3f})" if p else "")
        print(f"| {n} | {f(m['planning'])} | {f(m['control'])} | {total} | {m['collision']:.3f} | {m['stuck']:.3f} | {m['timeout']:.3f} |")


if __name__ == "__main__":
    main()
