#!/usr/bin/env bash
# One short training burst on one GPU machine (an H100 with 16 CPU cores, no network): synthetic scans
# rendered on the CPU cores, then the `lite` model fine-tuned on CUDA from the shipped weights, then the
# checkpoint exported, all inside one time limit. Installs nothing from the network: run it from the
# repository root with the project's environment present (.venv, PYTHON=/path/to/python, or a python3 that
# has the packages; wheels in .whl/ are installed into $BURST_WORK/site first, as the device notes describe).
#
#   bash scripts/gpu_burst.sh                 # the GPU burst; shippable files in $OUT (default ./burst_out)
#   BURST_DRY=1 bash scripts/gpu_burst.sh     # (or --dry-run) every phase on tiny budgets on the CPU, ~2 min
#
# Phases (each logs its elapsed time to $OUT/burst.log):
#   0. preflight: python, the CUDA GPU (none: says so, exit 3), the packages (missing: named, exit 4)
#   1. synth: the validation scans first (seeds 2000-2002 = synth_val of docs/training.md), then training
#      scans from seed 600 up (seeds 0-599 trained the shipped model; 1000-1009 are the held-out test scans,
#      2000-2009 validation: a lane never reaches 1000), one `simplerecon synth --scenes 1` process per scan
#      in LANES parallel lanes with interleaved seeds, until SYNTH_SECONDS are spent. Seed FIRST_SEED + k is
#      rendered as kind k mod n of SYNTH_KINDS (the kinds of the shipped model's last stage and the large
#      rooms: synth's --style wide, --paths varied and --rooms large, "-" joins them, "base" is none). A scan still being
#      rendered then is stopped and removed (its <scene>.txt completion marker is missing); finished scans
#      are kept. Meanwhile the starting weights are validated on the validation scans (the step-0 row).
#   2. train: `simplerecon train --init-weights default.safetensors --max-minutes M` on CUDA (mixed
#      precision: the trainer's "auto" is 16-mixed on GPU), M = TRAIN_MINUTES or less, so that the whole
#      script ends within TOTAL_SECONDS. The time budget ends the run after the step at which it is spent:
#      last.ckpt is written there and it validates once more. A CUDA out-of-memory error retries once at
#      half the batch.
#   3. export + report: last.ckpt -> $OUT/model_fp16.safetensors (`train --export ... --half`), the TensorBoard
#      scalars -> $OUT/val_curve.csv, $OUT/results.txt (phases, steps, time per step, validation at the
#      start / best / end).
#
# Time: the device tool runs one command for at most 10 minutes, so the defaults fit 9.5 minutes
# (TOTAL_SECONDS=570: synth 150 s, training about 5.5 min, the rest setup, export and report). Where one
# command may run longer: TOTAL_SECONDS=750 SYNTH_SECONDS=180 TRAIN_MINUTES=9.
#
# $OUT gets only what the device tool can ship back (at most 8 files of at most 16 MiB, 64 MiB in all):
# results.txt, burst.log, train.log, val_curve.csv, config.json and the float16 model (22 MB, so split into
# model_fp16.safetensors.part00, .part01 of SPLIT_MIB=15 MiB: `cat model_fp16.safetensors.part* >
# model_fp16.safetensors`; SPLIT_MIB=0 keeps it whole). The checkpoints (last.ckpt, best.ckpt: about 130 MB
# with the optimiser state) and TensorBoard logs stay in the run folder $BURST_WORK/run; KEEP_CKPT=1 copies
# last.ckpt into $OUT too (where nothing limits what comes back).
#
# Environment (GPU defaults; the dry run's in brackets): OUT (burst_out), BURST_WORK (/tmp/simplerecon_burst:
# scans, frame cache, run folder; emptied first), PYTHON, NICE (0 [15]), TOTAL_SECONDS (570 [240]),
# SYNTH_SECONDS (150 [75]), TRAIN_MINUTES (10 [2]), LANES (15 [2]), FRAMES (80 [32]), SYNTH_SIZE (256x192
# [64x48]), NVAL (3 [1]), FIRST_SEED (600), BATCH (16 [1]), WORKERS (12 [1]), THREADS (2 [2]), LR (5e-5),
# STEPS (100000 [3]), VAL_INTERVAL (200 [1]), PRECISION (auto), TRAIN_DATA / VAL_DATA (folders of scans to
# use instead of rendering them), KEEP_CKPT (0), SPLIT_MIB (15), WHEELS (.whl), SYNTH_KINDS ("wide varied wide
# varied large-wide large-varied").
# Exit code: 0 when every phase passed; 1 a phase failed (results.txt says which); 2 a bad SYNTH_KINDS (nothing written); 3 no GPU;
# 4 missing packages.
set -uo pipefail
cd "$(dirname "$0")/.."
T0=$SECONDS

