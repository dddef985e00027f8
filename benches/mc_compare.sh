#!/usr/bin/env bash
# One benchmark run: driftcast's Monte Carlo engine (release example) and the numpy peer, same
# KITTI drive, sigmas, runs and per-step reporting. Prints both throughputs (wall and per
# CPU-second: the machine may be shared) and the ratios.
#   benches/mc_compare.sh [runs=20000]
# Needs numpy: python3 -m venv /tmp/venv && /tmp/venv/bin/pip install numpy
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS="${1:-20000}"
PY="${PYTHON:-/tmp/venv/bin/python}"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$PWD/target}"
cargo build --release --example mc_bench
rust_out="$("$CARGO_TARGET_DIR/release/examples/mc_bench" "$RUNS" 1)"
echo "$rust_out"
py_out="$("$PY" benches/mc_numpy.py "$RUNS")"
echo "$py_out"
fast=$(echo "$rust_out" | sed -n 's/.* fast_2t=\([0-9.]*\).*/\1/p')
fast_cpu=$(echo "$rust_out" | sed -n 's/.* fast_2t_cpu=\([0-9.]*\).*/\1/p')
numpy=$(echo "$py_out" | sed -n 's/.* numpy=\([0-9.]*\).*/\1/p')
numpy_cpu=$(echo "$py_out" | sed -n 's/.* numpy_cpu=\([0-9.]*\).*/\1/p')
python3 -c "print(f'COMPARE fast kernel 2 threads {$fast:.1f} vs numpy {$numpy:.2f} M sample-steps/s wall: {$fast/$numpy:.1f}x; per CPU-second {$fast_cpu:.1f} vs {$numpy_cpu:.2f}: {$fast_cpu/$numpy_cpu:.1f}x')"
