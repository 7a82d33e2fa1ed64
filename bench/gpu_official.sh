#!/usr/bin/env bash
# GPU benchmark of the official preset at full size with random weights (bench/gpu_official.py).
#   bench/gpu_official.sh            # on a CUDA machine: prints Wan feature, DiT sampling and VAE decode
#                                    # times (cold and warm) and peak GPU memory; < 10 min in total
#   bench/gpu_official.sh --tiny     # CPU smoke test with tiny models (no GPU needed)
# Needs the [wan] extra (pip install -e '.[wan]'); PYTHON picks the interpreter (default .venv/bin/python).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-4} HF_HUB_OFFLINE=1
mkdir -p out/bench
exec timeout "${BENCH_TIMEOUT_S:-590}" "$PY" bench/gpu_official.py --json out/bench/gpu_official.json "$@"
