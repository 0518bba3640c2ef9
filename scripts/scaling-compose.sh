#!/usr/bin/env bash
# Scaling of the compose cluster (issue #29): `docker compose up --scale actor=N` (the
# image from deploy/build-image.sh, the compose file as shipped: replay, learner, N actors,
# the evaluator following the learner, the policy server) for N = 1, 2, 4, 8, each from empty
# volumes; after a warm-up (scenes, min_size) the steady rates over a measured window, from
# the learner's and the replay's Prometheus endpoints (the only ports the file publishes):
# SAC updates/s, transitions inserted/s, the learner's staleness, and the share of the window
# in which the replay's rate limiter held inserts back (the actors wait for the learner) or
# the learner's samples (it waits for the actors). Every wait is bounded; `down -v` after
# each row.
# Usage: scripts/scaling-compose.sh [ESCAPE_BINARY] [WARMUP_S] [WINDOW_S] [ACTORS...]
#        (defaults: target/release/escape 90 60 1 2 4 8)
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${1:-target/release/escape}
WARM=${2:-90}
WIN=${3:-60}
shift $(( $# > 3 ? 3 : $# )) || true
ACTORS=("$@")
[ ${#ACTORS[@]} -gt 0 ] || ACTORS=(1 2 4 8)
export ESCAPE_IMAGE=escape:scaling
PROJECT=escape-scaling
if docker compose version >/dev/null 2>&1; then DC=(docker compose -p $PROJECT); else DC=(docker-compose -p $PROJECT); fi
trap '"${DC[@]}" down -v --remove-orphans >/dev/null 2>&1 || true' EXIT
deploy/build-image.sh "$BIN" "$ESCAPE_IMAGE" >/dev/null
metric() { # PORT NAME: the first sample of a metric; a metric not served stops the script, named
  local v
  v=$(curl -fsS --max-time 5 "http://127.0.0.1:$1/metrics" 2>/dev/null | awk -v n="$2" '$1 == n {print $2; exit}')
  [ -n "$v" ] || { echo "scaling-compose: no $2 on 127.0.0.1:$1/metrics" >&2; exit 1; }
  echo "$v"
}
snapshot() {
  echo "$(date +%s.%N) $(metric 9102 escape_learner_updates_total) $(metric 9101 escape_replay_inserted_total) \
$(metric 9101 escape_replay_insert_blocked_seconds) $(metric 9101 escape_replay_sample_blocked_seconds)"
}
echo "| actors (compose) | env steps/s | SAC updates/s | staleness (versions) | inserts held by the rate limiter | samples held |"
echo "|---|---|---|---|---|---|"
for n in "${ACTORS[@]}"; do
  "${DC[@]}" down -v --remove-orphans >/dev/null 2>&1 || true
  "${DC[@]}" up -d --scale actor="$n" >/dev/null 2>&1 || { echo "| $n | compose up failed | | | | |"; continue; }
  sleep "$WARM"
  a=$(snapshot)
  sleep "$WIN"
  b=$(snapshot)
  stale=$(metric 9102 escape_learner_staleness)
  python3 - "$n" "$a" "$b" "$stale" <<'PY'
import sys
n, a, b, stale = sys.argv[1], [float(x) for x in sys.argv[2].split()], [float(x) for x in sys.argv[3].split()], float(sys.argv[4])
dt = b[0] - a[0]
print(f"| {n} | {(b[2]-a[2])/dt:,.0f} | {(b[1]-a[1])/dt:.1f} | {stale:,.0f} | {100*(b[3]-a[3])/dt:.0f}% | {100*(b[4]-a[4])/dt:.0f}% |")
PY
done
"${DC[@]}" down -v --remove-orphans >/dev/null 2>&1 || true
