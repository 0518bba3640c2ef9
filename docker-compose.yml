# escape: the training cluster in containers.
#
#   deploy/build-image.sh                      # the image, FROM scratch, from the host's binary (no registry needed)
#   docker compose up -d --scale actor=2       # (docker-compose with Compose v1)
#   docker compose logs -f learner             # progress; `escape status` works inside any container
#   docker compose down                        # keeps the volumes; `down -v` deletes them
#
# Services: replay (the transitions: a queue, each learned from once), learner (PPO, the
# shipped method: updates, weights, checkpoints; `--method ours` on learner, actor and
# evaluator and `replay.queue = false` in the config train the paper's SAC), actor
# (xN: simulated episodes, scale with --scale actor=N), evaluator (follows the learner's
# weights: a Table I row and an MCAP log per version, and the promotion gate: each version
# scored on the gate set as robots get it, promoted only when at least as good as the
# shipped checkpoint and every earlier promotion), serve (the policy for robots: the shipped
# checkpoint until the gate promotes a version, then each promoted one; never weights
# nobody evaluated — docs/DISTRIBUTED.md, "The promotion gate"). Every service binds 0.0.0.0 inside the `escape`
# network only; the only ports published to the host are the policy endpoint (50061) and
# Prometheus metrics of replay (9101), learner (9102) and serve (9105), on 127.0.0.1.
# Volumes: `run` (learner checkpoint and actor.weights), `replay` (replay snapshots),
# `logs` (the evaluator's follow.csv and MCAP logs), `gate` (the gate's scenes, its record
# promotions.jsonl and the promoted weights; serve reads it read-only). Roll back:
# `docker-compose run serve serve --promoted /data/gate --pin VERSION ...`, or set the
# command's --pin.
# The config is deploy/cluster.toml (ESCAPE_CLUSTER_CONFIG picks another file).
#
# Security: TLS, mutual TLS and bearer tokens on every gRPC port. The one-shot `certs`
# service writes a CA, certificates and tokens into the `secrets` volume on the first `up`
# (`escape certs --if-missing`); every role reads them (ESCAPE_TLS_*, ESCAPE_TOKEN_FILE). The
# learner, replay and serve hold the full token; actors and the evaluator the actors' token
# (scope `actor`: insert and read weights, not sample or checkpoint). A client of the
# published policy port needs ca.pem, client.pem, client-key.pem and a token: copy them out
# with `docker cp "$(docker compose ps -q serve)":/data/secrets ./secrets`. Rotate: `down`,
# `docker volume rm <project>_secrets`, `up` (docs/DISTRIBUTED.md, "Security").

x-env: &env
  ESCAPE_CONFIG: /etc/escape/cluster.toml
  RUST_LOG: ${RUST_LOG:-info}
  ESCAPE_TLS_CERT: /data/secrets/server.pem
  ESCAPE_TLS_KEY: /data/secrets/server-key.pem
  ESCAPE_TLS_CA: /data/secrets/ca.pem
  ESCAPE_TLS_CLIENT_CA: /data/secrets/ca.pem
  ESCAPE_TOKEN_FILE: /data/secrets/token

x-escape: &escape
  image: ${ESCAPE_IMAGE:-escape:local}
  init: true
  restart: unless-stopped
  environment: *env
  networks: [escape]
  stop_grace_period: 30s

