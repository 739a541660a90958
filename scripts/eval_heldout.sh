#!/usr/bin/env bash
# Held-out evaluation of a model on the synthetic test scans (never trained on): depth metrics on the
# default keyframes and mesh metrics after 4 cm TSDF fusion with the DoubleTake protocol (GT mesh culled
# to the volume the scan's GT depth observed, so unvisited parts of the room do not count).
# Usage: bash scripts/eval_heldout.sh WEIGHTS OUT [SCANS_ROOT]   -> OUT/scores.json, OUT/summary.txt
set -euo pipefail
cd "$(dirname "$0")/.."
WEIGHTS=$1
OUT=$2
ROOT=${3:-data_cache/synth_test}
SIMPLERECON=${SIMPLERECON:-.venv/bin/simplerecon}
export OMP_WAIT_POLICY=PASSIVE
"$SIMPLERECON" reconstruct "$ROOT" --weights "$WEIGHTS" --out "$OUT" --mesh-protocol doubletake \
  --threads "${THREADS:-2}" --no-resume
cat "$OUT/summary.txt"
