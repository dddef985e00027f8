#!/usr/bin/env bash
# End-to-end test of the web page: build and start the real server on a free port with a temp
# data dir, run e2e.mjs in headless Chromium against it, stop the server. Exit non-zero on failure.
#
# Needs: cargo, node ≥ 18, npm, and Debian's chromium (apt-get install -y chromium chromium-driver).
# Honours CARGO_TARGET_DIR (shared target dirs are fine: see the binary check below) and
# CHROMIUM (default /usr/bin/chromium). Screenshots go to target/browser/.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
target="${CARGO_TARGET_DIR:-$repo/target}"
export CHROMIUM="${CHROMIUM:-/usr/bin/chromium}"
[ -x "$CHROMIUM" ] || { echo "run.sh: no Chromium at $CHROMIUM (apt-get install -y chromium chromium-driver)" >&2; exit 2; }

work="$(mktemp -d)"
server_pid=""
cleanup() {
  if [ -n "$server_pid" ] && kill -0 "$server_pid" 2>/dev/null; then
    kill -TERM "$server_pid" 2>/dev/null || true
    wait "$server_pid" 2>/dev/null || true
  fi
  rm -rf "$work"
}
trap cleanup EXIT

(cd "$here" && npm ci --no-audit --no-fund --loglevel=error)

free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }

# Start the server and check it is this checkout's: GET / must return the page. (With a target
# dir shared between worktrees, another worktree's build can overwrite target/debug/driftcast
# between our build and our start; a copy taken right after the build, checked, and rebuilt
# after a touch when wrong, is ours.)
for attempt in 1 2 3; do
  (cd "$repo" && cargo build --quiet --bin driftcast)
  cp "$target/debug/driftcast" "$work/driftcast"
  port="$(free_port)"
  mkdir -p "$work/data"
  # No --static-dir: the page under test is the one built into the binary.
  DRIFTCAST_ADDR="127.0.0.1:$port" DRIFTCAST_DATA_DIR="$work/data" \
    RUST_LOG=warn "$work/driftcast" serve >"$work/server.log" 2>&1 &
  server_pid=$!
  base="http://127.0.0.1:$port"
  for _ in $(seq 1 100); do
    curl -sf -o /dev/null "$base/healthz" && break
    sleep 0.1
  done
  if curl -sf "$base/" | grep -q 'id="predict-form"'; then
    break
  fi
  echo "run.sh: the server binary does not serve this checkout's page (attempt $attempt); rebuilding" >&2
  kill -TERM "$server_pid" 2>/dev/null || true
  wait "$server_pid" 2>/dev/null || true
  server_pid=""
  touch "$repo/src/main.rs"
  [ "$attempt" = 3 ] && { echo "run.sh: giving up" >&2; cat "$work/server.log" >&2; exit 1; }
done

mkdir -p "$repo/target/browser"
status=0
(cd "$here" && node e2e.mjs "$base" "$repo/target/browser") || status=$?
if [ "$status" != 0 ]; then
  echo "--- server log ---" >&2
  tail -50 "$work/server.log" >&2
fi
exit "$status"
