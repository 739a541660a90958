"""Per-keyframe depth latency on the CPU runtimes: PyTorch (fast path) vs onnxruntime vs OpenVINO, same run.

Every row is one ``predict`` call on the same 8-view tuple of a synthetic scan rendered at the model's size
(input preparation included, as the pipeline calls it): PyTorch's fast path in float32 (the baseline of the
ratios), optionally its straightforward path, PyTorch bf16 autocast, the ONNX export
(``simplerecon export``, the straightforward graph) on onnxruntime and on OpenVINO (float32, and bf16 where
the CPU has avx512_bf16 / AMX). Runtimes take turns (one call each per round, after a warm-up call), so a
burst of load from other jobs hits all of them; the table gives the median wall time and the median process
CPU time (all threads) per call, the ratio to PyTorch, and max / mean |Δ log depth| against PyTorch fp32.
Exports are kept in ``simplerecon.model.runtimes.export_cache_dir()`` (reruns skip them).

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/runtime_speed.py [--threads 2] [--repeats 7]
        [--models lite,lite@512x384,hero] [--straightforward] [--markdown]

Models: ``lite`` = the shipped weights at their 256x192; ``lite@512x384`` = the same weights at 512x384;
``hero`` = the official hero architecture at 512x384 with the official-layout fixture weights
(tests/fixtures; latency only: random weights make its accuracy column meaningless).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch: busy-waiting threads are 10-30x slower under load

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from simplerecon import load_scan
from simplerecon.core.tables import format_table
from simplerecon.data.synthetic import generate_scan
from simplerecon.model import load_model, runtimes
from simplerecon.pipeline.weights import load_pipeline_model

ROOT = Path(__file__).resolve().parents[1]
REF, SOURCES = 8, [0, 2, 4, 6, 10, 12, 14]


def cpu_info() -> tuple[str, set[str]]:
    """CPU model name and flags from /proc/cpuinfo."""
    name, flags = "unknown CPU", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and name == "unknown CPU":
                name = line.split(":", 1)[1].strip()
            elif line.startswith("flags") and not flags:
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return name, flags


def build(name: str):
    """The torch model of a ``--models`` entry."""
    if name == "hero":
        sys.path.insert(0, str(ROOT / "tests" / "model"))
        from fixture_weights import load_fixture, official_state_dict  # the official-layout fixture

        return load_model(official_state_dict(load_fixture()["weights"]))
    base, _, size = name.partition("@")
    if base != "lite":
        raise SystemExit(f"unknown model {name!r}: use lite, lite@WxH or hero")
    model = load_pipeline_model(None)
    if size:
        w, h = (int(v) for v in size.split("x"))
        model.set_image_size(w, h)
    return model


def tuple_frames(model, tmp: Path):
    """(ref image, K, pose), sources: a synthetic scan rendered at the model's size."""
    w, h = model.image_size
    scan = load_scan(generate_scan(tmp / f"{w}x{h}", seed=3, n_frames=16, width=w, height=h))
    fr = []
    for i in [REF, *SOURCES]:
        img, K = scan.frames[i].load_color()
        fr.append((img, K, scan.frames[i].world_T_cam))
    return fr


def predictor(model, frames, **kw):
    ref, srcs = frames[0], frames[1:]
    args = (ref[0], ref[1], ref[2], [s[0] for s in srcs], np.stack([s[1] for s in srcs]), [s[2] for s in srcs])
    return lambda: model.predict(*args, **kw).depth


