"""A summary of a capture (what ``simplerecon info`` prints): counts, resolutions, intrinsics, trajectory."""

from __future__ import annotations

from typing import Any

import numpy as np

from simplerecon.core.errors import ScanError
from simplerecon.data.checks import median_baseline
from simplerecon.data.keyframes import KeyframeSelector
from simplerecon.data.scan import Scan, image_size

__all__ = ["summarize", "keyframe_baseline"]


def keyframe_baseline(scan: Scan) -> float:
    """Median distance (metres) between consecutive online (DVMVS) keyframes; 0 with fewer than two."""
    sel = KeyframeSelector(num_sources=0)
    centres = [f.world_T_cam[:3, 3] for f in scan.frames if sel.push(f.frame_id, f.world_T_cam)[0]]
    if len(centres) < 2:
        return 0.0
    c = np.stack(centres)
    return float(np.median(np.linalg.norm(np.diff(c, axis=0), axis=1)))


def _image_size(path) -> str:
    try:
        w, h = image_size(path)
        return f"{w}x{h}"
    except ScanError as e:
        return f"unreadable ({e})"


def summarize(scan: Scan) -> dict[str, Any]:
    """Format, frame counts, image/depth resolution of the first frame, its intrinsics (pixels, at the
    calibrated size) and distortion, trajectory length and extent (metres), baselines (metres)."""
    f = scan.frames[0]
    centres = np.stack([fr.world_T_cam[:3, 3] for fr in scan.frames])
    extent = centres.max(0) - centres.min(0)
    length = float(np.linalg.norm(np.diff(centres, axis=0), axis=1).sum()) if len(centres) > 1 else 0.0
    K = f.K
    return {
        "scan": f"{scan.name} ({scan.root})",
        "format": scan.format,
        "frames": f"{len(scan)} usable, {len(scan.dropped)} dropped",
        "image resolution": _image_size(f.color_path),
        "depth resolution": _image_size(f.depth_path) if f.depth_path is not None else "no depth",
        "intrinsics": f"fx {K[0, 0]:.2f} fy {K[1, 1]:.2f} cx {K[0, 2]:.2f} cy {K[1, 2]:.2f} at {f.K_size[0]}x{f.K_size[1]}",
        "distortion": "none (pinhole)" if f.distortion is None else f"{f.distortion.model} {f.distortion.params}",
        "depth scale": f"{f.depth_scale:g} units per metre" if f.depth_path is not None else "-",
        "trajectory length": f"{length:.2f} m",
        "trajectory extent": f"{extent[0]:.2f} x {extent[1]:.2f} x {extent[2]:.2f} m",
        "median frame baseline": f"{1000 * median_baseline(scan):.1f} mm",
        "median keyframe baseline": f"{1000 * keyframe_baseline(scan):.1f} mm",
        "ground-truth mesh": str(scan.gt_mesh_path) if scan.gt_mesh_path is not None else "none",
        "metric poses": "yes" if scan.metric else f"no: {scan.metric_note}; reconstruct estimates the scale",
    }
