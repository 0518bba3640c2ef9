# escape: the training cluster in containers.
#
#   deploy/build-image.sh                      # the image, FROM scratch, from the host's binary (no registry needed)
#   docker compose up -d --scale actor=2       # (docker-compose with Compose v1)
#   docker compose logs -f learner             # progress; `escape status` works inside any container
#   docker compose down                        # keeps the volumes; `down -v` deletes them
#
# Services: replay (the transitions), learner (SAC updates, weights, checkpoints), actor
# (xN: simulated episodes, scale with --scale actor=N), evaluator (follows the learner's
# weights: a Table I row and an MCAP log per version), serve (the policy for robots,
# hot-reloading the learner's weights). Every service binds 0.0.0.0 inside the `escape`
# network only; the only ports published to the host are the policy endpoint (50061) and
# Prometheus metrics of replay (9101), learner (9102) and serve (9105), on 127.0.0.1.
# Volumes: `run` (learner checkpoint and actor.weights; serve reads it read-only),
# `replay` (replay snapshots), `logs` (the evaluator's follow.csv and MCAP logs).
# The config is deploy/cluster.toml (ESCAPE_CLUSTER_CONFIG picks another file).

x-escape: &escape
  image: ${ESCAPE_IMAGE:-escape:local}
  init: true
  restart: unless-stopped
  environment:
    ESCAPE_CONFIG: /etc/escape/cluster.toml
    RUST_LOG: ${RUST_LOG:-info}
  networks: [escape]
  stop_grace_period: 30s

services:
  replay:
    <<: *escape
    command: [replay, --listen, "0.0.0.0:50051", --checkpoint, /data/replay/replay.ckpt, --metrics, "0.0.0.0:9101"]
    volumes:
      - ${ESCAPE_CLUSTER_CONFIG:-./deploy/cluster.toml}:/etc/escape/cluster.toml:ro
      - replay:/data/replay
    ports: ["127.0.0.1:9101:9101"]
    healthcheck:
      test: [CMD, /usr/local/bin/escape, health, "127.0.0.1:50051"]
      interval: 5s
      timeout: 4s
      retries: 5
      start_period: 5s

  learner:
    <<: *escape
    command: [learner, --replay, "replay:50051", --listen, "0.0.0.0:50052", --out, /data/run, --metrics, "0.0.0.0:9102"]
    volumes:
      - ${ESCAPE_CLUSTER_CONFIG:-./deploy/cluster.toml}:/etc/escape/cluster.toml:ro
      - run:/data/run
    ports: ["127.0.0.1:9102:9102"]
    depends_on:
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
    command: [actor, --replay, "replay:50051", --learner, "learner:50052", --id-from-host, --listen, "0.0.0.0:50053", --metrics, "0.0.0.0:9103", --scene-cache, /data/scenes]
    volumes:
      - ${ESCAPE_CLUSTER_CONFIG:-./deploy/cluster.toml}:/etc/escape/cluster.toml:ro
      - scenes:/data/scenes
    depends_on:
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
    command: [eval, --follow, "learner:50052", --follow-csv, /data/logs/follow.csv, --mcap, /data/logs, --per-category, "5", --threads, "1", --keep-mcap, "50"]
    volumes:
      - ${ESCAPE_CLUSTER_CONFIG:-./deploy/cluster.toml}:/etc/escape/cluster.toml:ro
      - logs:/data/logs
    depends_on:
      learner: {condition: service_healthy}

  serve:
    <<: *escape
    command: [serve, --checkpoint, /data/run/actor.weights, --wait, --listen, "0.0.0.0:50061", --metrics, "0.0.0.0:9105"]
    volumes:
      - ${ESCAPE_CLUSTER_CONFIG:-./deploy/cluster.toml}:/etc/escape/cluster.toml:ro
      - run:/data/run:ro
    ports: ["127.0.0.1:50061:50061", "127.0.0.1:9105:9105"]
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
  scenes:

networks:
  escape:
