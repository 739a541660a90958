#!/usr/bin/env bash
# GPU checks in one run (under 8 minutes on one H100/H200): the CUDA tests, the depth-network latency on CUDA
# and the fusion benchmark on CUDA. Installs nothing (the device has no network): run it from the repository
# root with the project's environment present (.venv, or PYTHON=/path/to/python).
#
#   scripts/device_check.sh                  # results in runs/device_check/results.txt
#   OUT=/some/dir scripts/device_check.sh    # results in $OUT/results.txt
#
# Steps (each with its own time limit; a failed or timed-out step is recorded and the next one runs):
#   1. pytest -m cuda: fast path == straightforward on CUDA, CUDA vs CPU predict, fp16 / bf16 accuracy,
#      TSDF on CUDA vs the CPU result (tests/model/test_export.py; measured values printed with -s)
#   2. benchmarks/depth_latency.py --device cuda (hero and dot_product at 512x384: straightforward, fast,
#      fp16, bf16, streaming)
#   3. benchmarks/fusion_speed.py --device cuda (torch sparse TSDF on CUDA vs Open3D / dense on the CPU)
# Exit code: 0 when every step passed, 1 otherwise.
set -euo pipefail

cd "$(dirname "$0")/.."
OUT_DIR="${OUT:-runs/device_check}"
mkdir -p "$OUT_DIR"
RESULTS="$OUT_DIR/results.txt"
source scripts/find_python.sh  # (after the cd to the repository root)
export OMP_WAIT_POLICY=PASSIVE HF_HUB_OFFLINE=1 PYTHONUNBUFFERED=1

: >"$RESULTS"
log() { printf '%s\n' "$*" | tee -a "$RESULTS"; }

log "# simplerecon device check, $(date -u +%Y-%m-%dT%H:%M:%SZ)"
log "commit: $(git rev-parse --short HEAD 2>/dev/null || echo unknown)$(git diff --quiet 2>/dev/null || echo ' (+ local changes)')"
log "python: $PY"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader 2>&1 | sed 's/^/gpu: /' | tee -a "$RESULTS" || true
"$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, 'available', torch.cuda.is_available())" \
  2>&1 | tee -a "$RESULTS"

FAILED=()
step() { # step NAME LIMIT_S COMMAND...
  local name="$1" limit="$2"
  shift 2
  log ""
  log "## $name (limit ${limit} s): $*"
  local t0=$SECONDS rc=0
  timeout --signal=INT --kill-after=15 "$limit" "$@" 2>&1 | tee -a "$RESULTS" || rc=${PIPESTATUS[0]}
  log "-- $name: exit $rc after $((SECONDS - t0)) s"
  if [[ $rc -ne 0 ]]; then FAILED+=("$name (exit $rc)"); fi
}

step "CUDA tests" 150 "$PY" -m pytest -q -p no:cacheprovider -m cuda -s -rs tests/model/test_export.py
step "depth latency on CUDA" 200 "$PY" benchmarks/depth_latency.py --device cuda --repeats 5
step "fusion speed on CUDA" 110 "$PY" benchmarks/fusion_speed.py --device cuda --frames 12 --repeats 2

log ""
if [[ ${#FAILED[@]} -eq 0 ]]; then
  log "ALL STEPS PASSED"
  exit 0
fi
log "FAILED: ${FAILED[*]}"
exit 1
