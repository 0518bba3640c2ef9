#!/usr/bin/env bash
# The resident memory of `escape learner` alone over a long run of updates: a replay, the
# learner and an actor as separate processes on loopback (defaults), the learner's RSS and
# update count every 10 s as "elapsed_s rss_kB updates". Usage:
#   scripts/soak-learner.sh [ESCAPE_BINARY] [MINUTES]      (default target/release/escape, 30)
# Bounded: every process is killed when the time is up. BENCHMARKS.md, "Endurance".
set -euo pipefail
ESCAPE=${1:-target/release/escape}
MINUTES=${2:-30}
DIR=$(mktemp -d)
port() { python3 -c "import socket; s=socket.socket(); s.bind(('127.0.0.1',0)); print(s.getsockname()[1])"; }
RP=$(port); LP=$(port); AP=$(port)
pids=()
cleanup() { for p in "${pids[@]}"; do kill -9 "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; rm -rf "$DIR"; }
trap cleanup EXIT
"$ESCAPE" replay --listen "$RP" --checkpoint "$DIR/run/replay.ckpt" 2>"$DIR/replay.log" & pids+=($!)
"$ESCAPE" learner --replay 127.0.0.1:$RP --listen "$LP" --out "$DIR/run" 2>"$DIR/learner.log" & learner=$!; pids+=($learner)
"$ESCAPE" actor --replay 127.0.0.1:$RP --learner 127.0.0.1:$LP --listen "$AP" 2>"$DIR/actor.log" & pids+=($!)
updates() { "$ESCAPE" status --json "127.0.0.1:$LP" 2>/dev/null | python3 -c "import json,sys; print(int(json.load(sys.stdin)['counters']['updates']))" 2>/dev/null || echo 0; }
start=$SECONDS
while [ $((SECONDS - start)) -lt $((MINUTES * 60)) ]; do
  kill -0 "$learner" 2>/dev/null || { echo "the learner exited:"; tail -n 20 "$DIR/learner.log"; exit 1; }
  echo "$((SECONDS - start)) $(awk '/VmRSS/{print $2}' "/proc/$learner/status") $(updates)"
  sleep 10
done