DRY=${BURST_DRY:-0}
[[ "${1:-}" == "--dry-run" ]] && DRY=1
if [[ "$DRY" == 1 ]]; then
  # the whole pipeline on this CPU: 2 training scans and 1 validation scan of 32 frames (about the fewest
  # that give training tuples of 8 views; up to 32 render in the synth process itself, no worker process),
  # 3 steps at batch 1 and 64x64 input, validated after every step
  : "${NICE:=15}" "${TOTAL_SECONDS:=240}" "${SYNTH_SECONDS:=75}" "${TRAIN_MINUTES:=2}" "${LANES:=2}"
  : "${FRAMES:=32}" "${SYNTH_SIZE:=64x48}" "${NVAL:=1}" "${MAX_TRAIN_SCANS:=2}" "${BATCH:=1}" "${WORKERS:=1}"
  : "${STEPS:=3}" "${VAL_INTERVAL:=1}" "${IMAGE_SIZE:=64x64}" "${ACCEL:=cpu}" "${CKPT_EVERY:=1000}"
  : "${LOG_EVERY:=1}" "${VAL_BS:=1}" "${VAL_BATCHES:=2}"
else
  # 15 render lanes: one scan per process and core, one core left for this shell, the system and the
  # validation of the starting weights.
  # Batch 16: the official SimpleRecon batch per process, far inside 80 GB for `lite` at 256x192 with 8 views
  # in 16-bit mixed precision, and the batch whose learning rates the published schedule uses.
  # 12 DataLoader workers: a tuple is 8 JPEG + 8 PNG decodes and a colour jitter (~20-30 ms of one core),
  # so 12 workers feed several hundred tuples/s, well over what one GPU trains on; that leaves 4 of the 16
  # cores for the main process (Lightning's loop, CUDA launches, pinned-memory copies; THREADS=2 torch
  # threads) and the system. (The validation loader's workers sleep while training runs.)
  # LR 5e-5 constant: the rate the later stages of the shipped model used (docs/training.md), now with 8x
  # the batch, so steadier steps at the same size: a fine-tune of a converged model, not a restart.
  : "${NICE:=0}" "${TOTAL_SECONDS:=570}" "${SYNTH_SECONDS:=150}" "${TRAIN_MINUTES:=10}" "${LANES:=15}"
  : "${FRAMES:=80}" "${SYNTH_SIZE:=256x192}" "${NVAL:=3}" "${MAX_TRAIN_SCANS:=400}" "${BATCH:=16}"
  : "${WORKERS:=12}" "${STEPS:=100000}" "${VAL_INTERVAL:=200}" "${IMAGE_SIZE:=256x192}" "${ACCEL:=gpu}"
  : "${CKPT_EVERY:=500}" "${LOG_EVERY:=10}" "${VAL_BS:=6}" "${VAL_BATCHES:=5}"
