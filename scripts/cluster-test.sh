#!/usr/bin/env bash
# The training cluster for real: the image built FROM scratch from the host's binary,
# `docker compose up` with 2 actors (deploy/ci.toml: small and fast), then faults across
# containers, each with its figure:
#   1. transitions flow, learner updates rise, both actors' weights versions rise, a
#      checkpoint and an MCAP log appear on the volumes, the policy server answers Act;
#      the evaluator's promotion gate refuses the barely trained versions and serve answers
#      with the shipped checkpoint throughout;
#   2. `kill` the replay and start it again (default checkpoint interval: what it holds is
#      in its write-ahead log): nothing acknowledged is lost, the rate limiter's (or the
#      queue's) state comes back with it, and the actors are acknowledged again within 5 s
#      of it serving (15 s for PPO's queue, which waits for the learner to take a batch);
#   3. `docker network disconnect` one actor for 20 s: it catches up after reconnecting;
#   4. `kill` (SIGKILL) the learner and start it again: it resumes from its checkpoint and
#      issues no weights version twice (its versions start above every one published);
#   5. `--scale actor=3`: the new actor reads its training scenes from the shared cache;
#   6. TLS, mutual TLS and tokens (on throughout: the compose file's `certs` service makes
#      them): anonymous clients on the compose network are refused (plaintext: no answer;
#      TLS without a client certificate: refused; with one but no token: UNAUTHENTICATED),
#      and an independent client (grpcio) on the published policy port gets the matrix of
#      tests/tls_client.py;
# then `down -v`. Every wait is bounded; the whole run stops by itself.
# Usage: scripts/cluster-test.sh [ESCAPE_BINARY] [SERVE_CLIENT_BINARY]
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${1:-target/release/escape}
CLIENT=${2:-$(dirname "$BIN")/examples/serve_client}
export ESCAPE_CLUSTER_CONFIG=./deploy/ci.toml ESCAPE_IMAGE=escape:ci
PROJECT=escape-ci
if docker compose version >/dev/null 2>&1; then DC=(docker compose -p $PROJECT); else DC=(docker-compose -p $PROJECT); fi
NET=${PROJECT}_escape
t0=$SECONDS
say() { echo "cluster [$((SECONDS - t0)) s]: $*"; }
fail() {
  say "FAILED: $*"
  "${DC[@]}" ps || true
  "${DC[@]}" logs --tail 30 || true
  "${DC[@]}" down -v --remove-orphans >/dev/null 2>&1 || true
  exit 1
}
trap '"${DC[@]}" down -v --remove-orphans >/dev/null 2>&1 || true' EXIT
# A command that fails outside a check says which, rather than ending the script silently.
set -o errtrace
trap 'say "FAILED at line $LINENO: $BASH_COMMAND (exit $?)"' ERR

deploy/build-image.sh "$BIN" "$ESCAPE_IMAGE"
"${DC[@]}" down -v --remove-orphans >/dev/null 2>&1 || true
"${DC[@]}" up -d --scale actor=2 2>&1 | grep -v -i deprecat || true
say "up: $("${DC[@]}" ps -q | wc -l) containers"

cid() { "${DC[@]}" ps -q "$1" | sed -n "${2:-1}p"; }
# counter CONTAINER PORT NAME: one counter of the escape service in that container (0 if unknown).
counter() {
  docker exec "$1" /usr/local/bin/escape status --json "127.0.0.1:$2" 2>/dev/null |
    python3 -c "import json,sys; print(int(json.load(sys.stdin)['counters']['$3']))" 2>/dev/null || echo 0
}
# wait_for SECONDS WHAT COMMAND...: run COMMAND every 2 s until it succeeds.
wait_for() {
  local limit=$1 what=$2
  shift 2
  local until=$((SECONDS + limit))
  until "$@"; do
    [ $SECONDS -lt $until ] || fail "timed out after $limit s waiting for $what"
    sleep 2
  done
}
learner() { cid learner; }
replay() { cid replay; }
a1=$(cid actor 1); a2=$(cid actor 2)
[ -n "$a1" ] && [ -n "$a2" ] || fail "two actor containers expected"

