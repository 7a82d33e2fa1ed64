#!/usr/bin/env bash
# Reproduce model/weights/small.safetensors from scratch on the CPU (`make train`).
#
# Every step resumes: re-running after an interruption continues from the run directory's caches and
# last checkpoints (runs/ is git-ignored). The stages stop at step counts, not at wall times, so the recipe
# is the same on every machine: the VAE stops at step 4,096 of a 4,500-step cosine (where the bundle's VAE
# stopped, session 3), the DiT runs 3,200 steps, then a second stage of 1,200 (session 23; session 10's bundle
# had 2,400, which put the recipe at about 3.3 h, over issue 5's 3 h). The *_MIN caps
# are safety nets well above the measured times; a stage cut by its cap is reported, and its weights are
# not the bundle's recipe. Issue 5's budget is <= 3 h of wall time on 2 CPU cores; the times measured per
# stage are in model/weights/README.md (sessions 21 and 23), and RUN/make_train_times.log records each stage's
# start and end. An optional third stage (session 18, a real-heavy data mix; off by default, so the default
# run reproduces the bundle) adds about 32 min: 3 min of data and 900 DiT steps.
#
#   tools/train_small.sh                       # defaults below
#   RUN=runs/small DATA=interim VAE_MIN=70 DIT_MIN=60 tools/train_small.sh
#   DIT3_STEPS=900 tools/train_small.sh        # with the third stage
#   DIT3_STEPS=900 STAGE3_FROM=runs/stage2.safetensors tools/train_small.sh   # only stage 3, from a stage-2 bundle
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
VAE_STOP=${VAE_STOP:-4096}    # the VAE stops here, on VAE_STEPS' schedule (0: runs all VAE_STEPS)
VAE_LR=${VAE_LR:-1e-3}
VAE_MIN=${VAE_MIN:-120}       # wall-time cap of the VAE stage (minutes; a safety net, resumable)
DIT_STEPS=${DIT_STEPS:-3200}
DIT_LR=${DIT_LR:-5e-4}
DIT_MIN=${DIT_MIN:-180}
DIT2_STEPS=${DIT2_STEPS:-1200} # a second DiT stage, a warm restart from stage 1 (sessions 10, 23); 0: none
DIT2_LR=${DIT2_LR:-3e-4}
DIT2_MIN=${DIT2_MIN:-150}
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
# Stage 3 (session 18): a warm restart of stage 2's DiT + encoder on a data mix with REAL_SHARE3 of its
# clips from the real animated assets (the model's gain over the static mesh was all on procedural clips,
# session 14), keeping stage 2's VAE and latent statistics. 0 steps (the default): none, the bundle is stage
# 2's. Session 18 measured it with 900 steps and did not bundle it: better on real motion (dev clips 1.00x
# static against 1.09x), worse on the held-out split (0.908x against 0.882x) and on pose retargeting of the
# dev flamingo (IoU 0.79 against 0.84; model/weights/README.md).
DIT3_STEPS=${DIT3_STEPS:-0}
DIT3_LR=${DIT3_LR:-2e-4}
DIT3_MIN=${DIT3_MIN:-70}
REAL_SHARE3=${REAL_SHARE3:-0.75}
DATA3=${DATA3:-data/generated/mix75}  # its train split is generated; val/ and test/ link to DATA's
STAGE3_FROM=${STAGE3_FROM:-}  # a stage-2 bundle: skip stages 1-2 and run stage 3 from it
if [ -n "$STAGE3_FROM" ] && [ "$DIT3_STEPS" -le 0 ]; then
    echo "STAGE3_FROM is set but DIT3_STEPS is 0: nothing to train (set DIT3_STEPS)" >&2
    exit 2
fi
if [ "$DIT3_STEPS" -gt 0 ] && [ "$DATA" = interim ]; then
    echo "stage 3 needs generated data (DATA=interim: leave DIT3_STEPS at 0)" >&2
    exit 2
