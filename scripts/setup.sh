#!/usr/bin/env bash
# One-shot set-up on a fresh Debian/Ubuntu machine: system libraries, a virtual environment in .venv,
# PyTorch and the package with all extras. Safe to re-run (skips what is already there).
set -euo pipefail
cd "$(dirname "$0")/.."
start=$SECONDS
say() { echo "setup [$((SECONDS - start)) s]: $*"; }
say "about 4 minutes and 8.5 GB on a fresh machine (PyTorch's CUDA build brings 3 GB of CUDA libraries, unused on a CPU)"
if command -v apt-get >/dev/null 2>&1; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null 2>&1 && SUDO="sudo"
  need=""
  for p in libusb-1.0-0 libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri libgomp1; do dpkg -s "$p" >/dev/null 2>&1 || need="$need $p"; done
  if [ -n "$need" ]; then
    say "apt: installing system libraries:$need"
    $SUDO apt-get install -y -qq $need >/dev/null 2>&1 || { $SUDO apt-get update -qq && $SUDO apt-get install -y -qq $need; }
  fi
  # optional: headless Chromium (Debian's package) for the browser test of report.html; the test skips without it
  if ! command -v chromium >/dev/null 2>&1 && ! command -v chromium-browser >/dev/null 2>&1; then
    say "apt: installing chromium (optional: the browser test of report.html)"
    $SUDO apt-get install -y -qq chromium >/dev/null 2>&1 || { $SUDO apt-get update -qq >/dev/null 2>&1 && $SUDO apt-get install -y -qq chromium >/dev/null 2>&1; } || echo "setup: chromium not installed; the report's browser test will be skipped"
  fi
  # optional: a C compiler builds the fused CPU cost-volume kernel (without one, PyTorch ops are used)
  if ! command -v cc >/dev/null 2>&1; then
    say "apt: installing gcc (optional: the fused CPU kernels)"
    $SUDO apt-get install -y -qq gcc libc6-dev >/dev/null 2>&1 || echo "setup: no C compiler installed; the dot-product CPU kernel falls back to PyTorch"
  fi
fi
# PyTorch's CUDA build takes ~5.5 GB in .venv; say so up front instead of failing mid-install with ENOSPC.
free_kb=$(df -Pk . | awk 'NR==2 {print $4}')
if [ -n "$free_kb" ] && [ "$free_kb" -lt 8000000 ] && ! [ -x .venv/bin/python ]; then
  echo "setup: only $((free_kb / 1024)) MB free on $(df -P . | awk 'NR==2 {print $6}'); the install needs about 8 GB" >&2
fi
export PIP_NO_CACHE_DIR=1  # the wheel cache would double the disk used by torch
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || { say "creating .venv"; "$PY" -m venv .venv; }
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
if ! .venv/bin/python -c "import torch, torchvision" 2>/dev/null; then
  say "pip: installing PyTorch 2.14.1 (about 3 minutes, 5.5 GB)"
  .venv/bin/pip install -q torch==2.14.1 torchvision==0.29.1
fi
say "pip: installing simplerecon with all extras into .venv"
.venv/bin/pip install -q -e ".[all]"
say "done: activate with 'source .venv/bin/activate' (or call .venv/bin/simplerecon)"