fi
: "${THREADS:=2}" "${LR:=5e-5}" "${PRECISION:=auto}" "${FIRST_SEED:=600}" "${KEEP_CKPT:=0}" "${SPLIT_MIB:=15}"
: "${WHEELS:=.whl}" "${TRAIN_DATA:=}" "${VAL_DATA:=}" "${SYNTH_KINDS:=wide varied wide varied large-wide large-varied}"
INIT_WEIGHTS=src/simplerecon/weights/default.safetensors
VAL_SEED=2000   # synth_val (2000-2002) of docs/training.md; synth_val2 is 2003-2009, synth_test 1000-1009
LAST_SEED=999   # training seeds stay below the held-out test seeds
SW=${SYNTH_SIZE%x*} SH=${SYNTH_SIZE#*x}
read -ra KINDS <<<"$SYNTH_KINDS"
kind_args() { # kind_args KIND: synth options of one kind of SYNTH_KINDS ("large-wide" -> --rooms large --style wide)
  local part
  for part in ${1//-/ }; do
    case $part in
      base) ;;
      wide) echo --style wide ;;
      varied) echo --paths varied ;;
      large) echo --rooms large ;;
      *) echo "gpu_burst: unknown kind '$part' in SYNTH_KINDS (base, wide, varied, large)" >&2; return 2 ;;
    esac
  done
}
for k in "${KINDS[@]}"; do kind_args "$k" >/dev/null || exit 2; done  # before anything is written

OUT_DIR=${OUT:-burst_out}
WORK=${BURST_WORK:-${TMPDIR:-/tmp}/simplerecon_burst}
RUN=$WORK/run
mkdir -p "$OUT_DIR" "$WORK"
# only what this script writes is removed (the device tool empties $OUT itself)
rm -f "$OUT_DIR"/{results.txt,burst.log,train.log,val_curve.csv,config.json,last.ckpt} "$OUT_DIR"/model_fp16.safetensors*
rm -rf "$WORK"/{train,val,run,cache,logs}
mkdir -p "$WORK/logs"
BLOG=$OUT_DIR/burst.log
SUMMARY=$WORK/logs/summary.txt
: >"$SUMMARY"
log() { printf '[%4d s] %s\n' $((SECONDS - T0)) "$*" | tee -a "$BLOG"; }
note() { printf '%s\n' "$*" >>"$SUMMARY"; log "$*"; }
left() { echo $((TOTAL_SECONDS - (SECONDS - T0))); }
FAILED=()
REPORTED=""
finish() { # finish EXIT_CODE: the total time, at the end of results.txt (the summary, if no report), then exit
  note "total: $((SECONDS - T0)) s of $TOTAL_SECONDS s allowed${FAILED[*]:+; failed: ${FAILED[*]}}"
  if [[ -n "$REPORTED" && -f "$OUT_DIR/results.txt" ]]; then # (the report holds the summary up to its run)
    tail -n +$((REPORTED + 1)) "$SUMMARY" >>"$OUT_DIR/results.txt"
  else
    cp "$SUMMARY" "$OUT_DIR/results.txt"
  fi
  exit "$1"
}

source scripts/find_python.sh  # (after the cd to the repository root)
export OMP_WAIT_POLICY=PASSIVE HF_HUB_OFFLINE=1 PYTHONUNBUFFERED=1 SIMPLERECON_PROGRESS=0
# the NVIDIA EGL vendor file of the device machines, for the OpenGL renderer of synth (moderngl + EGL)
egl=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
[[ -z "${__EGL_VENDOR_LIBRARY_FILENAMES:-}" && -f $egl ]] && export __EGL_VENDOR_LIBRARY_FILENAMES=$egl
py() { nice -n "$NICE" "$PY" "$@"; }
sr() { py -m simplerecon.cli "$@"; }

note "# simplerecon GPU burst, $(date -u +%Y-%m-%dT%H:%M:%SZ)$([[ $DRY == 1 ]] && echo ' -- dry run: CPU, tiny budgets')"
note "commit: $(git rev-parse --short HEAD 2>/dev/null || echo unknown)$(git diff --quiet 2>/dev/null || echo ' (+ local changes)')"

