#!/usr/bin/env bash
# Smoke run of the distributed trainer as real processes on loopback: one replay, one
# learner, one actor, with the default config (the replay's min_size lowered so that updates
# start within seconds). Checks that transitions flow, the learner updates, weights reach
# the actor with a higher version, and checkpoints are written; then stops all with
# SIGTERM and checks the clean exits. Usage: scripts/smoke-distributed.sh [ESCAPE_BINARY]
set -euo pipefail
ESCAPE=${1:-target/release/escape}
DIR=$(mktemp -d)
RP=${SMOKE_REPLAY_PORT:-47051}; LP=${SMOKE_LEARNER_PORT:-47052}; AP=${SMOKE_ACTOR_PORT:-47053}
SET=(--set replay.min_size=1000 --set learner.checkpoint_every_s=10 --set replay.checkpoint_every_s=10)
pids=()
cleanup() { for p in "${pids[@]}"; do kill -9 "$p" 2>/dev/null || true; done; }
trap cleanup EXIT
"$ESCAPE" replay "${SET[@]}" --listen "$RP" --metrics 127.0.0.1:$((RP + 100)) --checkpoint "$DIR/run/replay.ckpt" 2>"$DIR/replay.log" & pids+=($!)
"$ESCAPE" learner "${SET[@]}" --replay 127.0.0.1:$RP --listen "$LP" --out "$DIR/run" 2>"$DIR/learner.log" & pids+=($!)
"$ESCAPE" actor "${SET[@]}" --replay 127.0.0.1:$RP --learner 127.0.0.1:$LP --listen "$AP" 2>"$DIR/actor.log" & pids+=($!)

counter() { "$ESCAPE" status --json "127.0.0.1:$1" 2>/dev/null | python3 -c "import json,sys; print(json.load(sys.stdin)['counters']['$2'])" 2>/dev/null || echo 0; }
ge() { python3 -c "import sys; sys.exit(0 if float('$1') >= float('$2') else 1)"; }

deadline=$((SECONDS + 180))
until ge "$(counter $LP updates)" 100 && ge "$(counter $AP weights_version)" 60 && [ -f "$DIR/run/learner.ckpt" ] && [ -f "$DIR/run/replay.ckpt" ]; do
  if [ $SECONDS -ge $deadline ]; then
    echo "smoke: timed out"; tail -n 20 "$DIR"/*.log; exit 1
  fi
  sleep 2
done
inserted=$(counter $RP inserted); updates=$(counter $LP updates); version=$(counter $AP weights_version)
acked=$(counter $AP transitions_acked)
# The whole page first, then the check (a `curl | grep -q` pipe fails under pipefail when
# grep stops reading before curl has written everything); three tries.
metrics=""
for _ in 1 2 3; do
  metrics=$(curl -sf "127.0.0.1:$((RP + 100))/metrics" || true)
  grep -q '^escape_replay_inserted_total ' <<<"$metrics" && break
  sleep 1
done
grep -q '^escape_replay_inserted_total ' <<<"$metrics" || {
  echo "smoke: no Prometheus metrics at 127.0.0.1:$((RP + 100)); got ${#metrics} bytes:"; head -c 600 <<<"$metrics"; tail -n 20 "$DIR"/replay.log; exit 1
}
echo "smoke: replay inserted $inserted, actor acked $acked, learner updates $updates, actor weights version $version, checkpoints written"
for p in "${pids[@]}"; do kill -TERM "$p"; done
for p in "${pids[@]}"; do wait "$p" || { echo "smoke: a process exited non-zero on SIGTERM"; tail -n 20 "$DIR"/*.log; exit 1; }; done
pids=()
grep -q "final checkpoint" "$DIR/replay.log" && grep -q "final checkpoint" "$DIR/learner.log" || { echo "smoke: no final checkpoint"; exit 1; }
echo "smoke: clean shutdown with final checkpoints"
rm -rf "$DIR"
