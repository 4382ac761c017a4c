#!/usr/bin/env bash
# Container smoke test: build the image, run it on a named volume, check health
# from the host over gRPC, record an event, scrape its Prometheus metrics,
# replace the container on the same volume, list the event back, back it up
# from inside the container, restore the backup into a fresh container on a new
# volume, and stop each cleanly (exit 0 on SIGTERM, no SIGKILL).
#
# Runs as root with podman (Debian's 4.3; no Docker engine here). Installs what
# it needs, makes the base images when missing (docker/bootstrap-images.sh), and
# is rerunnable. Takes well under 5 minutes once the images and build caches
# exist. Environment: IMAGE (tag to build), SKIP_BUILD=1 (use IMAGE as it is),
# LOCUS_CLI (host CLI to use instead of building target/debug/locus).
set -euo pipefail
cd "$(dirname "$0")/.."
t0=$(date +%s)
step() { echo "== $* ($(($(date +%s) - t0)) s)"; }
die() { echo "smoke: FAIL: $*" >&2; exit 1; }

IMAGE=${IMAGE:-localhost/locus:latest}
RUN_ID=smoke-$$
VOLUME=locus-$RUN_ID-data
VOLUME2=locus-$RUN_ID-restored
WORK=$(mktemp -d)
CONTAINER=
STOP_TIMEOUT=10

cleanup() {
  local rc=$?
  if ((rc != 0)) && [[ -n $CONTAINER ]] && podman container exists "$CONTAINER" 2>/dev/null; then
    echo "-- logs of $CONTAINER:" >&2
    podman logs --tail 40 "$CONTAINER" >&2 || true
  fi
  podman ps -a --filter "label=locus.smoke=$RUN_ID" -q 2>/dev/null | xargs -r podman rm -f -t 0 >/dev/null 2>&1 || true
  podman volume rm -f "$VOLUME" "$VOLUME2" >/dev/null 2>&1 || true
  rm -rf "$WORK"
  exit $rc
}
trap cleanup EXIT

