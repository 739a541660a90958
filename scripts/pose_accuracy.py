"""Trajectory accuracy of a posed scan against a reference scan with the same frame ids.

    python scripts/pose_accuracy.py POSED_SCAN REFERENCE_SCAN [--depth-run RUN_DIR]

Prints the frames compared, the absolute trajectory error (RMSE of camera centres after a similarity
alignment, Umeyama; reference units), the scale of that alignment against the posed scan's own metres,
the rotation error after aligning the orientations (median / max, degrees) and, with --depth-run, the
depth metrics of RUN_DIR/depth/*.npz against the reference scan's depth.
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import numpy as np

from simplerecon.data.formats import load_scan
from simplerecon.evaluation.depth import depth_metrics
from simplerecon.pipeline.outputs import load_depth_npz
from simplerecon.sfm.merge import fit_similarity, mean_rotation


def rotation_errors(est: list[np.ndarray], ref: list[np.ndarray]) -> np.ndarray:
    R = mean_rotation([r[:3, :3] @ e[:3, :3].T for e, r in zip(est, ref)])  # reference <- posed
    cos = [(np.trace((R @ e[:3, :3]).T @ r[:3, :3]) - 1) / 2 for e, r in zip(est, ref)]
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("posed")
    p.add_argument("reference")
    p.add_argument("--depth-run", default=None)
    a = p.parse_args()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est, ref = load_scan(a.posed), load_scan(a.reference)
    refs = {f.frame_id: f for f in ref.frames}
    pairs = [(f.world_T_cam, refs[f.frame_id].world_T_cam) for f in est.frames if f.frame_id in refs]
    x, y = np.stack([e[:3, 3] for e, _ in pairs]), np.stack([r[:3, 3] for _, r in pairs])
    s, R, t = fit_similarity(x, y, rounds=0)
    ate = float(np.sqrt((np.linalg.norm(s * x @ R.T + t - y, axis=1) ** 2).mean()))
    rot = rotation_errors([e for e, _ in pairs], [r for _, r in pairs])
    print(f"frames compared: {len(pairs)} of {len(est)} posed, {len(ref)} in the reference")
    # reference ≈ s · posed: the posed scan's metres are 1/s of the reference's
    print(f"ATE (similarity-aligned RMSE): {ate:.4f}; posed scale against the reference {100 * (1 / s - 1):+.1f} %")
    print(f"rotation error: median {np.median(rot):.2f}, max {rot.max():.2f} degrees")
    if a.depth_run:
        rows = []
        for f in sorted(Path(a.depth_run, "depth").glob("*.npz")):
            if f.stem in refs and refs[f.stem].depth_path is not None:
                gt, _ = refs[f.stem].load_depth(in_color=True)
                rows.append(depth_metrics(load_depth_npz(f)["depth"], gt))
        keys = ("abs_rel", "a5", "a25")
        print(f"depth ({len(rows)} keyframes): " + ", ".join(f"{k} {np.mean([r[k] for r in rows]):.4f}" for k in keys))


if __name__ == "__main__":
    main()