# ---------------------------------------------------------------- 0. preflight
t=$SECONDS
if compgen -G "$WHEELS/*.whl" >/dev/null; then
  log "installing the carried wheels of $WHEELS into $WORK/site"
  "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$WORK/site" \
    "$WHEELS"/*.whl 2>&1 | tail -5 | tee -a "$BLOG"
  export PYTHONPATH="$PYTHONPATH:$WORK/site"
fi
note "python: $PY ($("$PY" -c 'import sys; print(sys.version.split()[0])' 2>&1))"
if [[ "$DRY" != 1 ]]; then
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader 2>&1 | sed 's/^/gpu: /' | tee -a "$SUMMARY" "$BLOG"
  if ! gpu=$("$PY" -c "import torch, sys; ok = torch.cuda.is_available(); print(torch.cuda.get_device_name(0) if ok else 'none'); sys.exit(0 if ok else 1)" 2>&1); then
    note "no CUDA GPU is visible to torch ($(tail -1 <<<"$gpu")): nothing to train on here; BURST_DRY=1 runs the CPU dry run"
    finish 3
  fi
  note "torch sees: $gpu; $(nproc) CPU cores; /dev/shm free $(df -h --output=avail /dev/shm 2>/dev/null | tail -1 | tr -d ' ')"
fi
missing=$("$PY" - <<'EOF' 2>&1
import importlib, importlib.util
need = ["numpy", "scipy", "PIL", "trimesh", "skimage", "torch", "torchvision", "timm", "safetensors",
        "pytorch_lightning", "tensorboard", "tqdm"]
miss = [m for m in need if importlib.util.find_spec(m) is None]
if not any(importlib.util.find_spec(m) for m in ("moderngl", "open3d")):
    miss.append("moderngl or open3d (a renderer for synth)")
if not miss:
    for m in ("simplerecon.data.synthetic", "simplerecon.training.train"):
        try:
            importlib.import_module(m)
        except ImportError as e:
            miss.append(f"{getattr(e, 'name', None) or m} ({e})")
print(", ".join(miss))
EOF
)
if [[ -n "$missing" ]]; then
  note "missing Python packages: $missing (carry them as wheels in $WHEELS/, or set PYTHON)"
  finish 4
fi
[[ -f "$INIT_WEIGHTS" ]] || { note "$INIT_WEIGHTS not found"; finish 1; }
note "== preflight: $((SECONDS - t)) s"

# ---------------------------------------------------------------- 1. synthetic scans
t=$SECONDS
synth_deadline=$((SECONDS + SYNTH_SECONDS))
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 # one core per render process
synth_one() { # synth_one DIR SEED WORKERS [KIND]: one scan, stopped at the synth deadline
  local limit=$((synth_deadline - SECONDS))
  ((limit > 0)) || return 124
  # shellcheck disable=SC2046  # the kind's options are words
  timeout --signal=TERM --kill-after=5 "$limit" nice -n "$NICE" "$PY" -m simplerecon.cli synth "$1" --scenes 1 \
    --frames "$FRAMES" --seed "$2" --width "$SW" --height "$SH" --workers "$3" --quiet $(kind_args "${4:-base}")
}
complete_scans() { # complete_scans DIR: remove unfinished scans (no <scene>.txt marker), print the count of the rest
  local d n=0
  for d in "$1"/synth_*; do
    [[ -d "$d" ]] || continue
    if [[ -f "$d/$(basename "$d").txt" ]]; then n=$((n + 1)); else rm -rf "$d"; fi
  done
  echo "$n"
}
if [[ -n "$VAL_DATA" ]]; then
  VAL=$VAL_DATA
  log "validation scans: $VAL (given)"
else
  VAL=$WORK/val
  for ((k = 0; k < NVAL; k++)); do
    synth_one "$VAL" $((VAL_SEED + k)) $(((LANES + NVAL - 1) / NVAL)) >>"$WORK/logs/synth_val.log" 2>&1 &
  done
  wait
  nval=$(complete_scans "$VAL")
  if ((nval == 0)); then
    note "synth: no validation scan rendered in $((SECONDS - t)) s; its log ends:"
    tail -5 "$WORK/logs/synth_val.log" | tee -a "$BLOG" "$SUMMARY"
    FAILED+=(synth)
    finish 1
  fi
  note "validation scans: $nval (seeds $VAL_SEED-$((VAL_SEED + NVAL - 1)), $FRAMES frames, $SYNTH_SIZE) in $((SECONDS - t)) s"
fi
# the starting weights on the validation scans, while the training scans render (GPU; one core)
nice -n "$NICE" "$PY" scripts/burst_report.py baseline --weights "$INIT_WEIGHTS" --val "$VAL" --out "$WORK/logs/baseline.json" \
  --accelerator "$ACCEL" --image-size "$IMAGE_SIZE" --val-batch-size "$VAL_BS" --batches "$VAL_BATCHES" \
  --max-tuples 30 --workers 1 --threads 1 >"$WORK/logs/baseline.log" 2>&1 &
baseline_pid=$!
if [[ -n "$TRAIN_DATA" ]]; then
  DATA=$TRAIN_DATA
  ntrain=$(find "$DATA" -mindepth 1 -maxdepth 1 -type d | wc -l)
  note "synth: skipped, training scans given: $DATA ($ntrain folders)"
else
  DATA=$WORK/train
  n_lane=$(((MAX_TRAIN_SCANS + LANES - 1) / LANES))
  for ((j = 0; j < LANES; j++)); do
    (
      for ((i = 0; i < n_lane; i++)); do
        seed=$((FIRST_SEED + j + i * LANES))
        ((seed <= LAST_SEED && seed < FIRST_SEED + MAX_TRAIN_SCANS)) || break
        ((synth_deadline - SECONDS >= 3)) || break
        synth_one "$DATA" "$seed" 1 "${KINDS[$(((seed - FIRST_SEED) % ${#KINDS[@]}))]}" || true
      done
    ) >>"$WORK/logs/synth_lane$j.log" 2>&1 &
  done
  wait_for_lanes() { local p; for p in $(jobs -p); do [[ "$p" == "$baseline_pid" ]] || wait "$p"; done; }
  wait_for_lanes
  ntrain=$(complete_scans "$DATA")
  seeds=$(find "$DATA" -mindepth 1 -maxdepth 1 -name 'synth_*' -printf '%f\n' | sed 's/synth_0*//' | sort -n)
  note "synth: $ntrain training scans in $((SECONDS - t)) s ($LANES lanes, $FRAMES frames, $SYNTH_SIZE, kinds $SYNTH_KINDS; seeds $(head -1 <<<"$seeds")-$(tail -1 <<<"$seeds"))"
