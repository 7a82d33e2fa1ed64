#!/usr/bin/env bash
# Train a preset from scratch on one CUDA GPU in one device call (issue 5: <= 10 min of GPU time), then
# bundle it and evaluate it beside the bundled small model on the same held-out clips (`make train-gpu`).
#
#   tools/train_gpu.sh                              # on the GPU machine: PRESET=base, about 8-9 min in all
#   PRESET=small tools/train_gpu.sh                 # the CPU default's architecture, trained on the GPU
#   INIT_FROM=model/weights/small.safetensors PRESET=small tools/train_gpu.sh
#                                                   # the bundle's DiT trained on (its VAE and statistics kept)
#   DEVICE=cpu N_TRAIN=8 ... tools/train_gpu.sh     # a toy run on the CPU (tests/model/test_train_gpu_script.py)
#
# The same entry point as `make train` (`rdmesh train …`, here with --preset, --device and --fit-probe): the
# step counts are fitted to the minutes (VAE_MIN, DIT_MIN) from the speed of the first steps, so the cosine
# schedules end inside the budget on a GPU of any speed. The data are generated there: the real assets
# (../shared) do not travel to the device machine, so its clips are the engine's procedural ones, and the
# evaluation there compares the new bundle with the bundled small model on its own procedural test split;
# the held-out split of the model card (25 % real clips) is scored back here (`rdmesh train eval`).
#
# On the lent machine its python3 holds PyTorch; what it lacks (pydantic, see tools/gpu_wheels.sh) travels
# as wheels in .whl/ and is installed into .whl/site (SITE; git-ignored with .whl/). Results go to RESULTS
# (default $OUT there, else out/gpu): the bundle in parts of <= 15 MB (the device tool brings files back up
# to 16 MB each; rejoin with `cat PRESET.safetensors.part* > PRESET.safetensors`), both evaluations,
# summary.txt, logs.tgz.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -z "${PY:-}" ]; then
    if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