# 1. Training flows.
flowing() {
  [ "$(counter "$(learner)" 50052 updates)" -ge 50 ] &&
    [ "$(counter "$a1" 50053 weights_version)" -ge 20 ] && [ "$(counter "$a2" 50053 weights_version)" -ge 20 ] &&
    [ "$(counter "$(learner)" 50052 checkpoints)" -ge 1 ]
}
wait_for 420 "updates, both actors' weights and a learner checkpoint" flowing
say "training: replay inserted $(counter "$(replay)" 50051 inserted), learner updates $(counter "$(learner)" 50052 updates), actor weights versions $(counter "$a1" 50053 weights_version) and $(counter "$a2" 50053 weights_version), learner checkpoints $(counter "$(learner)" 50052 checkpoints)"
tmp=$(mktemp -d)
has_files() {
  rm -rf "$tmp/run" "$tmp/logs"
  docker cp "$(learner):/data/run" "$tmp/run" 2>/dev/null && docker cp "$(cid evaluator):/data/logs" "$tmp/logs" 2>/dev/null &&
    [ -s "$tmp/run/ppo.ckpt" ] && [ -s "$tmp/run/actor.weights" ] && ls "$tmp"/logs/*.mcap >/dev/null 2>&1
}
wait_for 300 "ppo.ckpt and actor.weights on the run volume and an MCAP log on the logs volume" has_files
mcap=$(ls "$tmp"/logs/*.mcap | head -1)
say "volumes: ppo.ckpt $(stat -c %s "$tmp/run/ppo.ckpt") B, actor.weights $(stat -c %s "$tmp/run/actor.weights") B, $(ls "$tmp"/logs/*.mcap | wc -l) MCAP log(s), $(basename "$mcap") $(stat -c %s "$mcap") B"
if python3 -c "import mcap" 2>/dev/null; then
  python3 - "$mcap" <<'PY' || fail "the evaluator's MCAP log does not read back"
import sys
from mcap.reader import make_reader
with open(sys.argv[1], "rb") as f:
    topics = {}
    for _, channel, _ in make_reader(f).iter_messages():
        topics[channel.topic] = topics.get(channel.topic, 0) + 1
assert "/scan" in topics, topics
print("cluster: MCAP read back by the mcap package:", ", ".join(f"{t} {n}" for t, n in sorted(topics.items())))
PY
fi
# The policy port speaks mutual TLS and wants a token: the client takes the cluster's
# files, copied out of the secrets volume.
docker cp "$(cid serve):/data/secrets" "$tmp/secrets"
served() {
  ESCAPE_TLS_CA="$tmp/secrets/ca.pem" ESCAPE_TLS_CERT="$tmp/secrets/client.pem" ESCAPE_TLS_KEY="$tmp/secrets/client-key.pem" \
    ESCAPE_TOKEN_FILE="$tmp/secrets/actor-token" "$CLIENT" 127.0.0.1:50061 simple 1 >"$tmp/act.txt" 2>&1
}
wait_for 120 "an Act answer from the policy server on 127.0.0.1:50061" served
say "serve (mutual TLS, the actors' token): $(tail -1 "$tmp/act.txt")"
# The promotion gate: the evaluator scores the shipped checkpoint (its baseline), then
# judges the barely trained versions and refuses them; serve answers with the shipped
# checkpoint all along (checked again at the end).
ev=$(cid evaluator)
judged() { [ "$(counter "$ev" 50054 gate_refused)" -ge 1 ]; }
wait_for 420 "the evaluator's promotion gate to judge a version" judged
[ "$(counter "$ev" 50054 gate_promoted)" -eq 0 ] || fail "the gate promoted a barely trained version"
served_version() { counter "$(cid serve)" 50061 weights_version; }
shipped=$(served_version)
[ "$(counter "$(cid serve)" 50061 promoted_version)" -eq 0 ] && [ "$shipped" -gt 0 ] ||
  fail "serve does not answer with the shipped checkpoint (weights version $shipped, promoted $(counter "$(cid serve)" 50061 promoted_version))"
gate_line=$(docker logs "$ev" 2>&1 | grep "gate: version" | tail -1 | sed 's/.*gate: /gate: /')
say "promotion gate: $(counter "$ev" 50054 gate_refused) version(s) refused, none promoted ($gate_line); serve answers with the shipped checkpoint (weights version $shipped)"

# 2. Kill the replay, start it again.
before=$(counter "$(replay)" 50051 size)
acked_before=$(( $(counter "$a1" 50053 transitions_acked) + $(counter "$a2" 50053 transitions_acked) ))
"${DC[@]}" kill replay >/dev/null 2>&1
sleep 3
"${DC[@]}" start replay >/dev/null 2>&1
t_start=$SECONDS
# Both lines: the snapshot restored, then the write-ahead log replayed after it (logged a
# moment later; reading the second before it was written once ended the script silently).
restored() {
  local logs
  logs=$("${DC[@]}" logs replay 2>/dev/null) || return 1
  grep -q "write-ahead log" <<<"$logs" && [ "$(grep -c "replay on" <<<"$logs")" -ge 2 ]
}
wait_for 60 "the replay to replay its write-ahead log and serve" restored
t_serving=$SECONDS
restored_line=$("${DC[@]}" logs replay 2>/dev/null | { grep "restored" || true; } | tail -1 | sed 's/.*restored/restored/')
restored_line=${restored_line:-"no snapshot yet"}
wal_line=$("${DC[@]}" logs replay 2>/dev/null | grep "write-ahead log" | tail -1 | sed 's/.*write-ahead log [^:]*: //')
# Nothing acknowledged before the kill is lost: the restarted replay's insert count (its
# checkpoint plus its write-ahead log) is at least what the actors had been acknowledged.
inserted_after=$(counter "$(replay)" 50051 inserted)
[ "$inserted_after" -ge "$acked_before" ] || fail "the restarted replay holds $inserted_after inserted transitions; the actors had $acked_before acknowledged before the kill"
# How long the restart held the actors up: from the replay's "replay on" line to each
# actor's first acknowledgement after reconnecting (both log lines carry the same host's
# clock).
replay_on=$(docker logs "$(replay)" 2>&1 | { grep "replay on" || true; } | tail -1 | awk '{print $1}')
acked_again() {
  [ -n "$(docker logs --since "$replay_on" "$a1" 2>&1 | grep "acknowledged again")" ] &&
    [ -n "$(docker logs --since "$replay_on" "$a2" 2>&1 | grep "acknowledged again")" ]
}
wait_for 60 "both actors acknowledged again by the restarted replay" acked_again
acked_after=$(python3 - "$replay_on" \
  "$(docker logs --since "$replay_on" "$a1" 2>&1 | grep "acknowledged again" | head -1 | awk '{print $1}')" \
  "$(docker logs --since "$replay_on" "$a2" 2>&1 | grep "acknowledged again" | head -1 | awk '{print $1}')" <<'PY'
import sys
from datetime import datetime
t = [datetime.fromisoformat(s.rstrip("Z")[:26]) for s in sys.argv[1:]]
print(f"{max((x - t[0]).total_seconds() for x in t[1:]):.2f}")
PY
)
# A queue (PPO) restored full holds the actors until the learner has reconnected and taken
# an update's rows (its reconnect backs off up to a few seconds); a replay's rate limiter
# admits them at once.
if grep -q "^queue = true" "$ESCAPE_CLUSTER_CONFIG"; then bound=15; else bound=5; fi
python3 -c "import sys; sys.exit(0 if float('$acked_after') <= $bound else 1)" ||
  fail "the actors were acknowledged again only $acked_after s after the restarted replay served (at most $bound s: the rate limiter's state must survive the restart)"
limiter_line=$("${DC[@]}" logs replay 2>/dev/null | { grep "rate limiter after restore" || true; } | tail -1 | sed 's/.*rate limiter/rate limiter/')
say "replay killed (SIGKILL) with $before transitions, $acked_before acknowledged to the actors, and restarted: $restored_line, then the write-ahead log: $wal_line; ${limiter_line:-rate limiter state restored as it was}; $inserted_after inserted after the restart, 0 acknowledged lost; both actors acknowledged again $acked_after s after it served ($((SECONDS - t_start)) s after the start; reconnects: $(counter "$a1" 50053 reconnects), $(counter "$a2" 50053 reconnects))"

# 3. Cut one actor off the network for 20 s.
v_cut=$(counter "$a2" 50053 weights_version)
docker network disconnect "$NET" "$a2"
sleep 20
lv=$(counter "$(learner)" 50052 weights_version)
docker network connect "$NET" "$a2"
t_con=$SECONDS
caught_up() { [ "$(counter "$a2" 50053 weights_version)" -ge "$lv" ]; }
wait_for 120 "the reconnected actor to catch up with the learner's weights" caught_up
say "actor cut off for 20 s at weights v$v_cut (learner at v$lv when reconnected): caught up to v$(counter "$a2" 50053 weights_version) in $((SECONDS - t_con)) s"

# 4. SIGKILL the learner, start it again: it resumes from its checkpoint, and no weights
# version is issued twice.
u_before=$(counter "$(learner)" 50052 updates)
v_before=$(counter "$(learner)" 50052 weights_version)
"${DC[@]}" kill learner >/dev/null 2>&1
v_held=$(counter "$a1" 50053 weights_version)
"${DC[@]}" start learner >/dev/null 2>&1
t_re=$SECONDS
resumed() { [ "$(counter "$(learner)" 50052 resumed_from)" -gt 0 ] && [ "$(counter "$(learner)" 50052 updates)" -gt "$(counter "$(learner)" 50052 resumed_from)" ]; }
wait_for 120 "the restarted learner to resume and update" resumed
v_first=$(docker logs "$(learner)" 2>&1 | sed -n 's/.*learner: weights version \([0-9]*\).*/\1/p' | tail -1)
[ -n "$v_first" ] && [ "$v_first" -gt "$v_before" ] && [ "$v_first" -gt "$v_held" ] ||
  fail "the resumed learner's first weights version is ${v_first:-unknown}; the killed learner had published $v_before (actor 1 held $v_held): a version issued twice"
taken() { [ "$(counter "$a1" 50053 weights_version)" -ge "$v_first" ]; }
wait_for 60 "actor 1 to take the resumed learner's weights" taken
say "learner SIGKILLed at $u_before updates (version $v_before published, actor 1 held v$v_held): resumed from update $(counter "$(learner)" 50052 resumed_from), its first version $v_first (none issued twice), updating again $((SECONDS - t_re)) s later (now $(counter "$(learner)" 50052 updates)); actor 1 on v$(counter "$a1" 50053 weights_version)"

# 5. Scale up: the new actor reads the training scenes from the shared scene cache that the
# first actors wrote, instead of making them again.
"${DC[@]}" up -d --no-recreate --scale actor=3 2>&1 | grep -v -i deprecat || true
a3=$("${DC[@]}" ps -q actor | grep -v -e "$a1" -e "$a2" | head -1)
[ -n "$a3" ] || fail "no third actor container after --scale actor=3"
from_cache() { docker logs "$a3" 2>&1 | grep -q "read from the scene cache"; }
wait_for 120 "the third actor to read its scenes from the scene cache" from_cache
say "scaled to 3 actors: $(docker logs "$a3" 2>&1 | grep "read from the scene cache" | tail -1 | sed 's/.*actor [0-9]*: //')"

# 6. Anonymous clients on the compose network, and an independent client on the policy port.
anon() {
  timeout 30 docker run --rm --network "$NET" -v "${PROJECT}_secrets:/data/secrets:ro" "$@" "$ESCAPE_IMAGE" \
    status replay:50051 2>&1 && echo "ANSWERED"
}
plain=$(anon) || true
grep -q ANSWERED <<<"$plain" && fail "a plaintext client on the compose network was answered: $plain"
no_cert=$(anon -e ESCAPE_TLS_CA=/data/secrets/ca.pem) || true
grep -q ANSWERED <<<"$no_cert" && fail "a TLS client without a client certificate was answered: $no_cert"
no_token=$(anon -e ESCAPE_TLS_CA=/data/secrets/ca.pem -e ESCAPE_TLS_CERT=/data/secrets/client.pem \
  -e ESCAPE_TLS_KEY=/data/secrets/client-key.pem) || true
grep -q "bearer token" <<<"$no_token" || fail "a client with a certificate but no token was not refused for its token: $no_token"
say "anonymous clients on the network refused: plaintext ($(tail -1 <<<"$plain" | cut -c1-90)), TLS without a client certificate ($(tail -1 <<<"$no_cert" | cut -c1-90)), no token ($(tail -1 <<<"$no_token" | cut -c1-90))"
if python3 -c "import grpc" 2>/dev/null; then
  full=$(grep -v '^#' "$tmp/secrets/token" | head -1)
  actor=$(cut -d' ' -f1 "$tmp/secrets/actor-token")
  matrix=$(python3 tests/tls_client.py 127.0.0.1:50061 /escape.v1.Policy/Info --certs "$tmp/secrets" --token "$full" --actor-token "$actor") ||
    fail "the policy port's TLS and token matrix: $matrix"
  say "policy port, independent grpcio client: $matrix"
fi
[ "$(counter "$(replay)" 50051 tls)" -eq 2 ] || fail "the replay does not report mutual TLS (tls=2)"
[ "$(served_version)" -eq "$shipped" ] ||
  fail "serve moved off the shipped checkpoint (weights version $shipped -> $(served_version)) with nothing promoted"

"${DC[@]}" down -v --remove-orphans >/dev/null 2>&1
trap - EXIT
rm -rf "$tmp"
say "passed: 6 checks, down -v"
