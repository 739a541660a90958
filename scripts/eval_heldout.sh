#!/usr/bin/env bash
# Held-out evaluation of a model on the synthetic test scans (never trained on): depth metrics on the
# default keyframes and mesh metrics after 4 cm TSDF fusion with the DoubleTake protocol (GT mesh culled
# to the volume the scan's GT depth observed, so unvisited parts of the room do not count).
# Depth is fused up to MAX_DEPTH (default 5 m, the model's depth range): the synthetic rooms are 3-8 m
# wide, and with the official ScanNet cut of 3 m even fused GT depth scores only F 0.79 on synth_test
# (`--depth-source gt`; 0.95 at 5 m), because far walls are observed but never fused.
# RESUME= (empty) re-fuses and re-scores the depth maps already in OUT instead of predicting again.
# Usage: bash scripts/eval_heldout.sh WEIGHTS OUT [SCANS_ROOT [EXTRA reconstruct ARGS]]
#   -> OUT/scores.json, OUT/summary.txt   (env: MAX_DEPTH=5, THREADS=2, RESUME=--no-resume)
set -euo pipefail
cd "$(dirname "$0")/.."
WEIGHTS=$1
OUT=$2
ROOT=${3:-data_cache/synth_test}
SIMPLERECON=${SIMPLERECON:-.venv/bin/simplerecon}
export OMP_WAIT_POLICY=PASSIVE
"$SIMPLERECON" reconstruct "$ROOT" --weights "$WEIGHTS" --out "$OUT" --mesh-protocol doubletake \
  --threads "${THREADS:-2}" --max-depth "${MAX_DEPTH:-5}" ${RESUME---no-resume} "${@:4}"
cat "$OUT/summary.txt"
