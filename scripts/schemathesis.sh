#!/usr/bin/env bash
# Property-based API tests: schemathesis against the real release server, driven by the
# OpenAPI document the server serves (/openapi.json, the same as openapi/openapi.json).
#
# Creates or reuses a venv (${VENV:-.venv-schemathesis}) with a pinned schemathesis, builds the
# release binary, starts it on a free loopback port with a temporary data folder, runs every
# phase (examples, coverage, fuzzing, stateful: POST /v1/jobs -> GET/DELETE /v1/jobs/{id},
# POST /v1/jobs/{id}/cancel and the events socket via the 202 response's OpenAPI links) with
# every check (`--checks all`: also negative data rejected, schema-valid data accepted, response
# headers, missing required headers, unsupported methods, Allow headers, use after free, resource
# availability), stops the server and exits non-zero on any failure. Prints the number of
# generated test cases. The per-operation exceptions, each a rule OpenAPI cannot state, are in
# scripts/schemathesis.toml with the reason for each.
#
# The server runs with small job limits so that the jobs schemathesis submits stay short and the
# queue bounded (a full queue answers the documented 429):
#   DRIFTCAST_MAX_RUNS=20000 DRIFTCAST_MAX_SAMPLE_STEPS=20000000 DRIFTCAST_JOB_QUEUE=4
# The WebSocket endpoints stay included: a plain GET on them must get the documented 426 problem.
#
# Knobs: VENV, ST_MAX_EXAMPLES (per operation and phase, default 100), ST_SEED (default 1),
# ST_WORKERS (default 1, see below), CARGO_TARGET_DIR.
set -euo pipefail

cd "$(dirname "$0")/.."
ST_VERSION=4.32.5
VENV=${VENV:-.venv-schemathesis}
MAX_EXAMPLES=${ST_MAX_EXAMPLES:-100}
SEED=${ST_SEED:-1}
# One worker: schemathesis runs its workers as threads, and CPython 3.11 before 3.11.8 keeps the
# AST builder's recursion depth in interpreter-wide state (python/cpython#106905), so two threads
# compiling lambda sources at once (hypothesis describes strategies that way) can crash the run
# with "SystemError: AST constructor recursion depth mismatch", as a CI run on 3.11.7 did.
WORKERS=${ST_WORKERS:-1}
TARGET=${CARGO_TARGET_DIR:-target}

if ! "$VENV/bin/schemathesis" --version 2>/dev/null | grep -qF "$ST_VERSION"; then
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install --quiet --disable-pip-version-check "schemathesis==$ST_VERSION"
fi

cargo build --release --locked --bin driftcast
WORK=$(mktemp -d)
# A private copy: another build may replace the binary in a shared target folder meanwhile.
cp "$TARGET/release/driftcast" "$WORK/driftcast"
mkdir "$WORK/data"
PORT=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
BASE="http://127.0.0.1:$PORT"

DRIFTCAST_ADDR="127.0.0.1:$PORT" \
DRIFTCAST_DATA_DIR="$WORK/data" \
DRIFTCAST_MAX_RUNS=20000 \
DRIFTCAST_MAX_SAMPLE_STEPS=20000000 \
DRIFTCAST_JOB_QUEUE=4 \
DRIFTCAST_LOG_FORMAT=json \
RUST_LOG=warn \
    "$WORK/driftcast" serve >"$WORK/server.log" 2>&1 &
SERVER=$!
stop_server() {
    if kill -0 "$SERVER" 2>/dev/null; then
        kill -TERM "$SERVER" 2>/dev/null || true
        wait "$SERVER" 2>/dev/null || true
    fi
}
cleanup() {
    stop_server
    rm -rf "$WORK"
}
trap cleanup EXIT

for _ in $(seq 1 100); do
    curl -fsS "$BASE/healthz" >/dev/null 2>&1 && break
    sleep 0.1
done
curl -fsS "$BASE/healthz" >/dev/null

REPORT="$WORK/report"
set +e
"$VENV/bin/schemathesis" --config-file scripts/schemathesis.toml run "$BASE/openapi.json" \
    --checks all \
    --phases examples,coverage,fuzzing,stateful \
    --max-examples "$MAX_EXAMPLES" \
    --seed "$SEED" \
    --workers "$WORKERS" \
    --request-timeout 30 \
    --suppress-health-check too_slow,filter_too_much \
    --report ndjson --report-dir "$REPORT" \
    --no-color 2>&1 | tee "$WORK/schemathesis.log"
STATUS=${PIPESTATUS[0]}
set -e
stop_server

CASES=$(grep -Eo '[0-9]+ generated' "$WORK/schemathesis.log" | tail -1 | grep -Eo '[0-9]+' || echo "?")
echo "schemathesis: $CASES test cases generated; exit status $STATUS"
if grep -q '"level":"ERROR"' "$WORK/server.log"; then
    echo "server logged errors:"
    grep '"level":"ERROR"' "$WORK/server.log" | head -20
    STATUS=${STATUS:-1}
    [ "$STATUS" -eq 0 ] && STATUS=1
fi
exit "$STATUS"
