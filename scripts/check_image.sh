#!/usr/bin/env bash
# Build the server image with podman and check that it serves: /readyz, a plan over HTTP and
# over gRPC, and gRPC health, against a tiny untrained checkpoint mounted at /models.
#
#   scripts/check_image.sh                                   # base image made here with debootstrap
#   BASE_IMAGE=docker.io/library/python:3.11-slim scripts/check_image.sh   # a registry's base instead
#
# It runs as root where podman builds (`--isolation chroot`, vfs storage) but cannot start a
# container (no cgroups): the image is built with `podman build`, a container is created but
# never started, its filesystem is mounted (`podman mount`) and the image's own entry point
# and user are run under `chroot` there, in a private mount namespace.
#
# The build uses the package indexes this machine's pip is configured with (environment and
# `pip config`): their values go in as build arguments, and local (file://) ones are mounted
# into the build read-only. The base image, when none is given, is Debian (the host's release
# and apt mirror) with python3 and python3-venv, made by debootstrap and imported once.
#
# Environment: IMAGE (tag to build, default localhost/wmvae-server:check), BASE_IMAGE,
# TORCH_INDEX (torch's index; default: the Dockerfile's, or pip's own settings when pip has an
# index or wheel folder configured), DEBIAN_MIRROR and DEBIAN_SUITE (for debootstrap),
# PYTHON (the interpreter, with this repository's client importable, that runs the checks;
# default .venv/bin/python), KEEP=1 (keep the container and the temporary files).
set -euo pipefail
cd "$(dirname "$0")/.."

IMAGE=${IMAGE:-localhost/wmvae-server:check}
PYTHON=${PYTHON:-.venv/bin/python}
PODMAN=(podman --storage-driver vfs)
WORK=$(mktemp -d)
CONTAINER=""
SERVER_PID=""

log() { printf '[check_image] %s\n' "$*" >&2; }
die() { log "error: $*"; exit 1; }

cleanup() {
    if [[ -n "$SERVER_PID" ]]; then kill "$SERVER_PID" 2>/dev/null || true; wait "$SERVER_PID" 2>/dev/null || true; fi
    if [[ "${KEEP:-0}" != 1 ]]; then
        if [[ -n "$CONTAINER" ]]; then
            "${PODMAN[@]}" umount "$CONTAINER" >/dev/null 2>&1 || true
            "${PODMAN[@]}" rm -f "$CONTAINER" >/dev/null 2>&1 || true
        fi
        rm -rf "$WORK"
    else
        log "kept: container ${CONTAINER:-none}, files $WORK"
    fi
}
trap cleanup EXIT

[[ $EUID -eq 0 ]] || die "run as root (podman mount and chroot need it)"
command -v podman >/dev/null || die "podman is not installed (Debian: apt-get install podman)"
[[ -x "$PYTHON" ]] || die "PYTHON=$PYTHON is not an interpreter; set up the project first (see README.md) or set PYTHON"

# ---------------------------------------------------------------- the base image
if [[ -z "${BASE_IMAGE:-}" ]]; then
    SUITE=${DEBIAN_SUITE:-$(. /etc/os-release && echo "${VERSION_CODENAME:-}")}
    [[ -n "$SUITE" ]] || die "cannot tell the Debian release; set DEBIAN_SUITE"
    BASE_IMAGE="localhost/wmvae-base:$SUITE"
    if ! "${PODMAN[@]}" image exists "$BASE_IMAGE"; then
        command -v debootstrap >/dev/null || die "debootstrap is not installed (apt-get install debootstrap), or set BASE_IMAGE"
        MIRROR=${DEBIAN_MIRROR:-}
        if [[ -z "$MIRROR" ]]; then  # the host's own apt mirror: the first URI of the main Debian source
            MIRROR=$(sed -n 's/^URIs:[[:space:]]*//p' /etc/apt/sources.list.d/debian.sources 2>/dev/null | head -n1 || true)
            [[ -n "$MIRROR" ]] || MIRROR=$(awk '$1 == "deb" && $0 !~ /security/ {print $2; exit}' /etc/apt/sources.list 2>/dev/null || true)
        fi
        [[ -n "$MIRROR" ]] || die "no Debian mirror found in apt's sources; set DEBIAN_MIRROR"
        log "making $BASE_IMAGE with debootstrap ($SUITE)"
        debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates "$SUITE" "$WORK/rootfs" "$MIRROR" \
            >"$WORK/debootstrap.log" 2>&1 || { tail -n 20 "$WORK/debootstrap.log" >&2; die "debootstrap failed"; }
        rm -rf "$WORK/rootfs/var/cache/apt/archives/"*.deb "$WORK/rootfs/var/lib/apt/lists/"*
        tar -C "$WORK/rootfs" -c . | "${PODMAN[@]}" import -q - "$BASE_IMAGE" >/dev/null
        rm -rf "$WORK/rootfs"
    fi