services:
  certs:
    image: ${ESCAPE_IMAGE:-escape:local}
    command: [certs, --out, /data/secrets, --hosts, "replay,learner,serve,localhost,127.0.0.1", --token, --if-missing]
    volumes:
      - secrets:/data/secrets
    restart: "no"
    network_mode: none

  replay:
    <<: *escape
    command: [replay, --listen, "0.0.0.0:50051", --checkpoint, /data/replay/replay.ckpt, --metrics, "0.0.0.0:9101"]
    volumes:
      - ${ESCAPE_CLUSTER_CONFIG:-./deploy/cluster.toml}:/etc/escape/cluster.toml:ro
      - replay:/data/replay
      - secrets:/data/secrets:ro
    ports: ["127.0.0.1:9101:9101"]
    depends_on:
      certs: {condition: service_completed_successfully}
    healthcheck:
      test: [CMD, /usr/local/bin/escape, health, "127.0.0.1:50051"]
      interval: 5s
      timeout: 4s
      retries: 5
      start_period: 5s

  learner:
    <<: *escape
    command: [learner, --method, ppo, --replay, "replay:50051", --listen, "0.0.0.0:50052", --out, /data/run, --metrics, "0.0.0.0:9102"]
    volumes:
      - ${ESCAPE_CLUSTER_CONFIG:-./deploy/cluster.toml}:/etc/escape/cluster.toml:ro
      - run:/data/run
      - secrets:/data/secrets:ro
    ports: ["127.0.0.1:9102:9102"]
    depends_on:
      certs: {condition: service_completed_successfully}
      replay: {condition: service_healthy}
    healthcheck:
      test: [CMD, /usr/local/bin/escape, health, "127.0.0.1:50052"]
      interval: 5s
      timeout: 4s
      retries: 5
      start_period: 10s

  actor:
    <<: *escape
    # Each replica takes its id (and so its seeds) from its container's host name.
    # The training scenes are made by the first actor and read back by every later one
    # (replicas added with --scale, restarts) from the shared scenes volume.
    command: [actor, --method, ppo, --replay, "replay:50051", --learner, "learner:50052", --id-from-host, --listen, "0.0.0.0:50053", --metrics, "0.0.0.0:9103", --scene-cache, /data/scenes]
    volumes:
      - ${ESCAPE_CLUSTER_CONFIG:-./deploy/cluster.toml}:/etc/escape/cluster.toml:ro
      - scenes:/data/scenes
      - secrets:/data/secrets:ro
    environment:
      <<: *env
      ESCAPE_TOKEN_FILE: /data/secrets/actor-token
    depends_on:
      certs: {condition: service_completed_successfully}
      replay: {condition: service_healthy}
      learner: {condition: service_healthy}
    healthcheck:
      test: [CMD, /usr/local/bin/escape, health, "127.0.0.1:50053"]
      interval: 5s
      timeout: 4s
      retries: 5
      start_period: 30s

  evaluator:
    <<: *escape
    command: [eval, --method, ppo, --follow, "learner:50052", --follow-csv, /data/logs/follow.csv, --mcap, /data/logs, --per-category, "5", --threads, "1", --keep-mcap, "50", --promote, /data/gate, --listen, "0.0.0.0:50054"]
    volumes:
      - ${ESCAPE_CLUSTER_CONFIG:-./deploy/cluster.toml}:/etc/escape/cluster.toml:ro
      - logs:/data/logs
      - gate:/data/gate
      - secrets:/data/secrets:ro
    environment:
      <<: *env
      ESCAPE_TOKEN_FILE: /data/secrets/actor-token
    depends_on:
      certs: {condition: service_completed_successfully}
      learner: {condition: service_healthy}

  serve:
    <<: *escape
    command: [serve, --promoted, /data/gate, --listen, "0.0.0.0:50061", --metrics, "0.0.0.0:9105"]
    volumes:
      - ${ESCAPE_CLUSTER_CONFIG:-./deploy/cluster.toml}:/etc/escape/cluster.toml:ro
      - gate:/data/gate:ro
      - secrets:/data/secrets:ro
    ports: ["127.0.0.1:50061:50061", "127.0.0.1:9105:9105"]
    depends_on:
      certs: {condition: service_completed_successfully}
    healthcheck:
      test: [CMD, /usr/local/bin/escape, health, "127.0.0.1:50061"]
      interval: 5s
      timeout: 4s
      retries: 10
      start_period: 60s

volumes:
  run:
  replay:
  logs:
  gate:
  scenes:
  secrets:

networks:
  escape:
