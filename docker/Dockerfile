# Locus: the context service and its CLI in a small Debian image.
#
#   podman build --format docker -f docker/Dockerfile -t locus .
#   docker build -f docker/Dockerfile -t locus .
#
# Targets: `runtime` (the default, last stage) and `harness` (adds locus-sim for
# the compose load job). The FROM images are the official ones; on a machine
# with no registry, docker/bootstrap-images.sh makes local stand-ins.
#
# Cache mounts (BuildKit / buildah) keep the crates and target/ between builds,
# so a source change rebuilds only our own crates.

ARG RUST_IMAGE=docker.io/library/rust:1.95-slim-bookworm
ARG RUNTIME_IMAGE=docker.io/library/debian:bookworm-slim

FROM ${RUST_IMAGE} AS builder
WORKDIR /src
# No debuginfo in the shipped binaries (the workspace keeps line tables for
# profiling; cargo strips debuginfo when none is asked for).
ENV CARGO_PROFILE_RELEASE_DEBUG=false \
    CARGO_TERM_COLOR=never \
    CARGO_INCREMENTAL=0
COPY . .
RUN --mount=type=cache,id=locus-cargo-registry,target=/usr/local/cargo/registry,sharing=locked \
    --mount=type=cache,id=locus-target,target=/src/target,sharing=locked \
    cargo build --release --locked -p locus-server -p locus-client \
 && mkdir -p /out \
 && cp target/release/locus-server target/release/locus /out/

FROM builder AS harness-builder
RUN --mount=type=cache,id=locus-cargo-registry,target=/usr/local/cargo/registry,sharing=locked \
    --mount=type=cache,id=locus-target,target=/src/target,sharing=locked \
    cargo build --release --locked -p sim-harness --bin locus-sim \
 && cp target/release/locus-sim /out/

FROM ${RUNTIME_IMAGE} AS base
# A fixed uid/gid so a bind-mounted data directory can be chowned to match.
RUN groupadd --system --gid 10001 locus \
 && useradd --system --uid 10001 --gid locus --home-dir /var/lib/locus --shell /usr/sbin/nologin locus \
 && install -d -o locus -g locus -m 0750 /var/lib/locus
ENV LOCUS_LISTEN=0.0.0.0:50051 \
    LOCUS_DATA_DIR=/var/lib/locus \
    LOCUS_SERVER=http://127.0.0.1:50051
WORKDIR /var/lib/locus
USER locus

# The load generator for docker/compose.yaml (profile `load`): not the service image.
FROM base AS harness
COPY --from=harness-builder /out/locus-sim /out/locus /usr/local/bin/
ENTRYPOINT ["locus-sim"]

FROM base AS runtime
COPY --from=builder /out/locus-server /out/locus /usr/local/bin/
VOLUME /var/lib/locus
EXPOSE 50051
# locus-server handles SIGTERM itself (graceful drain, store flushed, exit 0),
# so it runs as PID 1 with no init.
STOPSIGNAL SIGTERM
HEALTHCHECK --interval=30s --timeout=5s --start-period=10s --retries=3 \
    CMD ["locus", "--server", "http://127.0.0.1:50051", "health"]
ENTRYPOINT ["locus-server"]
