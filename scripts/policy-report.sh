#!/usr/bin/env bash
# The policy report of docs/TRAINING.md (issue #42): one checkpoint on the acceleration-
# limited base (100 ms latency, the config's limits), on the suite, the test set, the
# hand-drawn rooms, the narrow-passage set and the validation set, with the ideal and the
# LDS-02-like lidar, greedy and sampled (T = 1, the served mode); one line per cell:
# episodes, success, SPL, stuck, collisions and the share of the path driven in reverse,
# then the reverse share of the open families (room, clutter).
#
#   scripts/policy-report.sh                                  # checkpoints/ppo-swa
#   CHECKPOINT=runs/x/average.weights scripts/policy-report.sh
#   scripts/policy-report.sh robot.robot_radius=0.17 'lidar.mount=[0.04, 0.0, 0.0]'
#
# ESCAPE (default target/release/escape), CHECKPOINT, EPISODES (per cell, default 600),
# SETS (default "suite test rooms narrow validation"), PROFILES (default "ideal lds02"),
# SEED (the eval seed, default 7), OUT (each cell's JSON; default a temporary folder).
# The validation set is for reporting only: never choose a checkpoint or a recipe by it.
set -euo pipefail
cd "$(dirname "$0")/.."
ESCAPE=${ESCAPE:-target/release/escape}
CHECKPOINT=${CHECKPOINT:-checkpoints/ppo-swa/actor.weights}
EPISODES=${EPISODES:-600}
SEED=${SEED:-7}
OUT=${OUT:-$(mktemp -d)}
sets=()
for s in "$@"; do sets+=(--set "$s"); done
for s in suite narrow validation; do
  [ -d "$OUT/$s" ] || "$ESCAPE" "${sets[@]}" scenarios "$s" --out "$OUT/$s" >/dev/null 2>&1
done
echo "robot: ${*:-the default}; checkpoint $CHECKPOINT; base accel, latency 0.1 s; eval seed $SEED"
for scenes in ${SETS:-suite test rooms narrow validation}; do
  case $scenes in
    suite) groups=12; sc=(--scenarios "$OUT/suite") ;;
    test) groups=5; sc=() ;;
    rooms) groups=5; sc=(--scenarios scenarios/rooms) ;;
    narrow) groups=1; sc=(--scenarios "$OUT/narrow") ;;
    validation) groups=1; sc=(--scenarios "$OUT/validation") ;;
  esac
  per=$(( (EPISODES + groups - 1) / groups ))
  for profile in ${PROFILES:-ideal lds02}; do
    out=$OUT/$scenes-$profile.json
    "$ESCAPE" "${sets[@]}" --set "lidar.profile=\"$profile\"" --set "eval.seed=$SEED" eval "${sc[@]}" \
      --per-category "$per" --checkpoint "$CHECKPOINT" --base accel --latency 0.1 --policy-mode both \
      --json "$out" >/dev/null
    python3 - "$out" "$scenes" "$profile" <<'PY'
import json, sys
d = json.load(open(sys.argv[1]))
for m in d["methods"]:
    mode = "greedy" if m["name"].startswith("policy") else "sampled"
    groups = {g["category"]: g for g in m["per_category"]}
    open_rev = [f"{k} {groups[k]['reverse']:.3f}" for k in ("room", "clutter") if k in groups and groups[k].get("reverse") is not None]
    rev = m.get("reverse")
    print(f"{sys.argv[2]:<10} {sys.argv[3]:<6} {mode:<7} n={m['episodes']:4d} success {m['total']:.3f} "
          f"SPL {m['spl']:.3f} stuck {m['stuck']:.3f} collisions {m['collision']:.4f} "
          f"reverse {rev if rev is None else format(rev, '.3f')}" + (f" ({', '.join(open_rev)})" if open_rev else ""))
PY
  done
done
