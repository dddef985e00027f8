#!/usr/bin/env bash
# The cluster test (issue 13): a throw-away PostgreSQL cluster, three replicas of the release
# binary sharing it, and nginx in front with deploy/nginx.conf, all on 127.0.0.1. Then:
#   1. a Monte Carlo job through the gateway while replicas are killed with SIGKILL one after
#      another (one always left): it completes with the bits of a single-node run (SQLite) of
#      the same seed, and the time from each kill to the dead replica's chunk being re-claimed is measured;
#   2. a job submitted on one replica is watched (WebSocket) on a second and cancelled on a third;
#   3. 200 vehicles stream through the gateway while a replica is killed: every one resumes on
#      another with no lost or doubled step (checked bit for bit by the load generator).
# Needs initdb/postgres/psql (PATH or /usr/lib/postgresql/*/bin), nginx (PATH or /usr/sbin),
# curl and python3. As root, PostgreSQL runs as the `postgres` user (initdb refuses root).
# DRIFTCAST_BIN picks another binary than target/release/driftcast (which it builds).
set -euo pipefail
cd "$(dirname "$0")/.."
TARGET=${CARGO_TARGET_DIR:-target}
LEASE_MS=${CLUSTER_LEASE_MS:-2000}

if [ -z "${DRIFTCAST_BIN:-}" ]; then
    cargo build --release --locked --bin driftcast
    DRIFTCAST_BIN="$TARGET/release/driftcast"
fi

find_bin() {
    local name=$1 d
    if command -v "$name" >/dev/null 2>&1; then command -v "$name"; return; fi
    for d in /usr/sbin $(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -rV); do
        if [ -x "$d/$name" ]; then echo "$d/$name"; return; fi
    done
    echo "cluster-test: $name not found" >&2
    return 1
}
INITDB=$(find_bin initdb)
POSTGRES=$(find_bin postgres)
PSQL=$(find_bin psql)
NGINX=$(find_bin nginx)

