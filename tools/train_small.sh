#!/usr/bin/env bash
# Reproduce model/weights/small.safetensors from scratch on the CPU (`make train`).
#
# Every step resumes: re-running after an interruption continues from the run directory's caches and
# last checkpoints (runs/ is git-ignored). Budget: <= 3 h of wall time on 2 CPU cores.
#
#   tools/train_small.sh                       # defaults below
#   RUN=runs/small DATA=interim VAE_MIN=70 DIT_MIN=60 tools/train_small.sh
#
# DATA: a dataset folder with train/, val/ and test/ splits of `rdmesh data generate` (made here first,
# each split with its own seed, when missing), or `interim` (clips from the data engine's subject and
# motion generators; the first bundle's recipe, see model/weights/README.md).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
RUN=${RUN:-runs/small}
DATA=${DATA:-data/generated/small}
JOBS=${JOBS:-2}                # data-generation worker processes
THREADS=${THREADS:-2}
N_TRAIN=${N_TRAIN:-3000}       # training clips
N_VAL=${N_VAL:-32}            # validation clips used during training
N_TEST=${N_TEST:-200}         # held-out clips of the acceptance figures
VAE_STEPS=${VAE_STEPS:-4500}
VAE_LR=${VAE_LR:-1e-3}
VAE_MIN=${VAE_MIN:-50}        # wall-time cap of the VAE stage (minutes; resumable)
DIT_STEPS=${DIT_STEPS:-3200}
DIT_LR=${DIT_LR:-5e-4}
DIT_MIN=${DIT_MIN:-80}
TIME_POWER=${TIME_POWER:-2}    # DiT flow times u = U(0,1)^p: more steps near the noise end (session 5)
# bf16 autocast for the DiT stage where the CPU has bf16 units (AMX / AVX512-BF16: measured 3x faster
# per step on this project's Xeon); on other CPUs bf16 is emulated and slower, so fp32.
DIT_BF16=${DIT_BF16:-auto}
if [ "$DIT_BF16" = auto ]; then
    if grep -q -E 'amx_bf16|avx512_bf16' /proc/cpuinfo 2>/dev/null; then DIT_BF16=1; else DIT_BF16=0; fi
fi
BF16=()
if [ "$DIT_BF16" = 1 ]; then BF16=(--bf16); fi
OUT=${OUT:-model/weights/small.safetensors}
INIT_FROM=${INIT_FROM:-}      # a bundle to warm-start the VAE and the DiT from (fresh optimisers)
T="--threads $THREADS"
INIT=()
if [ -n "$INIT_FROM" ]; then INIT=(--init-from "$INIT_FROM"); fi

if [ "$DATA" != interim ]; then  # generation resumes from the shards already written
    "$BIN/rdmesh" data generate --count "$N_TRAIN" --out "$DATA/train" --seed 1 --jobs "$JOBS"
    "$BIN/rdmesh" data generate --count "$N_VAL" --out "$DATA/val" --seed 2 --jobs "$JOBS"
    "$BIN/rdmesh" data generate --count "$N_TEST" --out "$DATA/test" --seed 3 --jobs "$JOBS"
fi

"$BIN/rdmesh" train prepare --data "$DATA" --run "$RUN" --split val --clips "$N_VAL" $T
"$BIN/rdmesh" train prepare --data "$DATA" --run "$RUN" --split train --clips "$N_TRAIN" $T
"$BIN/rdmesh" train prepare --data "$DATA" --run "$RUN" --split test --clips "$N_TEST" $T
"$BIN/rdmesh" train vae --data "$DATA" --run "$RUN" --steps "$VAE_STEPS" --lr "$VAE_LR" --minutes "$VAE_MIN" \
    --no-sample-posterior --train-clips "$N_TRAIN" --val-clips "$N_VAL" "${INIT[@]}" $T
"$BIN/rdmesh" train latents --data "$DATA" --run "$RUN" --train-clips "$N_TRAIN" --val-clips "$N_VAL" $T
"$BIN/rdmesh" train dit --data "$DATA" --run "$RUN" --steps "$DIT_STEPS" --lr "$DIT_LR" --warmup 100 --batch 16 \
    --val-every 800 --val-gen-clips 16 --minutes "$DIT_MIN" --time-power "$TIME_POWER" --train-clips "$N_TRAIN" --val-clips "$N_VAL" \
    "${BF16[@]}" "${INIT[@]}" $T
"$BIN/rdmesh" train bundle --run "$RUN" -o "$OUT" --dit last
"$BIN/rdmesh" train eval --data "$DATA" --split test --clips "$N_TEST" --weights "$OUT" \
    --cache "$RUN" -o "$RUN/eval.json" $T
