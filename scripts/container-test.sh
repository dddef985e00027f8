#!/usr/bin/env bash
# Build the Dockerfile, unchanged, with no image registry: assemble the base images locally
# and tag them with the names the Dockerfile's FROM lines default to, then run the image and
# check it (healthz, a prediction, then behind nginx with deploy/nginx.conf: a job's WebSocket and a
# vehicle stream; SIGTERM shutdown within the deadline). Needs nginx (PATH or /usr/sbin).
#
#   debian:bookworm-slim  <- debootstrap (minbase) from the Debian mirror apt uses here
#   rust:1.95-bookworm    <- the same plus gcc/libc6-dev, with this machine's Rust toolchain
#   crates                <- `cargo vendor` into a temporary build context (offline build)
#
# Needs root, buildah, podman, debootstrap (installed from Debian if missing). Base rootfs
# tarballs are cached in $CACHE (default /var/tmp/driftcast-container) between runs.
# Usage: scripts/container-test.sh [--build-only]
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$PWD
BUILD_ONLY=0
[[ "${1:-}" == "--build-only" ]] && BUILD_ONLY=1

CACHE=${CACHE:-/var/tmp/driftcast-container}
PORT=${PORT:-18080}
GW_PORT=${GW_PORT:-$((PORT + 1))}
IMAGE=localhost/driftcast:test
NAME=driftcast-ct-$$
MIRROR=${DEBIAN_MIRROR:-$(grep -rhoE '^(deb|URIs:) +https?://[^ ]+/debian/?( |$)' /etc/apt/sources.list /etc/apt/sources.list.d/ 2>/dev/null \
    | grep -oE 'https?://[^ ]+' | head -n1 || true)}
