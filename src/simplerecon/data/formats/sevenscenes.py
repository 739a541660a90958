"""Microsoft 7-Scenes reader (``format="7scenes"``).

Layout: ``<root>/<scene>/seq-XX/frame-000000.color.png``, ``.pose.txt`` (4×4 camera-to-world)
and ``.depth.proj.png`` (Kinect depth re-projected into the colour camera, as made by the official
``7scenes_preprocessing.py``) or the raw ``.depth.png`` (uint16 mm, 65535 = invalid). One scan is
one sequence, named ``"<scene>/seq-XX"``; frame ids are the six digits ("000000").

As the official loader does, poses are rotated into a ScanNet-like z-up world:
``world_T_cam ← [Rx(π/2) 0; 0 1] · world_T_cam``. Colour intrinsics are fixed:
fx = fy = 525, cx = 320, cy = 240 at 640×480; colour is resized bicubic, as the official loader.
``.depth.proj.png`` is registered to colour
and uses the same K; the raw ``.depth.png`` (used only when no ``.depth.proj.png`` exists) is
given the depth camera's K (fx = fy = 585, cx = 320, cy = 240) and the published depth→colour
transform (``Frame.color_T_depth``); ``Frame.load_depth(in_color=True)`` re-projects it into the
colour camera as the official preprocessing does (training targets and depth metrics use that).
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from simplerecon.core.geometry import make_K, rotation_matrix
from simplerecon.data.formats._common import FrameEntry, build_frames, list_files
from simplerecon.data.scan import Scan, ScanError, assemble_scan

SEVENSCENES_K = make_K(525.0, 525.0, 320.0, 240.0, size4=False)
SEVENSCENES_RAW_DEPTH_K = make_K(585.0, 585.0, 320.0, 240.0, size4=False)
SEVENSCENES_SIZE = (640, 480)
SEVENSCENES_DEPTH_SCALE = 1000.0

#: Depth-camera to colour-camera transform of the 7-Scenes Kinect (metres), the published calibration
#: (projet.liris.cnrs.fr/voir/activities-dataset/kinect-calibration.html) with which the official
#: preprocessing re-projects raw depth into the RGB camera: ~0.5 degrees and 2.6 cm.
SEVENSCENES_COLOR_T_DEPTH = np.array(
    [
        [9.9996518012567637e-01, 2.6765126468950343e-03, -7.9041012313000904e-03, -2.5558943178152542e-02],
        [-2.7409311281316700e-03, 9.9996302803027592e-01, -8.1504520778013286e-03, 1.0109636268061706e-04],
        [7.8819942130445332e-03, 8.1718328771890631e-03, 9.9993554558014031e-01, 2.0318321729487039e-03],
        [0.0, 0.0, 0.0, 1.0],
    ]
)

#: World rotation applied to every pose (ScanNet-like z-up world), 4×4.
WORLD_ROTATION = np.eye(4)
WORLD_ROTATION[:3, :3] = rotation_matrix([1.0, 0.0, 0.0], math.pi / 2)

_FILE = re.compile(r"^frame-(\d+)\.(color\.png|depth\.proj\.png|depth\.png|pose\.txt)$")


def is_sevenscenes(path: Path) -> bool:
    """True if ``path`` is a 7-Scenes sequence folder (holds ``frame-*.color.png``)."""
    p = Path(path)
    if not p.is_dir():
        return False
    try:
        return any(n.startswith("frame-") and n.endswith(".color.png") for n in list_files(p))
    except ScanError:
        return False


def read_sevenscenes(path: Path) -> Scan:
    """Read one 7-Scenes sequence folder (``<scene>/seq-XX``) into a :class:`Scan`."""
    path = Path(path)
    name = f"{path.parent.name}/{path.name}"
    by_id: dict[str, set[str]] = {}
    for n in list_files(path):
        m = _FILE.match(n)
        if m:
            by_id.setdefault(m.group(1), set()).add(m.group(2))
    if not by_id:
        raise ScanError(f"{path}: no frames (expected frame-XXXXXX.color.png, .pose.txt, .depth[.proj].png)")
    use_proj = any("depth.proj.png" in k for k in by_id.values())
    depth_kind = "depth.proj.png" if use_proj else "depth.png"
    has_depth = any(depth_kind in k for k in by_id.values())
    entries = []
    for fid, kinds in sorted(by_id.items(), key=lambda kv: int(kv[0])):
        stem = path / f"frame-{fid}"
        entries.append(
            FrameEntry(
                frame_id=fid,
                index=int(fid),
                color_path=Path(f"{stem}.color.png") if "color.png" in kinds else None,
                pose=Path(f"{stem}.pose.txt") if "pose.txt" in kinds else None,
                depth_path=Path(f"{stem}.{depth_kind}") if depth_kind in kinds else None,
                depth_expected=has_depth,
            )
        )
    frames, dropped = build_frames(
        entries,
        SEVENSCENES_K,
        SEVENSCENES_SIZE,
        depth_scale=SEVENSCENES_DEPTH_SCALE,
        depth_K=None if use_proj else SEVENSCENES_RAW_DEPTH_K,
        depth_K_size=None if use_proj else SEVENSCENES_SIZE,
        color_T_depth=None if use_proj else SEVENSCENES_COLOR_T_DEPTH,
        color_resample="bicubic",  # as the official 7-Scenes loader
        pose_transform=lambda T: WORLD_ROTATION @ T,
    )
    return assemble_scan(name, path, frames, dropped, "7scenes")