WORK=$(mktemp -d /tmp/driftcast-cluster.XXXXXX)
chmod 755 "$WORK"
# A private copy: another build may replace the binary in a shared target folder meanwhile.
cp "$DRIFTCAST_BIN" "$WORK/driftcast"
PIDS=()
cleanup() {
    local p
    for p in "${PIDS[@]}"; do kill -9 "$p" 2>/dev/null || true; done
    for p in "${PIDS[@]}"; do wait "$p" 2>/dev/null || true; done
    if [ -f "$WORK/pg/data/postmaster.pid" ]; then
        kill -INT "$(head -1 "$WORK/pg/data/postmaster.pid")" 2>/dev/null || true
        sleep 0.5
    fi
    if [ "${KEEP_WORK:-0}" = 1 ]; then echo "cluster-test: kept $WORK"; else rm -rf "$WORK"; fi
}
trap cleanup EXIT
fail() {
    echo "cluster-test: FAILED: $*" >&2
    for f in "$WORK"/*.log "$WORK"/pg/log "$WORK"/gw/error.log; do
        [ -f "$f" ] && { echo "--- $f"; tail -20 "$f"; } >&2
    done
    exit 1
}
free_port() { python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
now_ms() { date +%s%3N; }

# PostgreSQL, loopback only, trust auth inside the throw-away cluster.
mkdir -p "$WORK/pg"
as_pg=()
if [ "$(id -u)" = 0 ]; then
    pg_user=postgres
    id -u postgres >/dev/null 2>&1 || pg_user=nobody
    chown "$pg_user" "$WORK/pg"
    as_pg=(runuser -u "$pg_user" --)
fi
"${as_pg[@]}" "$INITDB" -U postgres -A trust -E UTF8 --no-sync -D "$WORK/pg/data" >/dev/null
PG_PORT=$(free_port)
"${as_pg[@]}" "$POSTGRES" -D "$WORK/pg/data" -p "$PG_PORT" -k "$WORK/pg" -c listen_addresses=127.0.0.1 \
    -c fsync=off -c max_connections=200 >"$WORK/pg/log" 2>&1 &
PIDS+=($!)
for _ in $(seq 1 100); do
    "$PSQL" -X -q -h 127.0.0.1 -p "$PG_PORT" -U postgres -c 'SELECT 1' >/dev/null 2>&1 && break
    sleep 0.1
done
"$PSQL" -X -q -h 127.0.0.1 -p "$PG_PORT" -U postgres -c 'CREATE DATABASE driftcast' >/dev/null \
    || fail "PostgreSQL did not start"
DB_URL="postgres://postgres@127.0.0.1:$PG_PORT/driftcast"

declare -A REPLICA_PID REPLICA_PORT
start_replica() {
    local i=$1
    mkdir -p "$WORK/r$i"
    DRIFTCAST_ADDR="127.0.0.1:${REPLICA_PORT[$i]}" DRIFTCAST_DATA_DIR="$WORK/r$i" \
    DRIFTCAST_DATABASE_URL="$DB_URL" DRIFTCAST_JOB_LEASE_MS="$LEASE_MS" \
    DRIFTCAST_LOG_FORMAT=json DRIFTCAST_TRUST_FORWARDED_FOR=true RUST_LOG=info \
        "$WORK/driftcast" serve >>"$WORK/r$i.log" 2>&1 &
    REPLICA_PID[$i]=$!
    PIDS+=($!)
}
wait_up() {
    local base=$1
    for _ in $(seq 1 200); do
        curl -fsS "$base/readyz" >/dev/null 2>&1 && return 0
        sleep 0.1
    done
    fail "$base did not come up"
}
for i in 1 2 3; do
    REPLICA_PORT[$i]=$(free_port)
    start_replica "$i"
done
for i in 1 2 3; do wait_up "http://127.0.0.1:${REPLICA_PORT[$i]}"; done

# nginx with the deployment's configuration, the ports written in.
GW_PORT=$(free_port)
mkdir -p "$WORK/gw"
sed -e "s/127.0.0.1:8080/127.0.0.1:$GW_PORT/" \
    -e "s/127.0.0.1:8081/127.0.0.1:${REPLICA_PORT[1]}/" \
    -e "s/127.0.0.1:8082/127.0.0.1:${REPLICA_PORT[2]}/" \
    -e "s/127.0.0.1:8083/127.0.0.1:${REPLICA_PORT[3]}/" deploy/nginx.conf >"$WORK/gw/nginx.conf"
"$NGINX" -p "$WORK/gw" -e "$WORK/gw/error.log" -c "$WORK/gw/nginx.conf" -g 'daemon off;' >"$WORK/gw.log" 2>&1 &
PIDS+=($!)
GW="http://127.0.0.1:$GW_PORT"
wait_up "$GW"
echo "cluster-test: PostgreSQL :$PG_PORT, replicas :${REPLICA_PORT[1]} :${REPLICA_PORT[2]} :${REPLICA_PORT[3]}, nginx :$GW_PORT"

# CLUSTER_SCALE=1: measure instead of test. The same offered load (CLUSTER_VEHICLES, default
# 1500, at 10 Hz) streams through nginx in front of 1, 2 and 3 of the replicas; steps/s, p99 and
# the replicas' CPU per step are printed for each (docs/deploy.md, "Measured: scale").
if [ "${CLUSTER_SCALE:-0}" = 1 ]; then
    FLEET_SIM="${FLEET_SIM_BIN:-$TARGET/release/examples/fleet_sim}"
    [ -x "$FLEET_SIM" ] || cargo build --release --locked --example fleet_sim
    for n in 1 2 3; do
        port=$(free_port)
        mkdir -p "$WORK/gw$n"
        drop=()
        for i in 1 2 3; do [ "$i" -le "$n" ] || drop+=(-e "/127.0.0.1:808$i/d"); done
        sed "${drop[@]}" -e "s/127.0.0.1:8080/127.0.0.1:$port/" \
            -e "s/127.0.0.1:8081/127.0.0.1:${REPLICA_PORT[1]}/" \
            -e "s/127.0.0.1:8082/127.0.0.1:${REPLICA_PORT[2]}/" \
            -e "s/127.0.0.1:8083/127.0.0.1:${REPLICA_PORT[3]}/" deploy/nginx.conf >"$WORK/gw$n/nginx.conf"
        "$NGINX" -p "$WORK/gw$n" -e "$WORK/gw$n/error.log" -c "$WORK/gw$n/nginx.conf" -g 'daemon off;' \
            >"$WORK/gw$n.log" 2>&1 &
        gw_pid=$!
        PIDS+=($gw_pid)
        wait_up "http://127.0.0.1:$port"
        pids=()
        for i in $(seq 1 "$n"); do pids+=(--server-pid "${REPLICA_PID[$i]}"); done
        "$FLEET_SIM" --url "ws://127.0.0.1:$port/v1/stream" --vehicles "${CLUSTER_VEHICLES:-1500}" --rate 10 \
            --duration "${CLUSTER_SCALE_S:-20}" --warmup 5 --prefix "scale$n" "${pids[@]}" >"$WORK/scale$n.json" \
            2>/dev/null || fail "the load generator failed with $n replicas"
        kill "$gw_pid"; wait "$gw_pid" 2>/dev/null || true
        python3 - "$WORK/scale$n.json" "$n" <<'PY'
import json, sys
r = json.load(open(sys.argv[1])); c = r["server_cpu"]
print(f'cluster-scale: {sys.argv[2]} replica(s): {r["vehicles"]} vehicles x {r["rate_hz"]:g} Hz offered, '
      f'{r["steps_per_s"]:.0f} steps/s acknowledged, p50 {r["latency_ms"]["p50"]} ms, p99 {r["latency_ms"]["p99"]} ms, '
      f'replicas {c["cores_busy"]:.2f} cores busy, {c["us_per_step"]:.1f} us CPU per step, errors {r["errors"]}')
PY
    done
    exit 0
fi

# The job: the long KITTI drive (1594 steps), 1 000 000 runs (the job limit; about 6 s of one node's work on 2
# cores, so that it still runs when the second victim is chosen: at 300 000 runs an idle CI
# machine finished it during the first re-claim).
python3 - "$WORK/job.json" <<'PY'
import json, sys
d = "tests/data/kitti-oxts/2011_09_30_drive_0033_sync"
body = {"trajectory": {"format": "kitti_oxts", "data": open(d + ".oxts.txt").read(),
                       "timestamps": open(d + ".timestamps.txt").read()},
        "runs": int(__import__("os").environ.get("CLUSTER_RUNS", "1000000")), "seed": 1313, "every": 50,
        "models": ["exact"]}
json.dump(body, open(sys.argv[1], "w"))
PY
job_field() { python3 -c 'import json,sys; j=json.load(sys.stdin); print(eval(sys.argv[1], {"j": j, "json": json}))' "$1"; }
wait_job() {
    local url=$1 limit=$2 start status
    start=$(date +%s)
    while :; do
        status=$(curl -fsS "$url" | job_field 'j["status"]' || echo unreachable)
        case $status in succeeded|failed|cancelled) echo "$status"; return;; esac
        [ $(( $(date +%s) - start )) -lt "$limit" ] || { echo "timeout($status)"; return; }
        sleep 0.2
    done
}

# Reference: one node on the SQLite store.
REF_PORT=$(free_port)
mkdir -p "$WORK/ref"
DRIFTCAST_ADDR="127.0.0.1:$REF_PORT" DRIFTCAST_DATA_DIR="$WORK/ref" RUST_LOG=warn \
    "$WORK/driftcast" serve >"$WORK/ref.log" 2>&1 &
REF_PID=$!
PIDS+=($REF_PID)
wait_up "http://127.0.0.1:$REF_PORT"
t0=$(now_ms)
ref_id=$(curl -fsS -H 'content-type: application/json' --data-binary @"$WORK/job.json" \
    "http://127.0.0.1:$REF_PORT/v1/jobs" | job_field 'j["id"]')
[ "$(wait_job "http://127.0.0.1:$REF_PORT/v1/jobs/$ref_id" 600)" = succeeded ] || fail "reference job"
echo "cluster-test: single-node reference took $(( $(now_ms) - t0 )) ms"
curl -fsS "http://127.0.0.1:$REF_PORT/v1/jobs/$ref_id" | job_field 'json.dumps(j["result"], sort_keys=True)' >"$WORK/ref.result"
kill -TERM "$REF_PID"; wait "$REF_PID" 2>/dev/null || true

# 1. Through the gateway, killing replicas 1 then 2 while the job runs. Each is frozen (SIGSTOP)
# while it holds the lease of a chunk, the chunk it holds is read from PostgreSQL, and it is
# killed (SIGKILL); the time from the kill to that chunk's re-claim by a surviving replica is
# measured on the database's rows (polled every 50 ms).
sql() { "$PSQL" -X -qAt -h 127.0.0.1 -p "$PG_PORT" -U postgres -d driftcast -c "$1"; }
t0=$(now_ms)
id=$(curl -fsS -H 'content-type: application/json' --data-binary @"$WORK/job.json" "$GW/v1/jobs" | job_field 'j["id"]')
read -r blocks per_chunk <<<"$(sql "SELECT j.blocks_total || ' ' || max(c.last_block - c.first_block)
    FROM jobs j JOIN job_chunks c ON c.job_id = j.id WHERE j.id = '$id' GROUP BY j.blocks_total")"
echo "cluster-test: job $id through the gateway: $blocks blocks in chunks of $per_chunk, lease $LEASE_MS ms"
for victim in 1 2; do
    pid=${REPLICA_PID[$victim]}
    held=""
    for _ in $(seq 1 600); do
        if [ -n "$(sql "SELECT 1 FROM job_chunks WHERE job_id = '$id' AND state = 'open' AND lease_owner LIKE '%-$pid-%'")" ]; then
            # Freeze it, then read what it holds: a frozen replica can neither store nor renew, so
            # the chunk read is the one it dies holding (unless a write of it was already in flight).
            kill -STOP "$pid"
            stopped=$(now_ms)
            sleep 0.1
            held=$(sql "SELECT first_block || ' ' || claims FROM job_chunks WHERE job_id = '$id' AND state = 'open'
                        AND lease_owner LIKE '%-$pid-%' LIMIT 1")
            [ -n "$held" ] && break
            kill -CONT "$pid"
        fi
        case $(sql "SELECT status FROM jobs WHERE id = '$id'") in
            queued|running) ;;
            *) fail "the job ended before replica $victim could be killed; make it longer (CLUSTER_RUNS)";;
        esac
        sleep 0.05
    done
    [ -n "$held" ] || fail "replica $victim never held a chunk of the job"
    read -r block claims <<<"$held"
    done_runs=$(sql "SELECT runs_done FROM jobs WHERE id = '$id'")
    { kill -9 "$pid"; wait "$pid"; } 2>/dev/null || true
    killed=$(now_ms)
    # Re-claimed: claimed once more (then maybe simulated again, done, or even merged: gone).
    outcome=""
    for _ in $(seq 1 400); do
        now=$(sql "SELECT claims || ' ' || state || ' ' || coalesce(lease_owner, '-') FROM job_chunks
                   WHERE job_id = '$id' AND first_block = $block")
        read -r c state owner <<<"${now:-gone gone -}"
        if [ "$c" = gone ]; then outcome=merged; break; fi
        if [ "$c" -gt "$claims" ]; then outcome=reclaimed; break; fi
        if [ "$state" = done ]; then outcome=stored-by-victim; break; fi
        sleep 0.05
    done
    took=$(( $(now_ms) - killed ))
    since_stop=$(( $(now_ms) - stopped ))
    case $outcome in
        reclaimed)
            who=""
            for i in 1 2 3; do case $owner in *-${REPLICA_PID[$i]}-*) who=" by replica $i";; esac; done
            echo "cluster-test: kill -9 replica $victim (holding the chunk at block $block, $done_runs runs merged):" \
                "re-claimed$who ${took} ms after the kill, ${since_stop} ms after it froze (lease $LEASE_MS ms)";;
        stored-by-victim|merged)
            echo "cluster-test: kill -9 replica $victim: its chunk at block $block was stored just before it froze" \
                "(no re-claim to time)";;
        *) fail "replica $victim's chunk at block $block was not re-claimed within 20 s";;
    esac
done
status=$(wait_job "$GW/v1/jobs/$id" 600)
[ "$status" = succeeded ] || fail "the job through the gateway ended $status"
echo "cluster-test: job through the gateway with two replicas killed took $(( $(now_ms) - t0 )) ms"
curl -fsS "$GW/v1/jobs/$id" | job_field 'json.dumps(j["result"], sort_keys=True)' >"$WORK/cluster.result"
cmp -s "$WORK/ref.result" "$WORK/cluster.result" \
    || fail "the result differs from the single-node run ($(wc -c <"$WORK/ref.result") vs $(wc -c <"$WORK/cluster.result") bytes)"
echo "cluster-test: result bit-identical to the single-node run (seed 1313, $(wc -c <"$WORK/ref.result") bytes of JSON)"

# 2. Submitted on replica 3, watched on replica 1, cancelled on replica 2 (both restarted).
start_replica 1
start_replica 2
wait_up "http://127.0.0.1:${REPLICA_PORT[1]}"
wait_up "http://127.0.0.1:${REPLICA_PORT[2]}"
R1="http://127.0.0.1:${REPLICA_PORT[1]}"
R2="http://127.0.0.1:${REPLICA_PORT[2]}"
R3="http://127.0.0.1:${REPLICA_PORT[3]}"
python3 -c 'import json,sys; b=json.load(open(sys.argv[1])); b["runs"]=1000000; b["seed"]=7; b["every"]=100; json.dump(b, open(sys.argv[1], "w"))' "$WORK/job.json"
id=$(curl -fsS -H 'content-type: application/json' --data-binary @"$WORK/job.json" "$R3/v1/jobs" | job_field 'j["id"]')
# A WebSocket handshake with curl: the server's frames are unmasked, so the JSON is readable.
curl -sN --http1.1 --max-time 60 -H 'Connection: Upgrade' -H 'Upgrade: websocket' \
    -H 'Sec-WebSocket-Version: 13' -H 'Sec-WebSocket-Key: ZHJpZnRjYXN0LWNsdXN0ZXI=' \
    "$R1/v1/jobs/$id/events" >"$WORK/ws.out" 2>&1 &
WS=$!
PIDS+=($WS)
for _ in $(seq 1 300); do
    grep -aq '"type":"progress"' "$WORK/ws.out" && break
    sleep 0.1
done
grep -aq '"type":"progress"' "$WORK/ws.out" || fail "no progress reached the watcher on replica 1"
code=$(curl -s -o /dev/null -w '%{http_code}' -X POST "$R2/v1/jobs/$id/cancel")
[ "$code" = 202 ] || fail "cancel on replica 2 answered $code"
for _ in $(seq 1 50); do
    grep -aq '"type":"cancelled"' "$WORK/ws.out" && break
    sleep 0.1
done
kill "$WS" 2>/dev/null || true
grep -aq '"type":"cancelled"' "$WORK/ws.out" || fail "the watcher on replica 1 did not get the cancelled event"
[ "$(curl -fsS "$R3/v1/jobs/$id" | job_field 'j["status"]')" = cancelled ] || fail "replica 3 does not see the cancel"
echo "cluster-test: submitted on replica 3, watched on 1, cancelled on 2: the watcher got progress and the cancelled event"
# 3. A fleet through the gateway: 200 vehicles at 10 Hz, each routed by its vehicle_id to one
# replica; a replica holding vehicles is killed with SIGKILL a third of the way in. Every vehicle
# must resume on another (from the last checkpoint in PostgreSQL) with no acknowledged step lost
# and, checked by the load generator after the run, the bits of an uninterrupted session of the
# same steps (so none was applied twice).
FLEET_SIM="${FLEET_SIM_BIN:-$TARGET/release/examples/fleet_sim}"
[ -x "$FLEET_SIM" ] || cargo build --release --locked --example fleet_sim
VEHICLES=${CLUSTER_VEHICLES:-200}
"$FLEET_SIM" --url "ws://127.0.0.1:$GW_PORT/v1/stream" --vehicles "$VEHICLES" --rate 10 --duration 15 \
    --warmup 2 --prefix cluster --verify >"$WORK/fleet.json" 2>"$WORK/fleet.log" &
FLEET=$!
sleep 5
victim_pid=${REPLICA_PID[1]}
owned=$(sql "SELECT count(*) FROM stream_sessions WHERE owner LIKE '%-$victim_pid-%'")
[ "$owned" -gt 0 ] || fail "replica 1 holds no vehicle to kill"
kill -9 "$victim_pid"; wait "$victim_pid" 2>/dev/null || true
echo "cluster-test: kill -9 replica 1 holding $owned of $VEHICLES vehicles"
wait "$FLEET" || { cat "$WORK/fleet.log" >&2; cat "$WORK/fleet.json" >&2; fail "the fleet did not verify after the kill"; }
cat "$WORK/fleet.json"
python3 - "$WORK/fleet.json" "$owned" <<'PY' || fail "the fleet's vehicles did not all resume"
import json, sys
r = json.load(open(sys.argv[1])); owned = int(sys.argv[2])
assert r["verify"]["failed"] == 0, r
assert r["resume_ms"]["count"] >= owned, f'{r["resume_ms"]["count"]} resumes for {owned} vehicles on the dead replica'
print(f'cluster-test: {r["vehicles"]} vehicles verified (no acknowledged step lost, moments bit-identical to an '
      f'uninterrupted session); {r["resume_ms"]["count"]} resumed on another replica, '
      f'{r["resume_ms"]["p50"]} ms median and {r["resume_ms"]["max"]} ms at most from the broken connection to '
      f'`started`; {r["steps_per_s"]:.0f} steps/s acknowledged, p99 {r["latency_ms"]["p99"]} ms')
PY
echo "cluster-test: passed"
