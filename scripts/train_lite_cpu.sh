#!/usr/bin/env bash
# The shipped `lite` model: training on the CPU (resumes from runs/lite_cpu/checkpoints/last.ckpt).
# Data: simplerecon synth data_cache/synth_train --scenes 200 --frames 80 --seed 0    --width 256 --height 192
#       simplerecon synth data_cache/synth_val   --scenes 3   --frames 80 --seed 2000 --width 256 --height 192
#       simplerecon synth data_cache/synth_test  --scenes 10  --frames 80 --seed 1000 --width 256 --height 192
# Validation (checkpoint selection) uses VAL=data_cache/synth_val; the held-out report uses synth_test.
# (Stage 1 of the shipped model validated on synth_test's first 3 scans, before synth_val existed;
# VAL=data_cache/synth_test reproduces that.)
# Stop it with `kill <pid of simplerecon train>` (SIGTERM: last.ckpt is written at the step reached; a
# background job ignores SIGINT); the same command resumes exactly.
# Usage: bash scripts/train_lite_cpu.sh [STEPS] [EXTRA ARGS]
#   (env: NSCENES=97, SCENES_FROM=0 (first seed), OUT=runs/lite_cpu, NICE=15, LR_STEPS=4000,4500,
#    DATA=data_cache/synth_train, VAL=data_cache/synth_val)
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${1:-5000}
NSCENES=${NSCENES:-97}
OUT=${OUT:-runs/lite_cpu}
SIMPLERECON=${SIMPLERECON:-.venv/bin/simplerecon}
FROM=${SCENES_FROM:-0}
scans=$(python3 -c "import json; print(json.dumps(['synth_%05d' % i for i in range($FROM, $FROM + $NSCENES)]))")
export OMP_WAIT_POLICY=PASSIVE
exec nice -n "${NICE:-15}" "$SIMPLERECON" train --data "${DATA:-data_cache/synth_train}" --val-data "${VAL:-data_cache/synth_val}" \
  --preset lite --out "$OUT" --steps "$STEPS" --lr 2e-4 --lr-steps "${LR_STEPS:-4000,4500}" --batch-size 2 --threads 2 \
  --num-workers 1 --cache-dir data_cache/frame_cache --val-interval 100 --val-batches 15 \
  --set data.val_batch_size=2 --set data.max_val_tuples=30 --set checkpoint_every=25 --set log_every=10 \
  --set image_log_every=200 --set "data.train_scans=$scans" "${@:2}"
