# Locus beside a cell controller.
#
#   docker compose -f docker/compose.yaml up -d --build        # the service
#   docker compose -f docker/compose.yaml --profile load run --rm load
#                                                              # + a load run
# The podman equivalents are in the README (podman 4.3 has no compose of its own).
name: locus

services:
  locus:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: runtime
    image: localhost/locus:latest
    restart: unless-stopped
    environment:
      LOCUS_LOG_FORMAT: json
      # Prometheus metrics (GET /metrics); off unless set.
      LOCUS_METRICS_LISTEN: 0.0.0.0:9090
      # On a shared network, require tokens for writes (the server warns
      # loudly without them), e.g. a file of tokens mounted read-only:
      # LOCUS_AUTH_TOKENS_FILE: /run/secrets/locus-tokens
    ports:
      # The cell controller's side: all interfaces by default. LOCUS_PUBLISH
      # picks the host side, e.g. LOCUS_PUBLISH=127.0.0.1:50051 for this host only.
      - "${LOCUS_PUBLISH:-50051}:50051"
      # Metrics for this host's Prometheus only, unless LOCUS_METRICS_PUBLISH says otherwise.
      - "${LOCUS_METRICS_PUBLISH:-127.0.0.1:9090}:9090"
    volumes:
      - locus-data:/var/lib/locus
    # locus-server drains and flushes the store on SIGTERM and exits 0; it
    # needs no init. The grace period covers a flush of a busy store.
    stop_grace_period: 20s
    # HEALTHCHECK comes from the image: `locus health` over gRPC.

  # The harness's load generator (sim-harness `locus-sim load`), only with
  # `--profile load`. Bounded in count and time; exits when done.
  load:
    profiles: ["load"]
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: harness
    image: localhost/locus-harness:latest
    depends_on:
      locus:
        condition: service_healthy
    # The load test targets loopback only, so it shares the service's network
    # namespace and reaches it on 127.0.0.1.
    network_mode: "service:locus"
    command:
      - load
      - --server
      - http://127.0.0.1:50051
      - --cells
      - "${LOAD_CELLS:-8}"
      - --seconds
      - "${LOAD_SECONDS:-60}"
    restart: "no"

volumes:
  locus-data:
