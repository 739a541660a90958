#!/usr/bin/env bash
# Checkpoint selection of a finished run on the validation scans (never the test scans).
# Candidates, each exported in float16 as the package ships its weights:
#   NAME_last   the last snapshot (or last.ckpt when the run kept none)
#   NAME_lastN  the weight mean of the last N snapshots
#   NAME_all    the weight mean of all snapshots
# Each is scored like the held-out report (scripts/eval_heldout.sh: default keyframes, 4 cm TSDF to 5 m,
# DoubleTake-style mesh scoring) on all scans under the VAL roots together, and one table is printed;
# BASE=WEIGHTS adds the model the run started from (e.g. the shipped one) as NAME_base, scored the same way.
# Usage: bash scripts/select_snapshots.sh RUN_DIR NAME [N]
#   -> runs/w/NAME_*.safetensors, runs/eval/NAME_*_val
#   (env: VAL="data_cache/synth_val data_cache/synth_val2", BASE=)
set -euo pipefail
cd "$(dirname "$0")/.."
RUN=$1
NAME=$2
N=${3:-5}
SIMPLERECON=${SIMPLERECON:-.venv/bin/simplerecon}
PY=${PY:-.venv/bin/python}
mapfile -t snaps < <(ls "$RUN"/checkpoints/snapshot-*.ckpt 2>/dev/null | sort)
if [ ${#snaps[@]} -eq 0 ]; then snaps=("$RUN/checkpoints/last.ckpt"); fi
echo "snapshots (${#snaps[@]}): ${snaps[*]}"
list=$(mktemp --suffix=.txt)
trap 'rm -f "$list"' EXIT
for root in ${VAL:-data_cache/synth_val data_cache/synth_val2}; do realpath "$root" >> "$list"; done
mkdir -p runs/w runs/eval
declare -A members=([last]="${snaps[-1]}" [last$N]="${snaps[*]: -$N}" [all]="${snaps[*]}")
rows=()
if [ -n "${BASE:-}" ]; then
  bash scripts/eval_heldout.sh "$BASE" "runs/eval/${NAME}_base_val" "$list" > /dev/null 2>&1
  rows+=("${NAME}_base=runs/eval/${NAME}_base_val")
fi
cands=(last "last$N")
if [ ${#snaps[@]} -gt "$N" ]; then cands+=(all); fi  # (with N or fewer snapshots, all = the last N)
for c in "${cands[@]}"; do
  # shellcheck disable=SC2086  # the member list is split on purpose
  "$SIMPLERECON" train --export ${members[$c]} --to "runs/w/${NAME}_$c.safetensors" --half
  bash scripts/eval_heldout.sh "runs/w/${NAME}_$c.safetensors" "runs/eval/${NAME}_${c}_val" "$list" > /dev/null 2>&1
  rows+=("${NAME}_$c=runs/eval/${NAME}_${c}_val")
done
"$PY" scripts/heldout_table.py "${rows[@]}"
