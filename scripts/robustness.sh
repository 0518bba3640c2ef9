#!/usr/bin/env bash
# The robustness matrix of docs/SENSORS.md and docs/SERVING.md: one robot (its --set
# overrides as arguments) on the hold and accel bases (100 ms latency, the config's limits),
# the suite, the test set and the hand-drawn rooms, the lidar profiles ideal / lds02 /
# hokuyo, greedy and sampled; one line per cell: success, SPL, stuck, collisions.
#
#   scripts/robustness.sh                                   # the default robot
#   scripts/robustness.sh robot.robot_radius=0.17           # a round one
#   scripts/robustness.sh 'lidar.mount=[0.05, 0.0, 0.0]'    # its lidar 5 cm ahead
#
# ESCAPE (the binary, default target/release/escape), CHECKPOINT (checkpoints/ppo-swa),
# SUITE (a folder from `escape scenarios suite`; made in a temporary folder if unset), OUT
# (where each cell's JSON goes, default a temporary folder), PROFILES (default "ideal lds02
# hokuyo"), BASES (default "hold accel"). About 25 min on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
ESCAPE=${ESCAPE:-target/release/escape}
CHECKPOINT=${CHECKPOINT:-checkpoints/ppo-swa/actor.weights}
OUT=${OUT:-$(mktemp -d)}
if [ -z "${SUITE:-}" ]; then
  SUITE=$OUT/suite
  "$ESCAPE" scenarios suite --out "$SUITE" >/dev/null
fi
sets=()
for s in "$@"; do sets+=(--set "$s"); done
echo "robot: ${*:-the default}; checkpoint $CHECKPOINT; latency 0.1 s; eval seed 7"
for base in ${BASES:-hold accel}; do
  for scenes in suite test rooms; do
    case $scenes in
      suite) sc=(--scenarios "$SUITE" --per-category 40) ;;
      test) sc=(--per-category 100) ;;
      rooms) sc=(--scenarios scenarios/rooms --per-category 60) ;;
    esac
    for profile in ${PROFILES:-ideal lds02 hokuyo}; do
      out=$OUT/$base-$scenes-$profile.json
      "$ESCAPE" "${sets[@]}" --set "lidar.profile=\"$profile\"" eval "${sc[@]}" --checkpoint "$CHECKPOINT" \
        --base "$base" --latency 0.1 --policy-mode both --json "$out" >/dev/null
      python3 - "$out" "$base" "$scenes" "$profile" <<'PY'
import json, sys
d = json.load(open(sys.argv[1]))
for m in d["methods"]:
    mode = "greedy" if m["name"].startswith("policy") else "sampled"
    print(f"{sys.argv[2]:<5} {sys.argv[3]:<5} {sys.argv[4]:<6} {mode:<7} n={m['episodes']:4d} "
          f"success {m['total']:.3f} SPL {m['spl']:.3f} stuck {m['stuck']:.3f} collisions {m['collision']:.4f}")
PY
    done
  done
done
