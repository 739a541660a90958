#!/usr/bin/env bash
# Paper ablation on a CPU budget: metadata (MLP) feature volume vs dot-product cost volume, same lite network,
# data, seed, schedule and number of steps; the two runs share the machine (1 thread each) so they get the
# same compute. Re-running with more STEPS resumes both from their last.ckpt.
# Stop both gracefully (SIGTERM to each main process only; its DataLoader workers share the command line
# and would die first): for r in mlp dot; do pkill -TERM -o -f "out ${OUT:-runs/ablation}_$r "; done
# Usage: bash scripts/ablation_cpu.sh [STEPS]   -> ${OUT}_{mlp,dot}
#   (env: OUT=runs/ablation, NSCENES=97, SCENES_FROM=0 (first training scene, synth_<SCENES_FROM>),
#    LR_STEPS=100000 (lr x0.1 at these steps), VAL=data_cache/synth_val)
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${1:-500}
SIMPLERECON=${SIMPLERECON:-.venv/bin/simplerecon}
OUT=${OUT:-runs/ablation}
FROM=${SCENES_FROM:-0}
scans=$(python3 -c "import json; print(json.dumps(['synth_%05d' % i for i in range($FROM, $FROM + ${NSCENES:-97})]))")
export OMP_WAIT_POLICY=PASSIVE
run() {  # $1 = name, $2 = volume
  nice -n "${NICE:-10}" "$SIMPLERECON" train --data data_cache/synth_train --val-data "${VAL:-data_cache/synth_val}" \
    --preset lite --out "${OUT}_$1" --steps "$STEPS" --lr 2e-4 --lr-steps "${LR_STEPS:-100000}" --batch-size 2 \
    --threads 1 --num-workers 1 --cache-dir data_cache/frame_cache --val-interval 100 --val-batches 15 \
    --seed 0 --set data.val_batch_size=2 --set data.max_val_tuples=30 --set checkpoint_every=25 \
    --set log_every=10 --set image_log_every=1000 --set "model.model_overrides.volume=\"$2\"" \
    --set "data.train_scans=$scans" >> "${OUT}_$1.log" 2>&1
}
mkdir -p "$(dirname "$OUT")"
run mlp mlp & p1=$!
run dot dot_product & p2=$!
wait $p1 $p2
