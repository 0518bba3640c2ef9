#!/usr/bin/env bash
# Runs every cargo-fuzz target in fuzz/ for SECONDS each (default 20), from the seeds in
# fuzz/seeds/<target>, two at a time (libFuzzer's one process uses one core); a crash stops
# the run and leaves its input in fuzz/artifacts/<target>/ (docs/FUZZING.md: turn it into a
# regression test).
# Usage: scripts/fuzz.sh [SECONDS] [TARGET...]
#        scripts/fuzz.sh build        (build the targets only: CI builds them early, niced,
#                                      beside the tests)
# The build goes to $ESCAPE_FUZZ_TARGET when set (CI keeps it between runs), else fuzz/target.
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
dir=()
if [ -n "${ESCAPE_FUZZ_TARGET:-}" ]; then dir=(--target-dir "$ESCAPE_FUZZ_TARGET"); fi
start=$SECONDS
cargo fuzz build -O "${dir[@]}" 2>&1 | tail -n 3
echo "fuzz targets built in $((SECONDS - start)) s"
if [ "$secs" = build ]; then exit 0; fi
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then mapfile -t targets < <(cargo fuzz list); fi

# One target for $secs seconds; its summary, or the log's tail and why it stopped. Status 1
# on a crash or a target that did not run.
run() {
  local t="$1" log
  # Targets without committed seeds start from nothing (git keeps no empty folder).
  mkdir -p "corpus/$t" "seeds/$t"
  log="$(mktemp)"
  if ! cargo fuzz run -O "${dir[@]}" "$t" "corpus/$t" "seeds/$t" -- \
    -max_total_time="$secs" -rss_limit_mb=2048 -max_len=65536 -print_final_stats=1 >"$log" 2>&1; then
    echo "== $t: ${secs} s"
    tail -n 40 "$log"
    if [ -n "$(ls -A "artifacts/$t" 2>/dev/null)" ]; then
      echo "fuzz target $t found a crash: its input is in fuzz/artifacts/$t/"
    else
      echo "fuzz target $t did not run (the log above says why)"
    fi
    return 1
  fi
  echo "== $t: ${secs} s"
  grep -E "^(#[0-9]+ *DONE|stat::number_of_executed_units|stat::peak_rss_mb)" "$log" || tail -n 5 "$log"
}

failed=0
for ((i = 0; i < ${#targets[@]}; i += 2)); do
  pids=()
  for t in "${targets[@]:i:2}"; do
    out="$(mktemp)"
    (if run "$t" >"$out" 2>&1; then echo 0; else echo 1; fi >"$out.rc") &
    pids+=("$!:$out")
  done
  for p in "${pids[@]}"; do
    wait "${p%%:*}" || true
    cat "${p#*:}"
    if [ "$(cat "${p#*:}.rc")" != 0 ]; then failed=1; fi
  done
  if [ "$failed" != 0 ]; then exit 1; fi
done
echo "fuzz: ${#targets[@]} targets, ${secs} s each, no crash"
