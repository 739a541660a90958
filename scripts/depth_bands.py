"""Where by distance is a model's depth error? Error per band of GT depth, for one or more runs.

Reads the depth maps that ``simplerecon reconstruct`` wrote (RUN/<scan>/depth/*.npz) and the GT depth of
the same frames, and prints per band of GT depth (metres): the share of GT pixels in it, abs_rel, δ<1.05
and the median ratio pred / gt, pooled over every pixel of every frame (so a band's numbers do not
depend on how many frames see it). Bands beyond the model's depth range show what its planes cannot
reach; bands of near surfaces show close-ups. Several runs on the same scans compare side by side.

With ``--edge-radius R`` the pixels are split instead into those within R pixels (of the prediction's
grid) of a GT depth edge (a jump of over 10 % between neighbours, or a GT hole:
``simplerecon.evaluation.depth.depth_edge_mask``) and the others: object outlines and thin parts apart
from the surfaces between them.

Usage: python scripts/depth_bands.py RUN[,RUN ...] SCANS_ROOT[,SCANS_ROOT ...] [--edges 0,1,2,3,4,5,100]
       [--edge-radius 2]
(GT is resized to the prediction with nearest neighbour and counted where it is finite and > 0.1 m.)
"""

import argparse
import sys
from pathlib import Path

import numpy as np

from simplerecon.evaluation.depth import depth_edge_mask
from simplerecon.pipeline.outputs import saved_depth_and_gt


def band_ratios(pred: np.ndarray, gt: np.ndarray, edges: np.ndarray) -> list[np.ndarray]:
    """pred / gt of one frame's valid GT pixels, one array per GT band [edges[b], edges[b + 1]) metres."""
    valid = np.isfinite(gt) & (gt > 0.1) & np.isfinite(pred) & (pred > 0)
    p, g = pred[valid].astype(np.float64), gt[valid].astype(np.float64)
    k = np.digitize(g, edges) - 1
    return [p[k == b] / g[k == b] for b in range(len(edges) - 1)]


def edge_ratios(pred: np.ndarray, gt: np.ndarray, radius_px: int) -> list[np.ndarray]:
    """pred / gt of one frame's valid GT pixels: [within ``radius_px`` of a GT depth edge, the others]."""
    near = depth_edge_mask(gt, radius_px)
    valid = np.isfinite(gt) & (gt > 0.1) & np.isfinite(pred) & (pred > 0)
    return [pred[m].astype(np.float64) / gt[m].astype(np.float64) for m in (valid & near, valid & ~near)]


def run_ratios(run: Path, roots: list[str], edges: np.ndarray, radius_px: int | None = None) -> list[np.ndarray]:
    """pred / gt of every GT pixel of every depth map saved under ``run``: one array per band, or with
    ``radius_px`` the two of :func:`edge_ratios`."""
    per_group: list[list[np.ndarray]] = [[] for _ in range(2 if radius_px is not None else len(edges) - 1)]
    for _scan, _frame, pred, gt in saved_depth_and_gt(run, roots):
        groups = band_ratios(pred, gt, edges) if radius_px is None else edge_ratios(pred, gt, radius_px)
        for b, r in enumerate(groups):
            per_group[b].append(r)
    return [np.concatenate(r) if r else np.zeros(0) for r in per_group]


def _cells(ratio: np.ndarray) -> str:
    """abs_rel and δ<1.05 (%) of pred / gt ratios, as two table cells."""
    return f"{np.mean(np.abs(ratio - 1)):.4f} | {100 * np.mean(np.maximum(ratio, 1 / ratio) < 1.05):.1f}"


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", help="comma-separated reconstruct output folders")
    ap.add_argument("roots", help="comma-separated folders that hold the scans")
    ap.add_argument("--edges", default="0,1,2,3,4,5,100", help="band edges in metres (default 0,1,2,3,4,5,100)")
    ap.add_argument("--edge-radius", type=int, help="split by distance to GT depth edges (pixels) instead of depth")
    a = ap.parse_args(argv)
    edges = np.array([float(x) for x in a.edges.split(",")])
    roots = a.roots.split(",")
    if a.edge_radius is None:
        names = [f"{edges[b]:g}-{edges[b + 1]:g}" for b in range(len(edges) - 1)]
    else:
        names = [f"within {a.edge_radius} px of an edge", "elsewhere"]
    group = "GT depth (m)" if a.edge_radius is None else "pixels"
    print(f"| run | {group} | pixel share | abs_rel | δ<1.05 % | median pred/gt |")
    print("|---|---|---|---|---|---|")
    for run in a.runs.split(","):
        ratios = run_ratios(Path(run), roots, edges, a.edge_radius)
        n = sum(len(r) for r in ratios)
        if n == 0:
            print(f"{run}: no depth maps with GT", file=sys.stderr)
            return 1
        for name, r in zip(names, ratios):
            if len(r):
                print(f"| {run} | {name} | {len(r) / n:.3f} | {_cells(r)} | {np.median(r):.3f} |")
        print(f"| {run} | all | 1.000 | {_cells(np.concatenate(ratios))} | |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