fi
unset OMP_NUM_THREADS OPENBLAS_NUM_THREADS MKL_NUM_THREADS
if ((ntrain == 0)); then
  note "synth: no training scan finished; a lane's log ends:"
  tail -5 "$WORK/logs/synth_lane0.log" | tee -a "$BLOG" "$SUMMARY"
  FAILED+=(synth)
  kill "$baseline_pid" 2>/dev/null
  finish 1
fi
note "== synth: $((SECONDS - t)) s"

# ---------------------------------------------------------------- 2. training
t=$SECONDS
wait "$baseline_pid" && log "starting weights validated: $(tr -d '\n ' <"$WORK/logs/baseline.json" | cut -c1-300)" ||
  log "validation of the starting weights failed (ignored); its log ends: $(tail -2 "$WORK/logs/baseline.log")"
RESERVE=$([[ $DRY == 1 ]] && echo 45 || echo 60) # export, report, the final validation and the loader's teardown
train_run() { # train_run BATCH: one training call, fresh, within the time left
  local budget=$(($(left) - RESERVE)) minutes
  ((budget > TRAIN_MINUTES * 60)) && budget=$((TRAIN_MINUTES * 60))
  if ((budget < 20)); then
    log "train: only $budget s left for training; skipped"
    return 124
  fi
  minutes=$(awk -v s="$budget" 'BEGIN { printf "%.3f", s / 60 }')
  log "train: batch $1, $WORKERS workers, --max-minutes $minutes, hard limit $((budget + RESERVE - 25)) s"
  local prec=()
  [[ "$PRECISION" != auto ]] && prec=(--precision "$PRECISION")
  timeout --signal=TERM --kill-after=15 $((budget + RESERVE - 25)) nice -n "$NICE" "$PY" -m simplerecon.cli train \
    --data "$DATA" --val-data "$VAL" --preset lite --out "$RUN" --fresh --init-weights "$INIT_WEIGHTS" \
    --max-minutes "$minutes" --steps "$STEPS" --lr "$LR" --lr-steps 100000000 --batch-size "$1" \
    --num-workers "$WORKERS" --threads "$THREADS" --accelerator "$ACCEL" --devices 1 "${prec[@]}" \
    --image-size "$IMAGE_SIZE" --cache-dir "$WORK/cache" --val-interval "$VAL_INTERVAL" \
    --val-batches "$VAL_BATCHES" --set data.val_batch_size="$VAL_BS" --set data.max_val_tuples=30 \
    --set checkpoint_every="$CKPT_EVERY" --set log_every="$LOG_EVERY" --set image_log_every=0 --quiet \
    >>"$OUT_DIR/train.log" 2>&1
}
train_rc=0
train_run "$BATCH" || train_rc=$?
if ((train_rc != 0 && train_rc != 143 && BATCH > 1)) && grep -qi "out of memory" "$OUT_DIR/train.log"; then
  BATCH=$((BATCH / 2))
  log "train: CUDA out of memory; again at batch $BATCH"
  train_rc=0
  train_run "$BATCH" || train_rc=$?
