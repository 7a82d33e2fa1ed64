#!/usr/bin/env bash
# Reproduce model/weights/small.safetensors from scratch on the CPU (`make train`).
#
# Every step resumes: re-running after an interruption continues from the run directory's caches and
# last checkpoints (runs/ is git-ignored). Budget: <= 3 h of wall time on 2 CPU cores.
#
#   tools/train_small.sh                       # defaults below
#   RUN=runs/small DATA=interim VAE_MIN=70 DIT_MIN=60 tools/train_small.sh
#
# DATA: a directory written by `rdmesh data generate`, or `interim` (clips from the data engine's
# subject and motion generators, decimated for the CPU; see model/weights/README.md).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
RUN=${RUN:-runs/small}
DATA=${DATA:-interim}
THREADS=${THREADS:-2}
N_TRAIN=${N_TRAIN:-600}       # training clips
N_VAL=${N_VAL:-32}            # validation clips used during training
N_TEST=${N_TEST:-200}         # held-out clips of the acceptance figures
VAE_STEPS=${VAE_STEPS:-4000}
VAE_MIN=${VAE_MIN:-70}        # wall-time cap of the VAE stage (minutes; resumable)
DIT_STEPS=${DIT_STEPS:-4000}
DIT_MIN=${DIT_MIN:-55}
OUT=${OUT:-model/weights/small.safetensors}
T="--threads $THREADS"

"$BIN/rdmesh" train prepare --data "$DATA" --run "$RUN" --split val --clips "$N_VAL" $T
"$BIN/rdmesh" train prepare --data "$DATA" --run "$RUN" --split train --clips "$N_TRAIN" $T
"$BIN/rdmesh" train prepare --data "$DATA" --run "$RUN" --split test --clips "$N_TEST" $T
"$BIN/rdmesh" train vae --data "$DATA" --run "$RUN" --steps "$VAE_STEPS" --minutes "$VAE_MIN" \
    --no-sample-posterior --train-clips "$N_TRAIN" --val-clips "$N_VAL" $T
"$BIN/rdmesh" train latents --data "$DATA" --run "$RUN" --train-clips "$N_TRAIN" --val-clips "$N_VAL" $T
"$BIN/rdmesh" train dit --data "$DATA" --run "$RUN" --steps "$DIT_STEPS" --minutes "$DIT_MIN" \
    --train-clips "$N_TRAIN" --val-clips "$N_VAL" $T
"$BIN/rdmesh" train bundle --run "$RUN" -o "$OUT"
"$BIN/rdmesh" train eval --data "$DATA" --split test --clips "$N_TEST" --weights "$OUT" \
    --cache "$RUN" -o "$RUN/eval.json" $T