fi
T="--threads $THREADS"
VSTOP=()
if [ "$VAE_STOP" -gt 0 ]; then VSTOP=(--stop-at-step "$VAE_STOP"); fi
INIT=()
if [ -n "$INIT_FROM" ]; then INIT=(--init-from "$INIT_FROM"); fi

mkdir -p "$RUN"
# mark WHAT: one line per stage boundary in RUN/make_train_times.log (UTC time, epoch seconds, what)
mark() { echo "$(date -u +%FT%TZ) $(date +%s) $*" >> "$RUN/make_train_times.log"; }
# check_done LOG STEPS NAME: stop (exit 3) when a stage ended before its step count, i.e. at its wall-time
# cap: the later stages would train on an unfinished one. Running the script again resumes it.
check_done() {
    local got
    got=$("$BIN/python" -c 'import sys
from model.train.checkpoint import read_jsonl
print(max((r["step"] for r in read_jsonl(sys.argv[1]) if r.get("kind") == "train"), default=0))' "$1")
    if [ "$got" -lt "$2" ]; then
        echo "make train: $3 stopped at step $got of $2 (its wall-time cap); run it again to continue" >&2
        mark "$3 stopped at step $got of $2"
        exit 3
    fi
}
VAE_TARGET=$VAE_STEPS
if [ "$VAE_STOP" -gt 0 ] && [ "$VAE_STOP" -lt "$VAE_STEPS" ]; then VAE_TARGET=$VAE_STOP; fi
mark "start"

if [ "$DATA" != interim ]; then  # generation resumes from the shards already written
    if [ -z "$STAGE3_FROM" ]; then  # stage 3 trains on its own mix
        "$BIN/rdmesh" data generate --count "$N_TRAIN" --out "$DATA/train" --seed 1 --jobs "$JOBS"
    fi
    "$BIN/rdmesh" data generate --count "$N_VAL" --out "$DATA/val" --seed 2 --jobs "$JOBS"
    "$BIN/rdmesh" data generate --count "$N_TEST" --out "$DATA/test" --seed 3 --jobs "$JOBS"
fi

# one DiT + encoder stage: train_dit RUN_DIR STEPS LR MINUTES [extra options]
train_dit() {
    local run=$1 steps=$2 lr=$3 minutes=$4
    shift 4
    "$BIN/rdmesh" train dit --data "${DIT_DATA:-$DATA}" --run "$run" --steps "$steps" --lr "$lr" --warmup 100 --batch 16 \
        --val-every "${VAL_EVERY:-800}" --val-gen-clips 16 --minutes "$minutes" --time-power "$TIME_POWER" \
        --train-clips "$N_TRAIN" --val-clips "$N_VAL" "${BF16[@]}" "$@" $T
}
# link_from_run DIR FILE...: link RUN's FILEs into a later stage's run directory (those present, not already there)
link_from_run() {
    local dir=$1 f
    shift
    for f in "$@"; do
        if [ -e "$RUN/$f" ] && [ ! -e "$dir/$f" ]; then ln -s "$(cd "$RUN" && pwd)/$f" "$dir/$f"; fi
    done
}
if [ -z "$STAGE3_FROM" ]; then
    mark "prepare"
    "$BIN/rdmesh" train prepare --data "$DATA" --run "$RUN" --split val --clips "$N_VAL" $T
    "$BIN/rdmesh" train prepare --data "$DATA" --run "$RUN" --split train --clips "$N_TRAIN" $T
    "$BIN/rdmesh" train prepare --data "$DATA" --run "$RUN" --split test --clips "$N_TEST" $T
    mark "vae"
    "$BIN/rdmesh" train vae --data "$DATA" --run "$RUN" --steps "$VAE_STEPS" --lr "$VAE_LR" --minutes "$VAE_MIN" \
        "${VSTOP[@]}" --no-sample-posterior --train-clips "$N_TRAIN" --val-clips "$N_VAL" "${INIT[@]}" $T
    check_done "$RUN/vae_log.jsonl" "$VAE_TARGET" "the VAE stage"
    mark "latents"
    "$BIN/rdmesh" train latents --data "$DATA" --run "$RUN" --train-clips "$N_TRAIN" --val-clips "$N_VAL" $T
    mark "dit"
    train_dit "$RUN" "$DIT_STEPS" "$DIT_LR" "$DIT_MIN" "${INIT[@]}"
    check_done "$RUN/dit_log.jsonl" "$DIT_STEPS" "DiT stage 1"
    FINAL=$RUN
    if [ "$DIT2_STEPS" -gt 0 ]; then
        # Stage 2: a warm restart of the DiT + encoder from stage 1's last state (fresh optimiser, a new
        # warm-up and cosine), in its own run directory that shares stage 1's caches and VAE.
        # It starts once stage 1 has run all its steps; delete RUN/stage2 to start it again.
        FINAL=$RUN/stage2
        mkdir -p "$FINAL"
        "$BIN/rdmesh" train bundle --run "$RUN" -o "$RUN/stage1.safetensors" --dit last
        link_from_run "$FINAL" config.json prepared_train.pt prepared_val.pt prepared_test.pt latents.pt \
            vae_best.pt vae_last.pt vae_log.jsonl
        mark "dit stage 2"
        train_dit "$FINAL" "$DIT2_STEPS" "$DIT2_LR" "$DIT2_MIN" --init-from "$RUN/stage1.safetensors"
        check_done "$FINAL/dit_log.jsonl" "$DIT2_STEPS" "DiT stage 2"
    fi
    if [ "$DIT3_STEPS" -gt 0 ]; then
        "$BIN/rdmesh" train bundle --run "$FINAL" -o "$FINAL/stage2.safetensors" --dit last
        STAGE3_FROM=$FINAL/stage2.safetensors
    fi
fi
if [ "$DIT3_STEPS" -gt 0 ]; then
    "$BIN/rdmesh" data generate --count "$N_TRAIN" --out "$DATA3/train" --seed 1 --jobs "$JOBS" \
        --real-share "$REAL_SHARE3"
    for split in val test; do
        if [ ! -e "$DATA3/$split" ]; then ln -s "$(cd "$DATA/$split" && pwd)" "$DATA3/$split"; fi
    done
    # Its own run directory: the same held-out caches, the new training clips, and the VAE and
    # latent statistics read back from the stage-2 bundle (so it depends on that file only).
    FINAL=$RUN/stage3
    mkdir -p "$FINAL"
    link_from_run "$FINAL" config.json prepared_val.pt  # the held-out evaluation below caches in RUN itself
    "$BIN/rdmesh" train prepare --data "$DATA3" --run "$FINAL" --split val --clips "$N_VAL" $T
    "$BIN/rdmesh" train prepare --data "$DATA3" --run "$FINAL" --split train --clips "$N_TRAIN" $T
    if [ ! -e "$FINAL/vae_last.pt" ]; then
        "$BIN/rdmesh" train vae --data "$DATA3" --run "$FINAL" --steps 0 --init-from "$STAGE3_FROM" \
            --no-sample-posterior --train-clips "$N_TRAIN" --val-clips "$N_VAL" $T
    fi
    if [ ! -e "$FINAL/latents.pt" ]; then
        "$BIN/rdmesh" train latents --data "$DATA3" --run "$FINAL" --train-clips "$N_TRAIN" \
            --val-clips "$N_VAL" --stats-from "$STAGE3_FROM" $T
    fi
    mark "dit stage 3"
    DIT_DATA=$DATA3 VAL_EVERY=300 train_dit "$FINAL" "$DIT3_STEPS" "$DIT3_LR" "$DIT3_MIN" \
        --init-from "$STAGE3_FROM"
    check_done "$FINAL/dit_log.jsonl" "$DIT3_STEPS" "DiT stage 3"
fi
mark "bundle and eval"
"$BIN/rdmesh" train bundle --run "$FINAL" -o "$OUT" --dit last
"$BIN/rdmesh" train eval --data "$DATA" --split test --clips "$N_TEST" --weights "$OUT" \
    --cache "$RUN" -o "$FINAL/eval.json" $T
mark "done"