fi
note "train: exit $train_rc after $((SECONDS - t)) s (batch $BATCH, $WORKERS workers, precision $PRECISION, lr $LR, $ntrain scans)"
((train_rc == 0 || train_rc == 143)) || FAILED+=("train (exit $train_rc)")
note "== train: $((SECONDS - t)) s"

# ---------------------------------------------------------------- 3. export and report
t=$SECONDS
CKPT=$RUN/checkpoints/last.ckpt
if [[ -f "$CKPT" ]]; then
  if sr train --export "$CKPT" --to "$OUT_DIR/model_fp16.safetensors" --half >>"$BLOG" 2>&1; then
    size=$(stat -c %s "$OUT_DIR/model_fp16.safetensors")
    note "exported: model_fp16.safetensors ($size bytes, sha256 $(sha256sum "$OUT_DIR/model_fp16.safetensors" | cut -c1-16)...)"
    if ((SPLIT_MIB > 0 && size > SPLIT_MIB * 1048576)); then
      split -b "${SPLIT_MIB}m" -d -a 2 "$OUT_DIR/model_fp16.safetensors" "$OUT_DIR/model_fp16.safetensors.part"
      rm "$OUT_DIR/model_fp16.safetensors"
      note "split into $(ls "$OUT_DIR"/model_fp16.safetensors.part* | wc -l) parts of <= $SPLIT_MIB MiB: cat model_fp16.safetensors.part* > model_fp16.safetensors"
    fi
  else
    FAILED+=(export)
    log "export failed"
  fi
  [[ "$KEEP_CKPT" == 1 ]] && cp "$CKPT" "$OUT_DIR/last.ckpt"
  note "checkpoints: $RUN/checkpoints/ ($(du -sh "$RUN/checkpoints" | cut -f1); not in \$OUT unless KEEP_CKPT=1)"
else
  FAILED+=("export (no last.ckpt)")
  note "no $CKPT: nothing to export"
fi
[[ -f "$RUN/config.json" ]] && cp "$RUN/config.json" "$OUT_DIR/config.json"
REPORTED=$(wc -l <"$SUMMARY")
py scripts/burst_report.py report --run "$RUN" --out "$OUT_DIR" --baseline "$WORK/logs/baseline.json" \
  --summary "$SUMMARY" --train-log "$OUT_DIR/train.log" --train-rc "$train_rc" --batch "$BATCH" >>"$BLOG" 2>&1 ||
  { FAILED+=(report); log "report failed"; }
note "== export + report: $((SECONDS - t)) s"
((${#FAILED[@]} == 0)) && finish 0
finish 1
