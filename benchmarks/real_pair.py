"""Depth accuracy on a real photograph pair: the Middlebury 2014 Motorcycle stereo pair of scikit-image.

Rows: the shipped model (``load_pipeline_model()``), any ``--weights PATH`` (repeatable: checkpoint
files, published weights names or presets), and OpenCV StereoSGBM at the network's input size (the
same pixels the network sees) and at the photograph's resolution. The pair is centre-cropped to the
shipped model's aspect ratio (741 x 500 -> 667 x 500 for 4:3) so that no row is stretched; every
depth map is nearest-upsampled to that ground-truth grid and scored on the same pixels: valid GT
inside the shipped model's depth range (``simplerecon.evaluation.real_pair``). SGBM's pixels without
a disparity are filled from the nearest valid pixel of their row; "valid px %" is the share of
scored pixels the method itself gave a depth for (before filling). Seconds: median of ``--repeats``
runs after one warm-up run (CPU, ``--threads`` threads).

    nice -n 15 .venv/bin/python benchmarks/real_pair.py
    nice -n 15 .venv/bin/python benchmarks/real_pair.py --weights path/to/model.safetensors --weights hero
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from simplerecon.core.tables import format_table
from simplerecon.evaluation.real_pair import (
    StereoPair,
    crop_to_aspect,
    motorcycle_pair,
    pair_metrics,
    predict_pair_depth,
    sgbm_depth,
)
from simplerecon.pipeline.weights import load_pipeline_model

COLUMNS = ("method", "abs_rel", "sq_rel", "rmse", "a5", "a10", "a25", "valid_pct", "seconds")
TITLES = {
    "rmse": "rmse (m)",
    "a5": "δ<1.05 %",
    "a10": "δ<1.10 %",
    "a25": "δ<1.25 %",
    "valid_pct": "valid px %",
    "seconds": "seconds",
}


def _timed(fn: Callable[[], Any], repeats: int) -> tuple[Any, float]:
    """(result of the last call, median seconds of ``repeats`` calls after one warm-up call)."""
    fn()
    times, out = [], None
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, statistics.median(times)


def _row(method: str, depth_hw: np.ndarray, raw_hw: np.ndarray, pair: StereoPair, rng, seconds: float) -> dict:
    """One table row: metrics of ``depth_hw`` and the valid share of ``raw_hw`` on the scored GT pixels."""
    m = pair_metrics(depth_hw, pair.gt_depth_hw, rng)
    valid = pair_metrics(raw_hw, pair.gt_depth_hw, rng)["pred_valid_pct"]
    cells = {k: f"{m[k]:.4f}" for k in ("abs_rel", "sq_rel", "rmse")}
    cells.update({k: f"{m[k]:.2f}" for k in ("a5", "a10", "a25")})
    return {"method": method, **cells, "valid_pct": f"{valid:.1f}", "seconds": f"{seconds:.3f}"}


def _model_row(label: str, weights: str | None, pair: StereoPair, rng, repeats: int) -> dict:
    model = load_pipeline_model(weights)
    depth_hw, sec = _timed(lambda: predict_pair_depth(model, pair), repeats)
    w, h = model.image_size
    return _row(f"{label} ({model.config.name}, {w}x{h})", depth_hw, depth_hw, pair, rng, sec)


def _sgbm_row(pair: StereoPair, size: tuple[int, int], rng, repeats: int) -> dict:
    res, sec = _timed(lambda: sgbm_depth(pair, size), repeats)
    return _row(f"SGBM ({size[0]}x{size[1]}, filled)", res.depth_hw, res.raw_depth_hw, pair, rng, sec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", action="append", default=[], help="another checkpoint / weights name (repeatable)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per row (after one warm-up)")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    shipped = load_pipeline_model()
    size = shipped.image_size
    rng = (float(shipped.config.min_depth), float(shipped.config.max_depth))
    full = motorcycle_pair()
    pair = crop_to_aspect(full, size)
    rows = [_model_row("shipped", None, pair, rng, args.repeats)]
    rows += [_model_row(str(w), w, pair, rng, args.repeats) for w in args.weights]
    rows.append(_sgbm_row(pair, size, rng, args.repeats))
    rows.append(_sgbm_row(pair, pair.size, rng, args.repeats))
    n = pair_metrics(pair.gt_depth_hw, pair.gt_depth_hw, rng)["n_scored"]
    print(
        f"{full.name}: {full.size[0]}x{full.size[1]} photograph, centre crop {pair.size[0]}x{pair.size[1]}, "
        f"{n} GT pixels scored ({100.0 * n / pair.gt_depth_hw.size:.1f} %, GT in {rng[0]}-{rng[1]} m), "
        f"torch threads {args.threads}\n"
    )
    print(format_table(rows, COLUMNS, markdown=True, titles=TITLES))


if __name__ == "__main__":
    main()
