#!/usr/bin/env bash
# Scaling you can read (issue #29): `escape train` (a replay, a learner and N actors over
# loopback gRPC in one process) for 1, 2, 4 and 8 actors, each for a few minutes from
# scratch, and per row the steady rates (over the second half of the run, from curve.csv),
# the staleness of the learner's batches (the learner's version minus the version of the
# weights that acted, averaged over each batch: the age of what the replay holds, in
# updates), and from the last progress line the share of the time the replay's rate limiter
# held an insert back (the actors wait for the learner) or a sample (the learner waits for
# the actors): what limits the row.
# Usage: scripts/scaling.sh [ESCAPE_BINARY] [MINUTES] [ACTORS...]   (defaults: target/release/escape 2 1 2 4 8)
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${1:-target/release/escape}
MIN=${2:-2}
shift $(( $# > 2 ? 2 : $# )) || true
ACTORS=("$@")
[ ${#ACTORS[@]} -gt 0 ] || ACTORS=(1 2 4 8)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
echo "| actors | env steps/s | SAC updates/s | staleness (versions) | inserts held by the rate limiter | samples held |"
echo "|---|---|---|---|---|---|"
for n in "${ACTORS[@]}"; do
  out="$work/a$n"
  "$BIN" train --method ours --actors "$n" --minutes "$MIN" --eval-every 0 --seed 1 --out "$out" > "$work/a$n.log" 2>&1 \
    || { echo "| $n | failed: see below | | | | |"; tail -5 "$work/a$n.log"; continue; }
  last=$(grep "rate limiter:" "$work/a$n.log" | tail -1)
  blocked=$(sed -E 's/.*inserts held ([0-9]+)%.*/\1/' <<<"$last")
  waiting=$(sed -E 's/.*samples held ([0-9]+)%.*/\1/' <<<"$last")
  python3 - "$out/curve.csv" "$n" "$blocked" "$waiting" <<'PY'
import csv, sys
rows = list(csv.DictReader(open(sys.argv[1])))
a, b = rows[len(rows) // 2], rows[-1]
dt = float(b["seconds"]) - float(a["seconds"])
steps = (int(b["env_steps"]) - int(a["env_steps"])) / dt
updates = (int(b["updates"]) - int(a["updates"])) / dt
stale = sum(float(r["staleness"]) for r in rows[len(rows) // 2:]) / (len(rows) - len(rows) // 2)
print(f"| {sys.argv[2]} | {steps:,.0f} | {updates:.1f} | {stale:.0f} | {sys.argv[3]}% | {sys.argv[4]}% |")
PY
done