fi
log "base image: $BASE_IMAGE"

# ---------------------------------------------------------------- pip's settings for the build
BUILD_ARGS=(--build-arg "BASE_IMAGE=$BASE_IMAGE")
VOLUMES=()
pip_setting() {  # $1: pip's option name (index-url ...); prints the environment's or pip config's value
    local env_name="PIP_$(echo "$1" | tr 'a-z-' 'A-Z_')"
    if [[ -n "${!env_name:-}" ]]; then echo "${!env_name}"; return; fi
    "$PYTHON" -m pip config list 2>/dev/null | sed -n "s/^global\.$1='\(.*\)'$/\1/p" | head -n1
}
mount_local() {  # bind local paths (file:// URLs or plain paths) of a pip setting into the build
    local item path
    for item in $1; do
        path=${item#file://}
        path=${path%/}
        # A local index's pages link to files beside it (../../files/...): mount its parent.
        if [[ "$path" == */simple ]]; then path=$(dirname "$path"); fi
        if [[ "$path" == /* && -e "$path" ]]; then VOLUMES+=(--volume "$path:$path:ro"); fi
    done
}
PIP_CONFIGURED=0
for name in index-url extra-index-url find-links cert constraint; do
    value=$(pip_setting "$name")
    [[ -n "$value" ]] || continue
    arg="PIP_$(echo "$name" | tr 'a-z-' 'A-Z_')"
    BUILD_ARGS+=(--build-arg "$arg=$value")
    mount_local "$value"
    [[ "$name" == cert || "$name" == constraint ]] || PIP_CONFIGURED=1
done
if [[ -n "${TORCH_INDEX+set}" ]]; then
    BUILD_ARGS+=(--build-arg "TORCH_INDEX=$TORCH_INDEX")
elif [[ $PIP_CONFIGURED == 1 ]]; then
    BUILD_ARGS+=(--build-arg "TORCH_INDEX=")  # torch from pip's configured indexes, like everything else
fi

# ---------------------------------------------------------------- build
log "building $IMAGE"
OLD_ID=$("${PODMAN[@]}" image inspect --format '{{.Id}}' "$IMAGE" 2>/dev/null || true)
BUILD_START=$(date +%s)
"${PODMAN[@]}" build --isolation chroot --format docker "${VOLUMES[@]}" "${BUILD_ARGS[@]}" -t "$IMAGE" -f Dockerfile . >"$WORK/build.log" 2>&1 \
    || { tail -n 30 "$WORK/build.log" >&2; die "podman build failed (log above)"; }
BUILD_S=$(( $(date +%s) - BUILD_START ))
SIZE_BYTES=$("${PODMAN[@]}" image inspect --format '{{.Size}}' "$IMAGE")
if [[ -n "$OLD_ID" && "$OLD_ID" != "$("${PODMAN[@]}" image inspect --format '{{.Id}}' "$IMAGE")" ]]; then
    "${PODMAN[@]}" rmi "$OLD_ID" >/dev/null 2>&1 || true  # the previous build of this tag, now untagged (vfs keeps full copies)
fi
log "built in ${BUILD_S} s; image size $(( SIZE_BYTES / 1000000 )) MB"

# ---------------------------------------------------------------- a tiny checkpoint to serve
CKPT="$WORK/models/test"
"$PYTHON" - "$CKPT" <<'EOF'
import sys
from wmvae.checkpoint import save_checkpoint
from wmvae.config import tiny_config
from wmvae.world_model import WorldModel
save_checkpoint(WorldModel.build(tiny_config(scene="test")).eval(), sys.argv[1])
EOF
chmod -R a+rX "$WORK"

# ---------------------------------------------------------------- start the entry point under chroot
CONTAINER=$("${PODMAN[@]}" create "$IMAGE")
ROOT=$("${PODMAN[@]}" mount "$CONTAINER")
read -r HTTP_PORT GRPC_PORT < <("$PYTHON" -c '
import socket
socks = [socket.socket() for _ in range(2)]
for s in socks: s.bind(("127.0.0.1", 0))
print(*(s.getsockname()[1] for s in socks))')
# The image's own entry point, environment and user; the flags appended last win, so the
# server binds loopback ports here instead of the container's 0.0.0.0:8000/50051.
mapfile -t ENTRY < <("${PODMAN[@]}" image inspect --format '{{range .Config.Entrypoint}}{{println .}}{{end}}' "$IMAGE" | sed '/^$/d')
mapfile -t ENVS < <("${PODMAN[@]}" image inspect --format '{{range .Config.Env}}{{println .}}{{end}}' "$IMAGE" | sed '/^$/d')
USER_NAME=$("${PODMAN[@]}" image inspect --format '{{.Config.User}}' "$IMAGE")
WORKDIR=$("${PODMAN[@]}" image inspect --format '{{.Config.WorkingDir}}' "$IMAGE")
UID_GID=$(awk -F: -v u="${USER_NAME:-root}" '$1 == u {print $3 ":" $4}' "$ROOT/etc/passwd")
[[ -n "$UID_GID" ]] || die "user ${USER_NAME:-root} of the image not in its /etc/passwd"
[[ ${#ENTRY[@]} -gt 0 ]] || die "the image has no entry point"
log "entry point: ${ENTRY[*]} (user ${USER_NAME:-root} = $UID_GID)"

START=$(date +%s.%N)
unshare --mount --propagation private -- bash -c '
    set -e
    root=$1 models=$2 uidgid=$3 workdir=$4; shift 4
    mount -t proc proc "$root/proc"
    mount --rbind /dev "$root/dev"
    mkdir -p "$root/models" && mount --bind -o ro "$models" "$root/models"
    exec chroot --userspec="$uidgid" "$root" /usr/bin/env -i HOME=/tmp "$@"
' _ "$ROOT" "$WORK/models" "$UID_GID" "${WORKDIR:-/}" \
    "${ENVS[@]}" sh -c 'cd "$0" && exec "$@"' "${WORKDIR:-/}" \
    "${ENTRY[@]}" --host 127.0.0.1 --http-port "$HTTP_PORT" --grpc-port "$GRPC_PORT" >"$WORK/serve.log" 2>&1 &
SERVER_PID=$!

# ---------------------------------------------------------------- the checks
PYTHONPATH=. "$PYTHON" - "$HTTP_PORT" "$GRPC_PORT" "$START" "$SERVER_PID" <<'EOF' || { tail -n 30 "$WORK/serve.log" >&2; die "the served image failed its checks (server log above)"; }
import os, sys, time, urllib.request

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

import client

http_port, grpc_port, start, pid = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
deadline = time.time() + 300
while True:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/readyz", timeout=2) as r:
            if r.status == 200:
                break
    except OSError:
        pass
    if time.time() > deadline:
        sys.exit("/readyz did not answer 200 within 300 s")
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        sys.exit("the server exited before it was ready")
    time.sleep(0.2)
print(f"ready: /readyz 200 after {time.time() - start:.1f} s")

rng = np.random.default_rng(0)
image, goal = (rng.integers(0, 256, size=(56, 56, 3), dtype=np.uint8) for _ in range(2))
for url in (f"http://127.0.0.1:{http_port}", f"grpc://127.0.0.1:{grpc_port}"):
    with client.connect(url) as planner:
        plan = planner.plan(image, goal, model="test", horizon=2, samples=8, topk=2, iterations=2, seed=0)
        actions = np.asarray(plan.actions)
        assert actions.shape == (2, 4) and np.all(np.isfinite(actions)), actions
        print(f"plan over {url.split(':')[0]}: actions {actions.shape}, total cost {plan.total_cost:.4g}")
with grpc.insecure_channel(f"127.0.0.1:{grpc_port}") as channel:
    status = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""), timeout=5).status
    assert status == health_pb2.HealthCheckResponse.SERVING, status
    print("gRPC health: SERVING")
EOF
log "image $IMAGE: $(( SIZE_BYTES / 1000000 )) MB, built in ${BUILD_S} s; all checks passed"
