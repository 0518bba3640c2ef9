#!/usr/bin/env bash
# Runs every cargo-fuzz target in fuzz/ for SECONDS each (default 20), from the seeds in
# fuzz/seeds/<target>; a crash stops the run and leaves its input in
# fuzz/artifacts/<target>/ (docs/FUZZING.md: turn it into a regression test).
# Usage: scripts/fuzz.sh [SECONDS] [TARGET...]
set -euo pipefail
cd "$(dirname "$0")/.."
secs="${1:-20}"
shift || true
if ! command -v cargo-fuzz >/dev/null; then
  echo "installing cargo-fuzz (once)"
  cargo install cargo-fuzz --locked --version 0.13.2
fi
# cargo-fuzz passes nightly flags (-Zsanitizer=address); the stable toolchain accepts them
# with RUSTC_BOOTSTRAP=1 (the only toolchain this project assumes is stable).
export RUSTC_BOOTSTRAP=1
cd fuzz
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then mapfile -t targets < <(cargo fuzz list); fi
start=$SECONDS
cargo fuzz build -O 2>&1 | tail -n 3
echo "fuzz targets built in $((SECONDS - start)) s"
for t in "${targets[@]}"; do
  # Targets without committed seeds start from nothing (git keeps no empty folder).
  mkdir -p "corpus/$t" "seeds/$t"
  echo "== $t: ${secs} s"
  log="$(mktemp)"
  if ! cargo fuzz run -O "$t" "corpus/$t" "seeds/$t" -- \
    -max_total_time="$secs" -rss_limit_mb=2048 -max_len=65536 -print_final_stats=1 >"$log" 2>&1; then
    tail -n 40 "$log"
    if [ -n "$(ls -A "artifacts/$t" 2>/dev/null)" ]; then
      echo "fuzz target $t found a crash: its input is in fuzz/artifacts/$t/"
    else
      echo "fuzz target $t did not run (the log above says why)"
    fi
    exit 1
  fi
  grep -E "^(#[0-9]+ *DONE|stat::number_of_executed_units|stat::peak_rss_mb)" "$log" || tail -n 5 "$log"
done
echo "fuzz: ${#targets[@]} targets, ${secs} s each, no crash"
