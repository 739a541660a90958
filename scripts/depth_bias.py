"""How much of a model's depth error is a per-frame scale error?

Reads the depth maps that ``simplerecon reconstruct`` wrote (OUT/<scan>/depth/*.npz) and the GT depth
of the same frames, and prints per scan: the mean and spread of each frame's median log ratio
log(pred / gt), and abs_rel before and after dividing each frame by its own median ratio. If the second
abs_rel is much lower, the errors are mostly a per-frame scale (which fusion cannot fix but a scale
prior could); if not, they vary within the frame.

Usage: python scripts/depth_bias.py OUT_DIR SCANS_ROOT[,SCANS_ROOT ...] [--min-depth 0.25 --max-depth 5]
(GT is resized to the prediction with nearest neighbour and counted where min < gt < max, in metres.)
"""

import argparse
import sys
from pathlib import Path

import numpy as np

from simplerecon.pipeline.outputs import saved_depth_and_gt


def frame_stats(
    pred: np.ndarray, gt: np.ndarray, min_depth: float, max_depth: float
) -> tuple[float, float, float] | None:
    """(median log ratio, abs_rel, abs_rel after removing that median) of one frame; None if no valid pixel."""
    valid = np.isfinite(gt) & (gt > min_depth) & (gt < max_depth) & np.isfinite(pred) & (pred > 0)
    if not valid.any():
        return None
    p, g = pred[valid].astype(np.float64), gt[valid].astype(np.float64)
    log_scale = float(np.median(np.log(p / g)))
    return log_scale, float(np.mean(np.abs(p - g) / g)), float(np.mean(np.abs(p * np.exp(-log_scale) - g) / g))


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("roots", help="comma-separated folders that hold the scans")
    ap.add_argument("--min-depth", type=float, default=0.25)
    ap.add_argument("--max-depth", type=float, default=5.0)
    a = ap.parse_args(argv)
    rows: dict[str, list[tuple[float, float, float]]] = {}
    for scan, _frame, pred, gt in saved_depth_and_gt(a.out_dir, a.roots.split(",")):
        s = frame_stats(pred, gt, a.min_depth, a.max_depth)
        if s is not None:
            rows.setdefault(scan, []).append(s)
    if not rows:
        print(f"no depth maps with GT under {a.out_dir}", file=sys.stderr)
        return 1
    print("| scan | frames | median log ratio, mean | std over frames | abs_rel | abs_rel, per-frame scale removed |")
    print("|---|---|---|---|---|---|")
    for name, r in list(rows.items()) + [("all", [x for v in rows.values() for x in v])]:
        r_ = np.array(r)
        print(
            f"| {name} | {len(r_)} | {r_[:, 0].mean():+.4f} | {r_[:, 0].std():.4f} | {r_[:, 1].mean():.4f} | {r_[:, 2].mean():.4f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
