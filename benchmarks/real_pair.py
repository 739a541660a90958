"""Depth accuracy on a real photograph pair: the Middlebury 2014 Motorcycle stereo pair of scikit-image.

Rows: the shipped model (``load_pipeline_model()``), any ``--weights PATH`` (repeatable: checkpoint
files, published weights names or presets), and OpenCV StereoSGBM at the network's input size (the
same pixels the network sees) and at the photograph's resolution. The pair is centre-cropped to the
shipped model's aspect ratio (741 x 500 -> 667 x 500 for 4:3) so that no row is stretched; every
depth map is nearest-upsampled to that ground-truth grid and scored on the same pixels: valid GT
inside the shipped model's depth range (``simplerecon.evaluation.real_pair``). SGBM's pixels without
a disparity are filled from the nearest valid pixel of their row; "valid px %" is the share of
scored pixels the method itself gave a depth for (before filling). Seconds: median of ``--repeats``
runs after one warm-up run (CPU, ``--threads`` threads). ``--maps OUT.png`` also writes a picture: the
photograph and its GT depth, then per method its depth and its signed error ln(pred / gt) (red: too far,
blue: too near; black: no GT), on fixed scales. A second table scores the same maps on the pixels near GT
depth edges (within ``--edge-radius`` pixels of a jump of over 10 % in depth or a GT hole: object outlines
and thin parts) and on the others (the surfaces between them).

    nice -n 15 .venv/bin/python benchmarks/real_pair.py [--maps motorcycle.png]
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
from simplerecon.evaluation.depth import depth_edge_mask
from simplerecon.evaluation.real_pair import (
    StereoPair,
    crop_to_aspect,
    motorcycle_pair,
    pair_metrics,
    predict_pair_depth,
    sgbm_depth,
)
from simplerecon.pipeline.weights import load_pipeline_model
from simplerecon.viz import depth_to_rgb, hstack, label_image, ratio_to_rgb, save_png, vstack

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


def _model_row(label: str, weights: str | None, pair: StereoPair, rng, repeats: int) -> tuple[dict, np.ndarray]:
    """(table row, depth map) of a depth model."""
    model = load_pipeline_model(weights)
    depth_hw, sec = _timed(lambda: predict_pair_depth(model, pair), repeats)
    w, h = model.image_size
    return _row(f"{label} ({model.config.name}, {w}x{h})", depth_hw, depth_hw, pair, rng, sec), depth_hw


def _sgbm_row(pair: StereoPair, size: tuple[int, int], rng, repeats: int) -> tuple[dict, np.ndarray]:
    """(table row, filled depth map) of SGBM at ``size``."""
    res, sec = _timed(lambda: sgbm_depth(pair, size), repeats)
    return _row(f"SGBM ({size[0]}x{size[1]}, filled)", res.depth_hw, res.raw_depth_hw, pair, rng, sec), res.depth_hw


def edge_rows(pair: StereoPair, methods: list[tuple[str, np.ndarray]], rng, radius_px: int) -> list[dict]:
    """Per method: abs_rel and δ<1.05 on the GT pixels near depth edges and on the others."""
    near = depth_edge_mask(pair.gt_depth_hw, radius_px)
    gts = {k: np.where(m, pair.gt_depth_hw, np.nan) for k, m in (("edges", near), ("rest", ~near))}
    rows = []
    for name, depth_hw in methods:
        row = {"method": name}
        for k, gt in gts.items():
            m = pair_metrics(depth_hw, gt, rng)
            row.update({f"{k}_abs_rel": f"{m['abs_rel']:.4f}", f"{k}_a5": f"{m['a5']:.2f}", f"{k}_n": m["n_scored"]})
        rows.append(row)
    return rows


def maps_picture(pair: StereoPair, methods: list[tuple[str, np.ndarray]], max_depth_m: float) -> np.ndarray:
    """uint8 RGB picture: photograph | GT depth, then per method its depth | ln(pred / gt) (scale ±0.25)."""
    rows = [
        hstack(
            [label_image(np.asarray(pair.left)[..., :3], pair.name), depth_to_rgb(pair.gt_depth_hw, 0.0, max_depth_m)]
        )
    ]
    for name, depth_hw in methods:
        rows.append(
            hstack(
                [label_image(depth_to_rgb(depth_hw, 0.0, max_depth_m), name), ratio_to_rgb(depth_hw, pair.gt_depth_hw)]
            )
        )
    return vstack(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", action="append", default=[], help="another checkpoint / weights name (repeatable)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per row (after one warm-up)")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    ap.add_argument("--maps", help="also write the depth and error maps of every method to this PNG")
    ap.add_argument("--edge-radius", type=int, default=8, help="pixels (of the photograph) around a depth edge")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    shipped = load_pipeline_model()
    size = shipped.image_size
    rng = (float(shipped.config.min_depth), float(shipped.config.max_depth))
    full = motorcycle_pair()
    pair = crop_to_aspect(full, size)
    results = [_model_row("shipped", None, pair, rng, args.repeats)]
    results += [_model_row(str(w), w, pair, rng, args.repeats) for w in args.weights]
    results.append(_sgbm_row(pair, size, rng, args.repeats))
    results.append(_sgbm_row(pair, pair.size, rng, args.repeats))
    rows = [r for r, _ in results]
    if args.maps:
        save_png(args.maps, maps_picture(pair, [(r["method"], d) for r, d in results], rng[1]))
    n = pair_metrics(pair.gt_depth_hw, pair.gt_depth_hw, rng)["n_scored"]
    print(
        f"{full.name}: {full.size[0]}x{full.size[1]} photograph, centre crop {pair.size[0]}x{pair.size[1]}, "
        f"{n} GT pixels scored ({100.0 * n / pair.gt_depth_hw.size:.1f} %, GT in {rng[0]}-{rng[1]} m), "
        f"torch threads {args.threads}\n"
    )
    print(format_table(rows, COLUMNS, markdown=True, titles=TITLES))
    edges = edge_rows(pair, [(r["method"], d) for r, d in results], rng, args.edge_radius)
    print(
        f"\nNear GT depth edges (within {args.edge_radius} px of the {pair.size[0]}x{pair.size[1]} crop, "
        f"{edges[0]['edges_n']} px) and elsewhere ({edges[0]['rest_n']} px):\n"
    )
    cols = ("method", "edges_abs_rel", "edges_a5", "rest_abs_rel", "rest_a5")
    titles = {"edges_abs_rel": "abs_rel, edges", "edges_a5": "δ<1.05 %, edges", "rest_abs_rel": "abs_rel, rest"}
    print(format_table(edges, cols, markdown=True, titles={**titles, "rest_a5": "δ<1.05 %, rest"}))


if __name__ == "__main__":
    main()