def runtimes_for(model, threads: int, flags: set[str], straightforward: bool) -> dict:
    """name -> (callable model, predict kwargs, setup seconds) for every runtime that is installed."""
    out = {"PyTorch fast fp32": (model, {}, 0.0)}
    if straightforward:
        out["PyTorch straightforward fp32"] = (model, {"fast": False}, 0.0)
    bf16_cpu = "avx512_bf16" in flags or "amx_bf16" in flags
    if bf16_cpu:
        out["PyTorch fast bf16"] = (model, {"precision": "bf16"}, 0.0)
    path = runtimes.cached_export_path(model)
    t0 = time.perf_counter()
    runtimes.with_runtime(model, "onnxruntime", threads)  # exports once
    export_s = time.perf_counter() - t0
    print(
        f"  {model.config.name} {model.image_size}: ONNX export {path} ({export_s:.1f} s incl. load)", file=sys.stderr
    )
    t0 = time.perf_counter()
    out["onnxruntime fp32"] = (runtimes.OnnxDepthModel(path, threads=threads), {}, time.perf_counter() - t0)
    try:
        import openvino  # noqa: F401  (optional: rows only when installed)
    except ImportError:
        print("  openvino not installed: no OpenVINO rows", file=sys.stderr)
        return out
    for prec in ("f32", "bf16") if bf16_cpu else ("f32",):
        t0 = time.perf_counter()
        ov = runtimes.OpenVinoDepthModel(path, threads=threads, inference_precision=prec)
        out[f"OpenVINO {prec.replace('f32', 'fp32')}"] = (ov, {}, time.perf_counter() - t0)
    return out


def measure(name: str, threads: int, repeats: int, flags: set[str], straightforward: bool, tmp: Path) -> list[dict]:
    model = build(name)
    frames = tuple_frames(model, tmp)
    rts = runtimes_for(model, threads, flags, straightforward)
    calls = {k: predictor(m, frames, **kw) for k, (m, kw, _) in rts.items()}
    with torch.inference_mode():
        ref = calls["PyTorch fast fp32"]().double().log()
        err = {}
        for k, f in calls.items():  # warm-up call, and the accuracy of each runtime
            d = (f().double().log() - ref).abs()
            err[k] = (float(d.max()), float(d.mean()))
        wall = {k: [] for k in calls}
        cpu = {k: [] for k in calls}
        for _ in range(repeats):
            for k, f in calls.items():
                t0, c0 = time.perf_counter(), time.process_time()
                f()
                wall[k].append(time.perf_counter() - t0)
                cpu[k].append(time.process_time() - c0)
    base = float(np.median(wall["PyTorch fast fp32"]))
    w, h = model.image_size
    rows = []
    for k in calls:
        med = float(np.median(wall[k]))
        rows.append(
            {
                "model": f"{name} ({model.config.name}, {w}x{h})",
                "runtime": k,
                "latency_ms": f"{1000 * med:.0f}",
                "cpu_ms": f"{1000 * float(np.median(cpu[k])):.0f}",
                "speedup": f"{base / med:.2f}x",
                "setup_s": f"{rts[k][2]:.1f}" if rts[k][2] else "-",
                "max_dlog": f"{err[k][0]:.1e}",
                "mean_dlog": f"{err[k][1]:.1e}",
            }
        )
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2, help="threads of every runtime (default 2)")
    ap.add_argument("--repeats", type=int, default=7, help="rounds (one call per runtime each; default 7)")
    ap.add_argument("--models", default="lite,lite@512x384", help="comma-separated: lite, lite@WxH, hero")
    ap.add_argument("--straightforward", action="store_true", help="also time PyTorch's straightforward path")
    ap.add_argument("--markdown", action="store_true", help="print a Markdown table")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    name, flags = cpu_info()
    load_before = os.getloadavg()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for m in args.models.split(","):
            rows += measure(m.strip(), args.threads, args.repeats, flags, args.straightforward, Path(tmp))
    load_after = os.getloadavg()
    bf = [f for f in ("avx512_bf16", "amx_bf16", "amx_tile") if f in flags]
    print(
        f"\nPer-keyframe predict latency, 8 views, batch 1; {name}, {os.cpu_count()} logical CPUs "
        f"(bf16 units: {', '.join(bf) or 'none'}), {args.threads} threads per runtime, median of {args.repeats} "
        f"interleaved rounds; torch {torch.__version__}; load average (1/5/15 min) before "
        f"{'/'.join(f'{x:.1f}' for x in load_before)}, after {'/'.join(f'{x:.1f}' for x in load_after)}\n"
    )
    titles = {
        "latency_ms": "latency (ms)",
        "cpu_ms": "CPU ms (all threads)",
        "speedup": "vs PyTorch fast fp32",
        "setup_s": "session setup (s)",
        "max_dlog": "max |Δ log depth|",
        "mean_dlog": "mean |Δ log depth|",
    }
    print(format_table(rows, markdown=args.markdown, titles=titles))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
