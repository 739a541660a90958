"""Replica reader (``format="replica"``): the rendered sequences of the NICE-SLAM / iMAP layout.

Layout (as NICE-SLAM's download holds it)::

    <Replica>/cam_params.json        {"camera": {"w", "h", "fx", "fy", "cx", "cy", "scale"}} for every scene
    <Replica>/<scene>/results/frame000000.jpg, depth000000.png, ...
    <Replica>/<scene>/traj.txt       one camera-to-world 4×4 per line (16 numbers, row-major), OpenCV axes
    <Replica>/<scene>_mesh.ply       optional ground-truth mesh

``cam_params.json`` is looked up in the scene folder, then its parent; without it the published values
(1200x680, fx = fy = 600, cx = 599.5, cy = 339.5, depth scale 6553.5 units per metre) are used. Depth is
uint16 at ``scale`` units per metre.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from simplerecon.core.errors import ScanError
from simplerecon.core.geometry import make_K
from simplerecon.data.formats._common import FrameEntry, build_frames, list_files
from simplerecon.data.scan import Scan, assemble_scan, read_text_file

__all__ = ["is_replica", "read_replica", "REPLICA_CAMERA"]

#: NICE-SLAM's Replica camera.
REPLICA_CAMERA = {"w": 1200, "h": 680, "fx": 600.0, "fy": 600.0, "cx": 599.5, "cy": 339.5, "scale": 6553.5}
_FRAME = re.compile(r"frame(\d+)\.(jpg|png)$")


def is_replica(path: Path) -> bool:
    """True if ``path`` holds ``traj.txt`` and ``results/frame*.jpg``."""
    p = Path(path)
    if not ((p / "traj.txt").is_file() and (p / "results").is_dir()):
        return False
    return any(_FRAME.match(n) for n in list_files(p / "results"))


def _camera(root: Path) -> dict[str, float]:
    for f in (root / "cam_params.json", root.parent / "cam_params.json"):
        if f.is_file():
            try:
                cam = json.loads(read_text_file(f, "Replica camera"))["camera"]
                return {k: float(cam[k]) for k in REPLICA_CAMERA}
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
                raise ScanError(f"{f}: expected {{'camera': {{w, h, fx, fy, cx, cy, scale}}}} ({e})") from None
    return dict(REPLICA_CAMERA)


def _poses(path: Path) -> list[np.ndarray]:
    out = []
    for n, line in enumerate(read_text_file(path, "Replica trajectory").splitlines(), 1):
        if not line.strip():
            continue
        try:
            out.append(np.array([float(v) for v in line.split()], np.float64).reshape(4, 4))
        except ValueError:
            raise ScanError(f"{path}:{n}: expected 16 numbers (a row-major 4x4 camera-to-world)") from None
    return out


def read_replica(path: Path) -> Scan:
    """Read a Replica scene folder (see the module docstring)."""
    root = Path(path)
    cam = _camera(root)
    poses = _poses(root / "traj.txt")
    names = list_files(root / "results")
    frames_idx = sorted(int(m.group(1)) for n in names if (m := _FRAME.match(n)))
    entries = []
    for i in frames_idx:
        color = next(
            (root / "results" / f"frame{i:06d}.{e}" for e in ("jpg", "png") if f"frame{i:06d}.{e}" in names), None
        )
        depth = root / "results" / f"depth{i:06d}.png"
        entries.append(
            FrameEntry(
                frame_id=f"{i:06d}",
                index=i,
                color_path=color,
                pose=poses[i] if i < len(poses) else None,
                depth_path=depth if depth.name in names else None,
                depth_expected=True,
            )
        )
    K = make_K(cam["fx"], cam["fy"], cam["cx"], cam["cy"], size4=False)
    frames, dropped = build_frames(entries, K, (int(cam["w"]), int(cam["h"])), depth_scale=cam["scale"])
    gt = root.parent / f"{root.name}_mesh.ply"
    return assemble_scan(root.name, root, frames, dropped, "replica", gt_mesh_path=gt if gt.is_file() else None)
