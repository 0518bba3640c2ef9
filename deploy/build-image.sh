#!/usr/bin/env bash
# Builds the escape image with no registry: the host's release binary (stripped) and the
# shared libraries `ldd` names, FROM scratch (deploy/Dockerfile.local). A user with a
# registry can use the Dockerfile at the root instead (`docker build -t escape:local .`); both give the same layout:
#   /usr/local/bin/escape, /etc/escape/default.toml, /usr/share/escape/checkpoints/,
#   /data (owned by uid 10001, the user it runs as).
# Usage: deploy/build-image.sh [ESCAPE_BINARY] [TAG]   (defaults: target/release/escape, escape:local)
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${1:-${CARGO_TARGET_DIR:-target}/release/escape}
TAG=${2:-escape:local}
[ -x "$BIN" ] || { echo "build-image: no binary at $BIN (cargo build --release first)" >&2; exit 1; }
CTX=$(mktemp -d)
trap 'rm -rf "$CTX"' EXIT
mkdir -p "$CTX/rootfs/usr/local/bin" "$CTX/rootfs/etc/escape" "$CTX/rootfs/usr/share/escape" \
  "$CTX/rootfs/tmp" "$CTX/data/run" "$CTX/data/replay" "$CTX/data/logs" "$CTX/data/gate" "$CTX/data/scenes" "$CTX/data/secrets"
chmod 1777 "$CTX/rootfs/tmp"
strip -o "$CTX/rootfs/usr/local/bin/escape" "$BIN"
# The libraries the binary links, at the paths the loader looks for them.
for lib in $(ldd "$BIN" | awk '/=>/ {print $3} /ld-linux/ {print $1}'); do
  [ -f "$lib" ] || continue
  mkdir -p "$CTX/rootfs$(dirname "$lib")"
  cp -L "$lib" "$CTX/rootfs$lib"
done
printf 'root:x:0:0:root:/:/sbin/nologin\nescape:x:10001:10001:escape:/data:/sbin/nologin\n' > "$CTX/rootfs/etc/passwd"
printf 'root:x:0:\nescape:x:10001:\n' > "$CTX/rootfs/etc/group"
cp config/default.toml "$CTX/rootfs/etc/escape/default.toml"
cp -r checkpoints "$CTX/rootfs/usr/share/escape/checkpoints"
cp deploy/Dockerfile.local "$CTX/Dockerfile"
docker build -q -t "$TAG" "$CTX" >/dev/null
size=$(docker image inspect "$TAG" --format '{{.Size}}')
echo "build-image: $TAG built FROM scratch ($((size / 1000000)) MB) from $BIN"
