# The escape image, for machines with a container registry: a multi-stage build from the
# public Rust and Debian images (override them with --build-arg). For machines without a
# registry (air-gapped, or this project's CI), deploy/build-image.sh builds the same image
# FROM scratch out of a binary built on the host (deploy/Dockerfile.local); without a
# registry this file fails at its first FROM, in the stage whose name says so.
#
#   docker build -t escape:local .
#
ARG RUST_IMAGE=rust:1.95-bookworm
ARG RUNTIME_IMAGE=debian:bookworm-slim

FROM ${RUST_IMAGE} AS build_needs_a_registry_without_one_run_deploy_build_image_sh
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin escape && strip target/release/escape

FROM ${RUNTIME_IMAGE}
RUN useradd --uid 10001 --user-group --no-create-home --home-dir /data escape \
 && mkdir -p /data/run /data/replay /data/logs /data/gate /data/scenes /data/secrets /etc/escape \
 && chown -R 10001:10001 /data
COPY --from=build_needs_a_registry_without_one_run_deploy_build_image_sh /src/target/release/escape /usr/local/bin/escape
COPY config/default.toml /etc/escape/default.toml
COPY checkpoints/ /usr/share/escape/checkpoints/
USER 10001:10001
WORKDIR /data
ENTRYPOINT ["/usr/local/bin/escape"]
CMD ["--help"]
