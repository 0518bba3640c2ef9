#!/usr/bin/env bash
# The cluster's time to quality (BENCHMARKS.md, "Time to quality on the cluster"): the
# default compose files, `up -d --scale actor=N`, and the evaluator scoring the learner's
# weights as `escape train --stop-at` scores a run — the out-of-distribution suite, 20
# episodes a family (240), sampled at T = 1 (served mode), an evaluation started at most
# every 120 s — until the first version reaches the target; then the env steps and that
# version's weights, checked on 660 episodes of the suite by `escape eval` on the host.
# Only the evaluator's command differs from docker-compose.yml (it keeps the promotion
# gate), through an override file written here. The clock starts when `up` returns (every
# container started; the actors then make their training scenes, as `escape train` does).
# Every wait is bounded: the run stops at the target or after MINUTES, then `down -v`.
# Usage: scripts/cluster-time-to-quality.sh ACTORS [MINUTES] [ESCAPE_BINARY]
#   env: TARGET (default 0.97,0.80), EVERY (120), PER (20 per family), CHECK (55 per
#   family; 0 skips the check), ESCAPE_CLUSTER_CONFIG (default deploy/cluster.toml)
set -euo pipefail
cd "$(dirname "$0")/.."
ACTORS=${1:?usage: scripts/cluster-time-to-quality.sh ACTORS [MINUTES] [ESCAPE_BINARY]}
MINUTES=${2:-20}
BIN=${3:-${CARGO_TARGET_DIR:-target}/release/escape}
TARGET=${TARGET:-0.97,0.80}
EVERY=${EVERY:-120}
PER=${PER:-20}
CHECK=${CHECK:-55}
export ESCAPE_IMAGE=${ESCAPE_IMAGE:-escape:local}
PROJECT=escape-ttq
if docker compose version >/dev/null 2>&1; then DC=(docker compose -p $PROJECT); else DC=(docker-compose -p $PROJECT); fi
WORK=$(mktemp -d /tmp/escape-ttq.XXXXXX)
chmod 755 "$WORK"
trap '"${DC[@]}" -f docker-compose.yml -f "$WORK/override.yml" down -v --remove-orphans >/dev/null 2>&1 || true' EXIT
say() { echo "ttq [$ACTORS actors]: $*"; }

[ -x "$BIN" ] || { echo "no binary at $BIN (cargo build --release first)" >&2; exit 1; }
deploy/build-image.sh "$BIN" "$ESCAPE_IMAGE"
"$BIN" scenarios suite --out "$WORK/suite" >/dev/null
chmod -R a+rX "$WORK/suite"
cat >"$WORK/override.yml" <<EOF
services:
  evaluator:
    command: [eval, --method, ppo, --follow, "learner:50052", --follow-csv, /data/logs/ttq.csv, --scenarios, /suite,
              --policy-mode, sample, --per-category, "$PER", --every, "$EVERY", --target, "$TARGET", --threads, "1",
              --promote, /data/gate, --listen, "0.0.0.0:50054"]
    volumes:
      - $WORK/suite:/suite:ro
EOF
DCO=("${DC[@]}" -f docker-compose.yml -f "$WORK/override.yml")
"${DCO[@]}" down -v --remove-orphans >/dev/null 2>&1 || true
"${DCO[@]}" up -d --scale actor="$ACTORS" 2>&1 | grep -v -i deprecat || true
start=$(date +%s)
say "up at unix $start: $("${DCO[@]}" ps -q | wc -l) containers"

cid() { "${DCO[@]}" ps -q "$1" | sed -n 1p; }
counter() {
  docker exec "$1" /usr/local/bin/escape status --json "127.0.0.1:$2" 2>/dev/null |
    python3 -c "import json,sys; print(int(json.load(sys.stdin)['counters']['$3']))" 2>/dev/null || echo 0
}
reached=0 first=0
while (( $(date +%s) - start < MINUTES * 60 )); do
  sleep 5
  if (( first == 0 )) && (( $(counter "$(cid learner)" 50052 updates) > 0 )); then
    first=$(date +%s)
    say "the learner's first update by $(( first - start )) s after up (the actors make their training scenes first)"
  fi
  v=$(counter "$(cid evaluator)" 50054 target_version)
  if (( v > 0 )); then reached=$v; break; fi
done
end=$(date +%s)
steps=$(counter "$(cid replay)" 50051 inserted)
updates=$(counter "$(cid learner)" 50052 updates)
learned=$(counter "$(cid learner)" 50052 rows_learned)
stale=$(counter "$(cid learner)" 50052 stale_dropped)
skipped=$(counter "$(cid replay)" 50051 queue_skipped)
docker cp "$(cid evaluator)":/data/logs/ttq.csv "$WORK/ttq.csv" 2>/dev/null || true
[ -f "$WORK/ttq.csv" ] && cat "$WORK/ttq.csv"
if (( reached > 0 )); then
  docker cp "$(cid evaluator)":/data/logs/target "$WORK/target"
  received=$(sed -n 's/.*received=\([0-9]*\).*/\1/p' "$WORK/target/reached.txt")
  say "time to quality: version $reached reached $TARGET (suite, $PER/family, sampled at T = 1) $(( received - start )) s after up ($(cat "$WORK/target/reached.txt"))"
else
  say "time to quality: $TARGET not reached in $MINUTES min"
fi
say "$steps env steps and $updates learner updates in $(( end - start )) s: $(( steps / (end - start) )) env steps/s; rows learned $learned, dropped as too stale $stale, skipped by the queue $skipped"
"${DCO[@]}" down -v --remove-orphans >/dev/null 2>&1 || true
if (( reached > 0 && CHECK > 0 )); then
  say "the check: $BIN eval --scenarios suite --policy-mode both --per-category $CHECK --checkpoint $WORK/target/actor.weights"
  "$BIN" eval --scenarios "$WORK/suite" --policy-mode both --per-category "$CHECK" \
    --checkpoint "$WORK/target/actor.weights" --json "$WORK/check.json"
fi
say "files in $WORK"