# --- podman, configured for this kind of machine --------------------------
step "packages"
pkgs=(podman runc catatonit netavark aardvark-dns iptables debootstrap)
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f '${Status}' "$p" 2>/dev/null | grep -q 'ok installed' || missing+=("$p")
done
if ((${#missing[@]})); then
  ((EUID == 0)) || die "needs root to install ${missing[*]}"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${pkgs[@]}" >/dev/null
fi
podman --version

# crun fails here ("cgroups in hybrid mode not supported"): use runc. Without
# CAP_SYS_RESOURCE podman's default ulimits fail ("Operation not permitted"):
# use the current hard limits. nproc is capped at kernel.pid_max, the limit
# podman's conmon runs with (seen here: 32768; a higher nproc fails too).
nofile=$(ulimit -Hn)
nproc=$(ulimit -Hu)
pid_max=$(cat /proc/sys/kernel/pid_max)
[[ $nofile == unlimited ]] && nofile=1048576
[[ $nproc == unlimited || $nproc -gt $pid_max ]] && nproc=$pid_max
conf=/etc/containers/containers.conf
want=$(cat <<CONF
# Written by locus docker/smoke.sh for this kind of machine.
[containers]
default_ulimits = ["nofile=$nofile:$nofile", "nproc=$nproc:$nproc"]

[engine]
runtime = "runc"

[network]
network_backend = "netavark"
CONF
)
if [[ ! -f $conf ]] || [[ $(cat "$conf") != "$want" ]]; then
  [[ -f $conf ]] && ! grep -q 'locus docker/smoke.sh' "$conf" && cp "$conf" "$conf.before-locus"
  mkdir -p /etc/containers
  printf '%s\n' "$want" >"$conf"
  echo "wrote $conf"
fi
podman info --format 'podman: runtime {{.Host.OCIRuntime.Name}}, network {{.Host.NetworkBackend}}'

# --- base images, image, host CLI ------------------------------------------
step "base images"
docker/bootstrap-images.sh

if [[ ${SKIP_BUILD:-0} != 1 ]]; then
  step "build $IMAGE"
  b0=$(date +%s)
  # (podman 4.3 warns about Debian's unused CNI config on every call: dropped)
  podman build --format docker -f docker/Dockerfile -t "$IMAGE" . 2>&1 |
    { grep -vE 'Error validating CNI config|^(Getting image source|Copying (blob|config)|Writing manifest|Storing signatures)' || true; } ||
    die "podman build failed"
  echo "build: $(($(date +%s) - b0)) s"
fi
podman image exists "$IMAGE" || die "no image $IMAGE"
[[ $(podman image inspect --format '{{.Config.User}}' "$IMAGE") == locus ]] || die "image does not run as user locus"
podman image inspect --format '{{json .Config.Healthcheck}}' "$IMAGE" | grep -q health || die "image has no HEALTHCHECK (built without --format docker?)"

step "host CLI"
if [[ -z ${LOCUS_CLI:-} ]]; then
  cargo build --locked --quiet -p locus-client --bin locus
  LOCUS_CLI=${CARGO_TARGET_DIR:-target}/debug/locus
fi
[[ -x $LOCUS_CLI ]] || die "no CLI at $LOCUS_CLI"

# --- run, restart on the same volume, stop ---------------------------------
# With no systemd, podman 4.3 logs an error for the healthcheck timer it cannot
# add or remove on every run/stop/rm; the check itself works when run by hand
# (`podman healthcheck run`). Drop only those lines.
quiet() { "$@" 2> >(grep -v 'unable to get systemd connection' >&2); }

start_container() { # start_container NAME [VOLUME]: run, find the ports, wait for SERVING
  CONTAINER=$1
  quiet podman run -d --name "$CONTAINER" --label "locus.smoke=$RUN_ID" \
    -v "${2:-$VOLUME}:/var/lib/locus" -p 127.0.0.1::50051 -p 127.0.0.1::9090 \
    -e LOCUS_METRICS_LISTEN=0.0.0.0:9090 "$IMAGE" >/dev/null
  local hostport
  hostport=$(podman port "$CONTAINER" 50051/tcp | head -1)
  [[ $hostport == 127.0.0.1:* ]] || die "no loopback port published: $hostport"
  URL=http://$hostport
  METRICS=http://$(podman port "$CONTAINER" 9090/tcp | head -1)/metrics
  local i
  for i in $(seq 1 60); do
    if "$LOCUS_CLI" --server "$URL" health >/dev/null 2>&1; then
      echo "$CONTAINER serving at $URL after ~$((i / 2)) s"
      return 0
    fi
    [[ $(podman inspect --format '{{.State.Running}}' "$CONTAINER") == true ]] || die "$CONTAINER exited"
    sleep 0.5
  done
  die "$CONTAINER not SERVING at $URL within 30 s"
}

stop_container() { # stop with SIGTERM; must exit 0 before the timeout
  local s0 s1 code
  s0=$(date +%s%N)
  quiet podman stop -t "$STOP_TIMEOUT" "$CONTAINER" >/dev/null
  s1=$(date +%s%N)
  code=$(podman inspect --format '{{.State.ExitCode}}' "$CONTAINER")
  echo "podman stop $CONTAINER: $(((s1 - s0) / 1000000)) ms, exit code $code"
  [[ $code == 0 ]] || die "$CONTAINER exited with $code on SIGTERM (137 = SIGKILLed after ${STOP_TIMEOUT}s)"
  (((s1 - s0) / 1000000000 < STOP_TIMEOUT)) || die "stop took the whole timeout"
  quiet podman rm "$CONTAINER" >/dev/null
}

podman volume create "$VOLUME" >/dev/null

step "first container"
start_container "locus-$RUN_ID-1"
"$LOCUS_CLI" --server "$URL" health
podman healthcheck run "$CONTAINER" || die "podman healthcheck run failed"
echo "podman healthcheck: $(podman inspect --format '{{.State.Health.Status}}' "$CONTAINER")"
[[ $(podman exec "$CONTAINER" id -un) == locus ]] || die "server does not run as locus"
[[ $(podman exec "$CONTAINER" cat /proc/1/comm) == locus-server ]] || die "PID 1 is not locus-server"
id=$("$LOCUS_CLI" --server "$URL" --json events record --type smoke-part \
  --position 0.25,-0.5,0.125 --orientation 0,0,0,1 --action pick --source "$RUN_ID" |
  sed -n 's/.*"event_id": *\([0-9]*\).*/\1/p')
[[ -n $id ]] || die "recording an event gave no event_id"
echo "recorded event $id"
scrape=$(curl -sf "$METRICS") || die "no metrics at $METRICS"
grep -qx 'locus_events_stored 1' <<<"$scrape" || { echo "$scrape" >&2; die "metrics: events stored is not 1"; }
grep -q '^locus_rpc_requests_total{method="/locus.v1.Context/RecordEvent",code="OK"} 1$' <<<"$scrape" ||
  { echo "$scrape" >&2; die "metrics: the RecordEvent is not counted"; }
echo "metrics at $METRICS: $(grep -c '^locus_' <<<"$scrape") locus_ samples, e.g.:"
grep -E '^locus_(events_stored|store_size_bytes|rpc_requests_total)' <<<"$scrape" | sed 's/^/  /'
stop_container

step "second container, same volume"
start_container "locus-$RUN_ID-2"
listed=$("$LOCUS_CLI" --server "$URL" --json events list --type smoke-part --limit 100000)
echo "$listed" | python3 -c '
import json, sys
rows = json.load(sys.stdin)
sys.exit(0 if any(r["event_id"] == int(sys.argv[1]) and r["source"] == sys.argv[2]
                  and r["position"] == [0.25, -0.5, 0.125] for r in rows) else 1)' "$id" "$RUN_ID" ||
  { echo "$listed" >&2; die "event $id not listed after the restart"; }
echo "event $id listed back after the restart"
step "backup inside the container, restore into a fresh one"
podman exec "$CONTAINER" locus backup --out /var/lib/locus/smoke-backup.bin
podman cp "$CONTAINER:/var/lib/locus/smoke-backup.bin" "$WORK/backup.bin"
stop_container
podman volume create "$VOLUME2" >/dev/null
start_container "locus-$RUN_ID-3" "$VOLUME2"
"$LOCUS_CLI" --server "$URL" restore --in "$WORK/backup.bin"
listed=$("$LOCUS_CLI" --server "$URL" --json events list --type smoke-part --limit 100000)
echo "$listed" | python3 -c '
import json, sys
rows = json.load(sys.stdin)
sys.exit(0 if len(rows) == 1 and rows[0]["source"] == sys.argv[1]
                  and rows[0]["position"] == [0.25, -0.5, 0.125] else 1)' "$RUN_ID" ||
  { echo "$listed" >&2; die "the restored container does not hold the event"; }
echo "the restored container holds the event"
stop_container
CONTAINER=

step "done"
size=$(podman image inspect --format '{{.Size}}' "$IMAGE")
echo "image $IMAGE: $((size / 1000000)) MB ($size bytes)"
echo "smoke test passed in $(($(date +%s) - t0)) s"
