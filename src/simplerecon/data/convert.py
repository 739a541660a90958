"""Write any readable capture in the ScanNet exported layout or the generic folder layout.

Frames are converted one at a time (a long capture never sits in memory): colour as the network
would see it at the calibrated size (undistorted, pinhole), depth registered to it at the same size
(uint16 millimetres), the camera-to-world pose in OpenCV axes, metres. Reading the result back gives
the same cameras; the generic layout (PNG) also gives the same pixels, the ScanNet one re-encodes
colour as JPEG (quality 95).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from tqdm import tqdm

from simplerecon.core.errors import ScanError, UserError
from simplerecon.data.formats.writers import write_depth_png, write_image, write_matrix, write_text
from simplerecon.data.scan import Frame, Scan

__all__ = ["CONVERT_LAYOUTS", "convert_scan"]

CONVERT_LAYOUTS = ("scannet", "generic")


def _K44(K: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = K
    return out


def _frame_data(f: Frame) -> tuple[np.ndarray, np.ndarray | None]:
    color, _ = f.load_color()
    depth = None
    if f.depth_path is not None:
        try:
            depth, _ = f.load_depth(size=f.K_size, in_color=True)
        except ScanError:
            depth = None
    return color, depth


def _same_cameras(scan: Scan) -> bool:
    f0 = scan.frames[0]
    return all(f.K_size == f0.K_size and np.allclose(f.K, f0.K, rtol=0, atol=1e-9) for f in scan.frames)


def _write_scannet(scan: Scan, out: Path, progress: bool) -> Path:
    if not _same_cameras(scan):
        raise UserError(
            f"{scan.root}: frames have different intrinsics or sizes; the ScanNet layout holds one camera "
            "(use --to generic)"
        )
    d = out / scan.name
    sd = d / "sensor_data"
    n_depth = 0
    for i, f in enumerate(
        tqdm(scan.frames, desc=f"convert {scan.name}", unit="frame", disable=None if progress else True)
    ):
        color, depth = _frame_data(f)
        write_image(sd / f"frame-{i:06d}.color.jpg", color)
        write_matrix(sd / f"frame-{i:06d}.pose.txt", f.world_T_cam)
        if depth is not None:
            write_depth_png(sd / f"frame-{i:06d}.depth.png", depth, 1000.0)
            n_depth += 1
    w, h = scan.frames[0].K_size
    meta = {
        "colorWidth": w,
        "colorHeight": h,
        "depthWidth": w,
        "depthHeight": h,
        "numColorFrames": len(scan),
        "numDepthFrames": n_depth,
    }
    write_text(d / f"{scan.name}.txt", "".join(f"{k} = {v}\n" for k, v in meta.items()))
    write_matrix(d / "intrinsic" / "intrinsic_depth.txt", _K44(scan.frames[0].K))
    return d


def _write_generic(scan: Scan, out: Path, progress: bool) -> Path:
    d = out / scan.name
    same = _same_cameras(scan)
    for i, f in enumerate(
        tqdm(scan.frames, desc=f"convert {scan.name}", unit="frame", disable=None if progress else True)
    ):
        stem = f"{i:06d}"
        color, depth = _frame_data(f)
        write_image(d / "images" / f"{stem}.png", color)
        write_matrix(d / "poses" / f"{stem}.txt", f.world_T_cam)
        if not same:
            write_matrix(d / "intrinsics" / f"{stem}.txt", f.K)
        if depth is not None:
            write_depth_png(d / "depth" / f"{stem}.png", depth, 1000.0)
    write_matrix(d / "K.txt", scan.frames[0].K)
    return d


def convert_scan(scan: Scan, out_root: str | os.PathLike, to: str = "generic", progress: bool = True) -> Path:
    """Write ``scan`` under ``out_root/<scan name>`` in the ``to`` layout (:data:`CONVERT_LAYOUTS`);
    returns that folder. A GT mesh is copied along (as ``mesh.ply`` / ``<scene>_vh_clean_2.ply``)."""
    if to not in CONVERT_LAYOUTS:
        raise UserError(f"unknown layout {to!r}; use one of {', '.join(CONVERT_LAYOUTS)}")
    out = Path(out_root)
    d = _write_scannet(scan, out, progress) if to == "scannet" else _write_generic(scan, out, progress)
    if scan.gt_mesh_path is not None and Path(scan.gt_mesh_path).is_file():
        name = f"{scan.name}_vh_clean_2.ply" if to == "scannet" else "mesh.ply"
        (d / name).write_bytes(Path(scan.gt_mesh_path).read_bytes())
    return d
