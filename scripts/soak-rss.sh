#!/usr/bin/env bash
# The resident memory of a long run, every 10 s: `scripts/soak-rss.sh [escape train args...]`.
# Prints "elapsed_s rss_kB" lines to stdout while the run's own log goes to soak-train.log;
# the run ends by itself (escape train --minutes, default 60). BENCHMARKS.md, "Endurance".
set -euo pipefail
bin=${ESCAPE_BIN:-target/release/escape}
out=${SOAK_OUT:-runs/soak}
"$bin" train --out "$out" "$@" > soak-train.log 2>&1 &
pid=$!
start=$(date +%s)
while kill -0 "$pid" 2>/dev/null; do
  echo "$(( $(date +%s) - start )) $(awk '/VmRSS/{print $2}' "/proc/$pid/status" 2>/dev/null || echo 0)"
  sleep 10
done
wait "$pid"