fi
if ! "$PY" -c "import pydantic" 2>/dev/null; then
    if ! ls .whl/*.whl >/dev/null 2>&1; then
        echo "$PY lacks pydantic and there is no .whl/ folder: run tools/gpu_wheels.sh here first" >&2
        exit 2
    fi
    SITE=${SITE:-$PWD/.whl/site}
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$SITE" .whl/*.whl
    export PYTHONPATH=$SITE${PYTHONPATH:+:$PYTHONPATH}
fi
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
RD=("$PY" -m worker.cli)

PRESET=${PRESET:-base}
DEVICE=${DEVICE:-cuda}
RUN=${RUN:-runs/gpu-$PRESET}
DATA=${DATA:-data/generated/gpu}
JOBS=${JOBS:-$(nproc)}          # data generation and preparation processes
THREADS=${THREADS:-4}           # torch CPU threads of the training processes
N_TRAIN=${N_TRAIN:-3000}
N_VAL=${N_VAL:-32}
N_TEST=${N_TEST:-200}
VAE_STEPS=${VAE_STEPS:-100000}  # an upper bound: the fitted count is what the minutes allow
VAE_BATCH=${VAE_BATCH:-32}
VAE_LR=${VAE_LR:-1e-3}
# INIT_FROM: a bundle of PRESET to continue from. Its VAE and latent statistics are kept (as make train's stage 3)
# and the DiT + encoder are warm-started from it with the VAE's minutes added to theirs.
INIT_FROM=${INIT_FROM:-}
VAE_MIN=${VAE_MIN:-2}
DIT_STEPS=${DIT_STEPS:-100000}
DIT_BATCH=${DIT_BATCH:-64}
DIT_LR=${DIT_LR:-5e-4}
if [ -n "$INIT_FROM" ]; then DIT_MIN=${DIT_MIN:-5}; else DIT_MIN=${DIT_MIN:-3}; fi
FIT_PROBE=${FIT_PROBE:-20}      # timed steps before the step count is fitted; 0: keep the step counts
VAL_EVERY=${VAL_EVERY:-500}
TIME_POWER=${TIME_POWER:-2}     # as make train (session 5)
REAL_SHARE=${REAL_SHARE:-0.25}  # as make train; the device machine has no real assets, so procedural clips only there
BASELINE=${BASELINE-model/weights/small.safetensors}  # scored on the same clips; empty: none
RESULTS=${RESULTS:-${OUT:-out/gpu}}
BUNDLE=$RUN/$PRESET.safetensors
BF16=()
if [ "${DEVICE%%:*}" = cuda ]; then BF16=(--bf16); fi  # bf16 autocast of the DiT (the VAE's sparse parts stay fp32)
if ! err=$("$PY" -c "from model.train.device import resolve_device; resolve_device('$DEVICE')" 2>&1); then
    echo "DEVICE=$DEVICE: ${err##*$'\n'}" >&2  # the last line: the reason
    exit 2
fi
if [ -n "$INIT_FROM" ]; then
    got=$("$PY" -c "import sys; from model.weights import read_config; print(read_config(sys.argv[1]).name)" "$INIT_FROM")
    if [ "$got" != "$PRESET" ]; then
        echo "INIT_FROM=$INIT_FROM is a $got bundle, PRESET is $PRESET: set PRESET=$got" >&2
        exit 2
    fi
fi
mkdir -p "$RESULTS" "$RUN"
SUMMARY=$RESULTS/summary.txt
T0=$(date +%s)
stamp() { echo "$(($(date +%s) - T0)) s  $*" | tee -a "$SUMMARY"; }
: >"$SUMMARY"
stamp "start: preset $PRESET, device $DEVICE, $N_TRAIN/$N_VAL/$N_TEST clips, VAE ${VAE_MIN} min, DiT ${DIT_MIN} min${INIT_FROM:+, from $INIT_FROM}"
"$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available(),
    torch.cuda.get_device_name() if torch.cuda.is_available() else '')" | tee -a "$SUMMARY"

if [ "${DEVICE%%:*}" = cuda ] && [ "${GPU_TESTS:-1}" = 1 ]; then  # fail fast: a CUDA training step as on the CPU
    if ! "$PY" -m pytest -q -p no:cacheprovider -m gpu tests/model/test_train_device.py >"$RUN/gpu_tests.txt" 2>&1; then
        tail -40 "$RUN/gpu_tests.txt" | tee -a "$SUMMARY"
        stamp "the CUDA tests failed: stopping"
        exit 1
    fi
    tail -2 "$RUN/gpu_tests.txt" | tee -a "$SUMMARY"
fi
"${RD[@]}" data generate --count "$N_TRAIN" --out "$DATA/train" --seed 1 --jobs "$JOBS" --real-share "$REAL_SHARE"
"${RD[@]}" data generate --count "$N_VAL" --out "$DATA/val" --seed 2 --jobs "$JOBS" --real-share "$REAL_SHARE"
"${RD[@]}" data generate --count "$N_TEST" --out "$DATA/test" --seed 3 --jobs "$JOBS" --real-share "$REAL_SHARE"
stamp "data generated"
for split in train val test; do
    n=$N_TRAIN; [ $split = val ] && n=$N_VAL; [ $split = test ] && n=$N_TEST
    "${RD[@]}" train prepare --data "$DATA" --run "$RUN" --split $split --clips "$n" --jobs "$JOBS" \
        --preset "$PRESET" --threads "$THREADS"
done
stamp "data prepared"
INIT=() STATS=()
if [ -n "$INIT_FROM" ]; then
    "${RD[@]}" train vae --data "$DATA" --run "$RUN" --preset "$PRESET" --device "$DEVICE" --steps 0 \
        --init-from "$INIT_FROM" --no-sample-posterior --train-clips "$N_TRAIN" --val-clips "$N_VAL" --threads "$THREADS"
    INIT=(--init-from "$INIT_FROM") STATS=(--stats-from "$INIT_FROM")
    stamp "VAE of $INIT_FROM kept"
else
    "${RD[@]}" train vae --data "$DATA" --run "$RUN" --preset "$PRESET" --device "$DEVICE" --steps "$VAE_STEPS" \
        --batch "$VAE_BATCH" --lr "$VAE_LR" --warmup 200 --val-every "$VAL_EVERY" --minutes "$VAE_MIN" \
        --fit-probe "$FIT_PROBE" --no-sample-posterior --train-clips "$N_TRAIN" --val-clips "$N_VAL" --threads "$THREADS"
    stamp "VAE trained"
fi
"${RD[@]}" train latents --data "$DATA" --run "$RUN" --device "$DEVICE" --train-clips "$N_TRAIN" \
    --val-clips "$N_VAL" "${STATS[@]}" --threads "$THREADS"
stamp "latents extracted"
"${RD[@]}" train dit --data "$DATA" --run "$RUN" --device "$DEVICE" --steps "$DIT_STEPS" --batch "$DIT_BATCH" \
    --lr "$DIT_LR" --warmup 200 --val-every "$VAL_EVERY" --val-gen-clips 16 --minutes "$DIT_MIN" \
    --fit-probe "$FIT_PROBE" --time-power "$TIME_POWER" --train-clips "$N_TRAIN" --val-clips "$N_VAL" \
    "${BF16[@]}" "${INIT[@]}" --threads "$THREADS"
stamp "DiT trained"
"${RD[@]}" train bundle --run "$RUN" -o "$BUNDLE" --dit last
"${RD[@]}" train eval --data "$DATA" --split test --clips "$N_TEST" --weights "$BUNDLE" --cache "$RUN" \
    --device "$DEVICE" --threads "$THREADS" -o "$RESULTS/eval_$PRESET.json" >/dev/null
if [ -n "$BASELINE" ]; then
    "${RD[@]}" train eval --data "$DATA" --split test --clips "$N_TEST" --weights "$BASELINE" --cache "$RUN" \
        --device "$DEVICE" --threads "$THREADS" -o "$RESULTS/eval_baseline.json" >/dev/null
fi
stamp "bundled and evaluated"
"$PY" - "$RUN" "$RESULTS" "$PRESET" <<'EOF' | tee -a "$SUMMARY"
import json, sys
from pathlib import Path
run, res, preset = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
for name in ("vae_log.jsonl", "dit_log.jsonl"):
    recs = [json.loads(x) for x in (run / name).read_text().splitlines() if x.strip()]
    fit = [r for r in recs if r["kind"] == "fit_steps"]
    train = [r for r in recs if r["kind"] == "train"]
    val = [r for r in recs if r["kind"] == "val"]
    start = next(r for r in recs if r["kind"] == "start")
    done = f"{train[-1]['step']} steps in {train[-1]['elapsed_s']} s" if train else "0 steps (warm start kept)"
    print(f"{name}: device {start.get('device')}, {done} (fitted: {fit[-1]['total_steps'] if fit else 'no'});"
          f" last val {json.dumps(val[-1]) if val else '-'}")
keys = ("vae_recon_eucd", "gen_eucd", "static_eucd", "gen_over_static", "gen_first_frame_eucd",
        "static_first_frame_eucd", "gen_jump_alignment", "clips", "seconds")
for name in (f"eval_{preset}.json", "eval_baseline.json"):
    if (res / name).is_file():
        d = json.loads((res / name).read_text())
        print(name, {k: round(d[k], 4) if isinstance(d[k], float) else d[k] for k in keys})
EOF
sha256sum "$BUNDLE" | tee -a "$SUMMARY"
split -b 15M -d "$BUNDLE" "$RESULTS/$PRESET.safetensors.part"
tar czf "$RESULTS/logs.tgz" -C "$RUN" config.json vae_log.jsonl dit_log.jsonl
stamp "done"
