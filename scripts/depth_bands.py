"""Where by distance is a model's depth error? Error per band of GT depth, for one or more runs.

Reads the depth maps that ``simplerecon reconstruct`` wrote (RUN/<scan>/depth/*.npz) and the GT depth of
the same frames, and prints per band of GT depth (metres): the share of GT pixels in it, abs_rel, δ<1.05
and the median ratio pred / gt, pooled over every pixel of every frame (so a band's numbers do not
depend on how many frames see it). Bands beyond the model's depth range show what its planes cannot
reach; bands of near surfaces show close-ups. Several runs on the same scans compare side by side.

Usage: python scripts/depth_bands.py RUN[,RUN ...] SCANS_ROOT[,SCANS_ROOT ...] [--edges 0,1,2,3,4,5,100]
(GT is resized to the prediction with nearest neighbour and counted where it is finite and > 0.1 m.)
"""

import argparse
import sys
from pathlib import Path

import numpy as np

from simplerecon.pipeline.outputs import saved_depth_and_gt


def band_ratios(pred: np.ndarray, gt: np.ndarray, edges: np.ndarray) -> list[np.ndarray]:
    """pred / gt of one frame's valid GT pixels, one array per GT band [edges[b], edges[b + 1]) metres."""
    valid = np.isfinite(gt) & (gt > 0.1) & np.isfinite(pred) & (pred > 0)
    p, g = pred[valid].astype(np.float64), gt[valid].astype(np.float64)
    k = np.digitize(g, edges) - 1
    return [p[k == b] / g[k == b] for b in range(len(edges) - 1)]


def run_ratios(run: Path, roots: list[str], edges: np.ndarray) -> list[np.ndarray]:
    """pred / gt of every GT pixel of every depth map saved under ``run``, one array per band."""
    per_band: list[list[np.ndarray]] = [[] for _ in range(len(edges) - 1)]
    for _scan, _frame, pred, gt in saved_depth_and_gt(run, roots):
        for b, r in enumerate(band_ratios(pred, gt, edges)):
            per_band[b].append(r)
    return [np.concatenate(r) if r else np.zeros(0) for r in per_band]


def _cells(ratio: np.ndarray) -> str:
    """abs_rel and δ<1.05 (%) of pred / gt ratios, as two table cells."""
    return f"{np.mean(np.abs(ratio - 1)):.4f} | {100 * np.mean(np.maximum(ratio, 1 / ratio) < 1.05):.1f}"


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", help="comma-separated reconstruct output folders")
    ap.add_argument("roots", help="comma-separated folders that hold the scans")
    ap.add_argument("--edges", default="0,1,2,3,4,5,100", help="band edges in metres (default 0,1,2,3,4,5,100)")
    a = ap.parse_args(argv)
    edges = np.array([float(x) for x in a.edges.split(",")])
    roots = a.roots.split(",")
    print("| run | GT depth (m) | pixel share | abs_rel | δ<1.05 % | median pred/gt |")
    print("|---|---|---|---|---|---|")
    for run in a.runs.split(","):
        ratios = run_ratios(Path(run), roots, edges)
        n = sum(len(r) for r in ratios)
        if n == 0:
            print(f"{run}: no depth maps with GT", file=sys.stderr)
            return 1
        for b, r in enumerate(ratios):
            if len(r):
                print(
                    f"| {run} | {edges[b]:g}-{edges[b + 1]:g} | {len(r) / n:.3f} | {_cells(r)} | {np.median(r):.3f} |"
                )
        print(f"| {run} | all | 1.000 | {_cells(np.concatenate(ratios))} | |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
