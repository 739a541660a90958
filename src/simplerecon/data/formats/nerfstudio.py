"""nerfstudio ``transforms.json`` reader (``format="nerfstudio"``).

What ``ns-process-data`` writes for video + COLMAP, Record3D, Polycam, NeRFCapture, Metashape, ...::

    <scan>/transforms.json      intrinsics (shared at the top level, or per frame) and frames
    <scan>/images/...           colour images named by ``frames[].file_path`` (relative to the json)
    <scan>/depth/...            optional depth named by ``frames[].depth_file_path``

Conventions, as the nerfstudio documentation and dataparser define them:

* ``transform_matrix`` is camera-to-world with **OpenGL camera axes** (x right, y up, z backwards);
  it is turned into OpenCV axes (x right, y down, z forward) by negating its y and z columns.
* Intrinsics ``fl_x, fl_y, cx, cy`` are pixels at ``w x h`` (a per-frame key overrides the top-level
  one). Image files of another size (a downscaled ``images_2/`` folder) are used with K scaled to
  their size, as for every format.
* ``camera_model`` ``OPENCV`` (k1, k2, k3, p1, p2) or ``OPENCV_FISHEYE`` (k1..k4) distortion is
  undone on load (:mod:`simplerecon.core.camera`); ``SIMPLE_PINHOLE`` / ``PINHOLE`` have none.
* ``applied_scale`` (a scale the exporter multiplied the positions by) is divided out so positions
  are in the capture's own units again; ``applied_transform`` (a rigid change of world frame) is
  kept, since any rigid world frame is fine.
* Poses in unknown units -- instant-ngp's ``aabb_scale`` / ``scale`` / ``offset`` keys (COLMAP units,
  normalised for a NeRF) or every camera inside the unit cube, without depth -- mark the scan
  non-metric (``Scan.metric``) with a warning; ``reconstruct`` then estimates the scale.
* Depth files are uint16 millimetres (nerfstudio's default ``depth_unit_scale_factor`` 1e-3) or
  ``.npy`` metres; ``<scan>/depth_scale.txt`` overrides the raw units per metre.
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from simplerecon.core.camera import Distortion
from simplerecon.core.errors import ScanError, SimpleReconWarning
from simplerecon.core.geometry import make_K
from simplerecon.data.formats._common import FrameEntry, build_frames, natural_key
from simplerecon.data.scan import Scan, assemble_scan, read_text_file

__all__ = ["is_nerfstudio", "read_nerfstudio", "OPENGL_TO_OPENCV"]

#: Right-multiplied on an OpenGL camera-to-world pose: negates the camera's y and z axes.
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h")
_DIST_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")


def is_nerfstudio(path: Path) -> bool:
    """True if ``path`` holds a ``transforms.json``."""
    return (Path(path) / "transforms.json").is_file()


def _load_json(path: Path) -> dict[str, Any]:
    try:
        meta = json.loads(read_text_file(path, "nerfstudio transforms"))
    except json.JSONDecodeError as e:
        raise ScanError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list) or not meta["frames"]:
        raise ScanError(f"{path}: no 'frames' list (is this a nerfstudio transforms.json?)")
    return meta


def _camera(meta: dict[str, Any], frame: dict[str, Any], where: str) -> tuple[np.ndarray, tuple[int, int], Any]:
    """K [3, 3], (w, h) and distortion of one frame (per-frame keys override the top level)."""
    get = {k: frame.get(k, meta.get(k)) for k in (*_INTRINSIC_KEYS, *_DIST_KEYS, "camera_model")}
    if get["fl_x"] is None and get["fl_y"] is None:
        raise ScanError(f"{where}: no focal length (fl_x / fl_y)")
    fx = float(get["fl_x"] if get["fl_x"] is not None else get["fl_y"])
    fy = float(get["fl_y"] if get["fl_y"] is not None else fx)
    if get["w"] is None or get["h"] is None:
        raise ScanError(f"{where}: no image size (w, h)")
    w, h = int(get["w"]), int(get["h"])
    cx = float(get["cx"]) if get["cx"] is not None else w / 2
    cy = float(get["cy"]) if get["cy"] is not None else h / 2
    return make_K(fx, fy, cx, cy, size4=False), (w, h), _distortion(get, where)


def _distortion(get: dict[str, Any], where: str) -> Distortion | None:
    k = {key: float(get[key] or 0.0) for key in _DIST_KEYS}
    model = str(get["camera_model"] or "OPENCV").upper()
    if model in ("PINHOLE", "SIMPLE_PINHOLE") or not any(k.values()):
        return None
    if model == "OPENCV_FISHEYE":
        return Distortion("OPENCV_FISHEYE", (k["k1"], k["k2"], k["k3"], k["k4"]))
    if model == "OPENCV":
        return Distortion("OPENCV5", (k["k1"], k["k2"], k["p1"], k["p2"], k["k3"]))
    raise ScanError(f"{where}: camera_model {model} is not supported (use OPENCV, OPENCV_FISHEYE or PINHOLE)")


def _pose(frame: dict[str, Any], applied_scale: float, where: str) -> np.ndarray | None:
    """OpenCV camera-to-world 4×4, or None when the frame has no usable matrix."""
    try:
        T = np.asarray(frame["transform_matrix"], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        return None
    if T.shape == (3, 4):
        T = np.vstack([T, [0.0, 0.0, 0.0, 1.0]])
    if T.shape != (4, 4):
        return None
    T = T @ OPENGL_TO_OPENCV
    T[:3, 3] /= applied_scale
    return T


def _entries(meta: dict[str, Any], root: Path, json_path: Path) -> list[FrameEntry]:
    scale = float(meta.get("applied_scale", 1.0) or 1.0)
    if not math.isfinite(scale) or scale <= 0:
        raise ScanError(f"{json_path}: applied_scale must be a positive number, got {meta.get('applied_scale')!r}")
    entries = []
    for i, fr in enumerate(meta["frames"]):
        where = f"{json_path}: frames[{i}]"
        rel = fr.get("file_path")
        if not rel:
            raise ScanError(f"{where}: no file_path")
        color = root / rel
        K, size, dist = _camera(meta, fr, where)
        depth_rel = fr.get("depth_file_path")
        depth = root / depth_rel if depth_rel else None
        entries.append(
            FrameEntry(
                frame_id=str(Path(rel).with_suffix("")),
                index=i,
                color_path=color if color.is_file() else None,
                pose=_pose(fr, scale, where),
                depth_path=depth if depth is not None and depth.is_file() else None,
                depth_expected=depth is not None,
                K=K,
                K_size=size,
                distortion=dist,
            )
        )
    return entries


def _depth_scale(root: Path, entries: list[FrameEntry]) -> float:
    f = root / "depth_scale.txt"
    if f.is_file():
        try:
            return float(read_text_file(f, "depth scale").split()[0])
        except (ValueError, IndexError):
            raise ScanError(f"{f}: expected one number (raw depth units per metre)") from None
    first = next((e.depth_path for e in entries if e.depth_path is not None), None)
    return 1.0 if first is not None and first.suffix == ".npy" else 1000.0


def read_nerfstudio(path: Path) -> Scan:
    """Read a nerfstudio capture folder (see the module docstring)."""
    root = Path(path)
    json_path = root / "transforms.json"
    meta = _load_json(json_path)
    entries = sorted(_entries(meta, root, json_path), key=lambda e: natural_key(e.frame_id))  # capture order
    for i, e in enumerate(entries):
        e.index = i
    frames, dropped = build_frames(entries, None, None, depth_scale=_depth_scale(root, entries))
    gt = next((root / n for n in ("mesh.ply", "gt_mesh.ply") if (root / n).is_file()), None)
    scan = assemble_scan(root.name, root, frames, dropped, "nerfstudio", gt_mesh_path=gt)
    why = None if scan.has_depth else non_metric_reason(meta, scan.poses())
    if why:
        scan.metric, scan.metric_note = False, f"{json_path} ({why})"
        warnings.warn(
            f"{json_path}: the poses are not in metres ({why}); `reconstruct` estimates the scale with the "
            "network, or pass --scale METRES_PER_UNIT",
            SimpleReconWarning,
            stacklevel=3,
        )
    return scan


#: Keys instant-ngp's colmap2nerf writes: the scene is in COLMAP's arbitrary units, normalised for a NeRF.
NORMALISED_KEYS = ("aabb_scale", "scale", "offset")


def non_metric_reason(meta: dict[str, Any], poses_n44: np.ndarray) -> str | None:
    """Why a transforms.json's poses are not metric, or None: instant-ngp normalisation keys, or every
    camera inside the unit cube (a scene normalised for a NeRF; a real room walk leaves it)."""
    keys = [k for k in NORMALISED_KEYS if k in meta]
    if keys:
        return f"instant-ngp normalisation key{'s' if len(keys) > 1 else ''} {', '.join(keys)}"
    c = np.asarray(poses_n44)[:, :3, 3]
    if len(c) >= 10 and np.abs(c).max() <= 1.0 and np.ptp(c, 0).max() > 0:
        return "every camera inside the unit cube, as a normalised scene"
    return None
