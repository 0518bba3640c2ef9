#!/usr/bin/env bash
# Verifies that third_party/burn-flex is the published burn-flex 0.22.1 plus the patches in
# third_party/patches/, and nothing else (third_party/burn-flex/PATCHES.md): the pristine crate is fetched
# from crates.io (or read from BURN_FLEX_CRATE, or the copy cached under ~/.cache), its
# SHA-256 checked, the files the copy leaves out removed, each patch applied in order with
# `patch -p1`, and the result compared with the copy byte for byte. Exits non-zero, naming
# the first difference, when they disagree.
#
#   scripts/verify-patches.sh             # check
#   scripts/verify-patches.sh --refresh   # rewrite the copy from upstream + the patches
set -euo pipefail
cd "$(dirname "$0")/.."
VERSION=0.22.1
SHA256=7e05d08ef48d738fadf13f8689b634f8b396d5a8cbb27d0a87f61e163d241846
URL=https://static.crates.io/crates/burn-flex/burn-flex-$VERSION.crate
COPY=third_party/burn-flex
# What the copy leaves out of the published crate, and what it adds beside it.
DROPPED=(.cargo_vcs_info.json BENCHMARKS.md COMPARISON.md Cargo.lock)
ADDED=(PATCHES.md .cargo-ok)
cache=${HOME:-/tmp}/.cache/escape-upstream
crate=${BURN_FLEX_CRATE:-$cache/burn-flex-$VERSION.crate}
if [ ! -f "$crate" ]; then
  mkdir -p "$(dirname "$crate")"
  curl -sSfL --retry 3 -o "$crate.part" "$URL"
  mv "$crate.part" "$crate"
fi
echo "$SHA256  $crate" | sha256sum -c --quiet - || { echo "verify-patches: $crate is not burn-flex $VERSION as published (SHA-256 differs)" >&2; exit 1; }
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
tar xzf "$crate" -C "$work"
tree=$work/burn-flex-$VERSION
for f in "${DROPPED[@]}"; do rm -rf "${tree:?}/$f"; done
for p in third_party/patches/burn-flex-*.diff; do
  patch -s -p1 -d "$tree" --no-backup-if-mismatch < "$p" || { echo "verify-patches: $p does not apply to burn-flex $VERSION" >&2; exit 1; }
done
if [ "${1:-}" = "--refresh" ]; then
  keep=$(mktemp -d)
  for f in "${ADDED[@]}"; do [ -e "$COPY/$f" ] && cp -a "$COPY/$f" "$keep/"; done
  rm -rf "$COPY" && cp -a "$tree" "$COPY" && cp -a "$keep/." "$COPY/" && rm -rf "$keep"
  echo "verify-patches: $COPY rewritten from burn-flex $VERSION and $(ls third_party/patches/burn-flex-*.diff | wc -l) patches"
  exit 0
fi
excludes=()
for f in "${ADDED[@]}"; do excludes+=(-x "$f"); done
if ! diff -r "${excludes[@]}" "$tree" "$COPY" > "$work/diff.txt"; then
  echo "verify-patches: $COPY is not burn-flex $VERSION plus third_party/patches/:" >&2
  head -40 "$work/diff.txt" >&2
  exit 1
fi
echo "verify-patches: $COPY is burn-flex $VERSION plus $(ls third_party/patches/burn-flex-*.diff | wc -l) patches, byte for byte"