MIRROR=${MIRROR:-http://deb.debian.org/debian}
RUST_TAG=docker.io/library/rust:1.95-bookworm
RUNTIME_TAG=docker.io/library/debian:bookworm-slim
T0=$(date +%s)
step() { echo "== [$(($(date +%s) - T0)) s] $*"; }

CTX=$(mktemp -d /var/tmp/driftcast-ctx.XXXXXX)
cleanup() {
    podman rm -f "$NAME" >/dev/null 2>&1 || true
    rm -rf "$CTX"
}
trap cleanup EXIT

need() {
    local missing=()
    for tool in buildah podman debootstrap runc; do command -v "$tool" >/dev/null || missing+=("$tool"); done
    if ((${#missing[@]})); then
        step "installing ${missing[*]}"
        apt-get update -q >/dev/null
        DEBIAN_FRONTEND=noninteractive apt-get install -y -q -o DPkg::Lock::Timeout=600 buildah podman debootstrap runc >/dev/null
    fi
}
need
mkdir -p "$CACHE"

# ---- base images -----------------------------------------------------------------------
if ! podman image exists "$RUNTIME_TAG"; then
    if [[ ! -f "$CACHE/runtime.tar" ]]; then
        step "debootstrap runtime rootfs from $MIRROR"
        rm -rf "$CACHE/runtime"
        debootstrap --variant=minbase bookworm "$CACHE/runtime" "$MIRROR" >"$CACHE/debootstrap-runtime.log" 2>&1
        chroot "$CACHE/runtime" apt-get clean
        rm -rf "$CACHE/runtime"/var/lib/apt/lists/* "$CACHE/runtime"/usr/share/{doc,man,locale}/*
        tar -C "$CACHE/runtime" -cf "$CACHE/runtime.tar.partial" . && mv "$CACHE/runtime.tar.partial" "$CACHE/runtime.tar"
        rm -rf "$CACHE/runtime"
    fi
    step "import $RUNTIME_TAG"
    podman import --change 'CMD ["bash"]' "$CACHE/runtime.tar" "$RUNTIME_TAG" >/dev/null
fi

if ! podman image exists "$RUST_TAG"; then
    if [[ ! -f "$CACHE/build.tar" ]]; then
        step "debootstrap build rootfs (gcc, libc6-dev) from $MIRROR"
        rm -rf "$CACHE/build"
        debootstrap --variant=minbase --include=gcc,libc6-dev,ca-certificates,pkg-config bookworm "$CACHE/build" "$MIRROR" \
            >"$CACHE/debootstrap-build.log" 2>&1
        chroot "$CACHE/build" apt-get clean
        rm -rf "$CACHE/build"/var/lib/apt/lists/*
        TOOLCHAIN=$(rustc --print sysroot)
        step "copy the Rust toolchain $(rustc --version) from $TOOLCHAIN"
        mkdir -p "$CACHE/build/usr/local/rust" "$CACHE/build/usr/local/cargo"
        tar -C "$TOOLCHAIN" --exclude=./share/doc --exclude=./lib/rustlib/src --exclude=./lib/rustlib/rustc-src -cf - . \
            | tar -C "$CACHE/build/usr/local/rust" -xf -
        tar -C "$CACHE/build" -cf "$CACHE/build.tar.partial" . && mv "$CACHE/build.tar.partial" "$CACHE/build.tar"
        rm -rf "$CACHE/build"
    fi
    step "import $RUST_TAG"
    podman import \
        --change 'ENV PATH=/usr/local/rust/bin:/usr/local/cargo/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        --change 'ENV CARGO_HOME=/usr/local/cargo' \
        "$CACHE/build.tar" "$RUST_TAG" >/dev/null
fi

# ---- build context with vendored crates --------------------------------------------------
step "build context (git tracked + untracked files, vendored crates)"
git ls-files -co --exclude-standard -z | tar --null -T - -cf - | tar -C "$CTX" -xf -
mkdir -p "$CTX/.cargo"
(cd "$CTX" && cargo vendor --locked --versioned-dirs vendor >.cargo/config.toml 2>"$CTX/vendor.log") \
    || { cat "$CTX/vendor.log"; exit 1; }
du -sh "$CTX/vendor" | sed 's/^/   vendor: /'

step "hadolint"
if command -v hadolint >/dev/null; then hadolint Dockerfile; else echo "   (hadolint not installed; scripts/ci-container.sh installs it)"; fi

step "buildah build (Dockerfile unchanged, --pull=never)"
B0=$(date +%s)
buildah build --isolation chroot --pull=never --format docker --layers -t "$IMAGE" -f "$REPO/Dockerfile" "$CTX" \
    >"$CACHE/build.log" 2>&1 || { tail -n 60 "$CACHE/build.log"; exit 1; }
echo "   image built in $(($(date +%s) - B0)) s; $(podman image inspect "$IMAGE" --format '{{.Size}}' | numfmt --to=iec) bytes"
# The build stage's intermediate images (1.5 GB each) are of no use once the image exists:
# the cargo caches live in buildah's cache mounts, not in layers.
podman image prune -f >/dev/null
((BUILD_ONLY)) && { step "done (build only)"; exit 0; }

# ---- run and check ----------------------------------------------------------------------
step "run $IMAGE on 127.0.0.1:$PORT (host network)"
# runc, not crun: crun refuses this machine's hybrid cgroups. Podman's default rlimits (nofile
# 1048576) are above what this sandbox may set, so ask for what the host has. The periodic
# healthcheck timer needs systemd; `podman healthcheck run` below runs it by hand.
podman --runtime runc run -d --name "$NAME" --network host \
    --ulimit "nofile=$(ulimit -Hn):$(ulimit -Hn)" --ulimit nproc=4096:4096 --health-interval=disable -e DRIFTCAST_ADDR=127.0.0.1:$PORT -e DRIFTCAST_SHUTDOWN_DEADLINE_S=10 \
    "$IMAGE" >/dev/null
for _ in $(seq 1 100); do
    curl -fsS "http://127.0.0.1:$PORT/healthz" >/dev/null 2>&1 && break
    sleep 0.1
done
curl -fsS "http://127.0.0.1:$PORT/healthz" && echo
test "$(podman exec "$NAME" id -u)" = 10001 && echo "   runs as uid 10001"
podman exec "$NAME" /app/driftcast healthcheck && echo "   healthcheck subcommand: ok"
podman healthcheck run "$NAME" && echo "   podman healthcheck run: healthy"
curl -fsS "http://127.0.0.1:$PORT/readyz" && echo
# The image has no static/ folder: the page comes from the binary.
podman exec "$NAME" test ! -e /app/static && curl -fsS "http://127.0.0.1:$PORT/" | grep -q '<title>driftcast' \
    && echo "   web page served from the binary"

step "prediction (examples/requests/kitti-2011_09_26_drive_0001.json)"
curl -fsS -o "$CTX/prediction.json" -w '   HTTP %{http_code}, %{size_download} bytes in %{time_total} s\n' \
    -H 'content-type: application/json' --data-binary @examples/requests/kitti-2011_09_26_drive_0001.json \
    "http://127.0.0.1:$PORT/v1/predictions"
python3 -c 'import json,sys; p=json.load(open(sys.argv[1])); print("   steps reported:", len(p["step"]))' "$CTX/prediction.json"

step "behind nginx (deploy/nginx.conf, every upstream the container) on 127.0.0.1:$GW_PORT"
NGINX=$(command -v nginx || echo /usr/sbin/nginx)
mkdir -p "$CTX/gw"
sed -e "s/127.0.0.1:8080/127.0.0.1:$GW_PORT/" -e "s/127.0.0.1:808[123]/127.0.0.1:$PORT/" \
    deploy/nginx.conf >"$CTX/gw/nginx.conf"
"$NGINX" -p "$CTX/gw" -e "$CTX/gw/error.log" -c "$CTX/gw/nginx.conf" -g 'daemon off;' >"$CTX/gw/out.log" 2>&1 &
GW_PID=$!
trap 'kill "$GW_PID" 2>/dev/null || true; cleanup' EXIT
for _ in $(seq 1 100); do
    curl -fsS "http://127.0.0.1:$GW_PORT/readyz" >/dev/null 2>&1 && break
    sleep 0.1
done
curl -fsS "http://127.0.0.1:$GW_PORT/readyz" && echo "   (through the gateway)"

step "job + its events WebSocket, and a vehicle stream, through the gateway"
PY=${PYTHON:-$CACHE/venv/bin/python}
if [[ ! -x "$PY" ]]; then python3 -m venv "$CACHE/venv" && "$CACHE/venv/bin/pip" install -q websockets; fi
"$PY" - "$GW_PORT" <<'PYEOF'
import asyncio, json, sys, urllib.request
port = sys.argv[1]
body = json.dumps({"trajectory": {"v": [1.0] * 200, "theta": [0.01] * 200}, "runs": 200000, "seed": 7}).encode()
req = urllib.request.Request(f"http://127.0.0.1:{port}/v1/jobs", body, {"content-type": "application/json"})
job = json.load(urllib.request.urlopen(req))
import websockets
async def main():
    kinds = []
    async with websockets.connect(f"ws://127.0.0.1:{port}{job['links']['events']}") as ws:
        async for text in ws:
            kinds.append(json.loads(text)["type"])
    print("   events:", kinds)
    assert kinds[-1] == "succeeded", kinds
    async with websockets.connect(f"ws://127.0.0.1:{port}/v1/stream?vehicle_id=van-1") as ws:
        await ws.send(json.dumps({"type": "start", "vehicle_id": "van-1", "report_every": 1000}))
        started = json.loads(await ws.recv())
        assert started["type"] == "started", started
        await ws.send(json.dumps({"type": "steps", "first_seq": 1, "v": [1.0] * 50, "theta": [0.01] * 50}))
        moments = json.loads(await ws.recv())
        assert moments["type"] == "moments" and moments["seq"] == 50, moments
        print("   stream: started, 50 steps, moments at seq 50: var_x", moments["models"]["exact"]["var_x"])
asyncio.run(asyncio.wait_for(main(), 60))
PYEOF
curl -fsS "http://127.0.0.1:$PORT/metrics" | grep -E '^driftcast_(build_info|jobs_finished_total|steps_ingested_total)' | sed 's/^/   /'

step "SIGTERM (deadline 10 s)"
S0=$(date +%s.%N)
podman kill --signal TERM "$NAME" >/dev/null
CODE=$(podman wait "$NAME")
S1=$(date +%s.%N)
echo "   exit code $CODE after $(python3 -c "print(round($S1 - $S0, 2))") s"
podman logs "$NAME" 2>&1 | tail -n 3 | sed 's/^/   log: /'
test "$CODE" = 0
python3 -c "import sys; sys.exit(0 if $S1 - $S0 < 10 else 1)"

step "all container checks passed in $(($(date +%s) - T0)) s"
