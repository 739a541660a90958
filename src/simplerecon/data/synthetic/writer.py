"""Write synthetic captures in the official ScanNetv2 exported layout.

::

    <scene>/sensor_data/frame-%06d.color.jpg   colour, JPEG
    <scene>/sensor_data/frame-%06d.depth.png   uint16 millimetres, 0 = invalid
    <scene>/sensor_data/frame-%06d.pose.txt    4×4 world_T_cam (camera -> world)
    <scene>/intrinsic/intrinsic_depth.txt      4×4 K at depthWidth × depthHeight (= colour size)
    <scene>/intrinsic/intrinsic_color.txt      4×4 K at colorWidth × colorHeight
    <scene>/intrinsic/extrinsic_{color,depth}.txt  identity
    <scene>/<scene>_full.ply                   the whole room (world metres, vertex colours)
    <scene>/<scene>_vh_clean_2.ply             ground-truth mesh: the part of the room the frames'
                                               depth observed (like ScanNet's), written at the end
    <scene>/synth_summary.json                 how the frames were rendered: the renderer, and
                                               which frames were ray cast instead and why
    <scene>/<scene>.txt                        ``key = value`` metadata, written last

Every file is written atomically (temporary file in the same folder, then ``os.replace``), so an
interrupted run never leaves a half-written frame.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from PIL import Image

from simplerecon.core.io import atomic_write_bytes  # re-exported (public name of this module, in __all__)
from simplerecon.core.mesh import subdivide_mesh

__all__ = [
    "atomic_write_bytes",
    "frame_paths",
    "frame_done",
    "write_frame",
    "write_intrinsics",
    "write_metadata",
    "write_mesh",
    "scene_name",
    "SUMMARY_NAME",
    "read_summary",
    "record_raycast_frames",
    "write_summary",
    "full_mesh_path",
    "gt_mesh_path",
]


def scene_name(seed: int) -> str:
    """Folder name of the scene generated from ``seed``."""
    return f"synth_{int(seed):05d}"


def frame_paths(scene_dir: Path, i: int) -> dict[str, Path]:
    """The files of frame ``i``: ``{"color": .jpg, "depth": .png, "pose": .txt}``."""
    stem = Path(scene_dir) / "sensor_data" / f"frame-{i:06d}"
    return {"color": Path(f"{stem}.color.jpg"), "depth": Path(f"{stem}.depth.png"), "pose": Path(f"{stem}.pose.txt")}


def frame_done(scene_dir: Path, i: int) -> bool:
    """True if all three files of frame ``i`` exist (each was written atomically)."""
    return all(p.is_file() for p in frame_paths(scene_dir, i).values())


def _matrix_text(M: np.ndarray, fmt: str) -> str:
    return "".join(" ".join(fmt % v for v in row) + "\n" for row in np.asarray(M, np.float64))


def write_frame(
    scene_dir: Path, i: int, color: np.ndarray, depth_m: np.ndarray, world_T_cam: np.ndarray, jpeg_quality: int = 90
) -> None:
    """Write frame ``i``: colour uint8 [H, W, 3], depth float [H, W] metres (NaN/<=0 invalid ->
    0), pose 4×4 camera -> world. The pose is written last, so a frame with a pose file is
    complete."""
    p = frame_paths(scene_dir, i)
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(color)).save(
        buf, format="JPEG", quality=int(jpeg_quality), subsampling=2, optimize=False
    )
    atomic_write_bytes(p["color"], buf.getvalue())
    d = np.where(np.isfinite(depth_m) & (depth_m > 0), np.round(np.asarray(depth_m, np.float64) * 1000.0), 0)
    buf = io.BytesIO()
    Image.fromarray(np.clip(d, 0, 65535).astype(np.uint16)).save(buf, format="PNG", compress_level=3)
    atomic_write_bytes(p["depth"], buf.getvalue())
    atomic_write_bytes(p["pose"], _matrix_text(world_T_cam, "%.9f").encode())


def write_intrinsics(scene_dir: Path, K: np.ndarray) -> None:
    """4×4 intrinsics (pixels, pixel-corner origin) for colour and depth, identity extrinsics."""
    K4 = np.eye(4)
    K4[:3, :3] = np.asarray(K, np.float64)[:3, :3]
    d = Path(scene_dir) / "intrinsic"
    for name in ("intrinsic_depth.txt", "intrinsic_color.txt"):
        atomic_write_bytes(d / name, _matrix_text(K4, "%.6f").encode())
    for name in ("extrinsic_depth.txt", "extrinsic_color.txt"):
        atomic_write_bytes(d / name, _matrix_text(np.eye(4), "%.6f").encode())


def write_metadata(scene_dir: Path, K: np.ndarray, width: int, height: int, n_frames: int, scene_type: str) -> None:
    """``<scene>.txt`` in ScanNet's ``key = value`` format."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    eye = " ".join(f"{v:g}" for v in np.eye(4).ravel())
    lines = [
        f"axisAlignment = {eye}",
        f"colorHeight = {height}",
        f"colorToDepthExtrinsics = {eye}",
        f"colorWidth = {width}",
        f"depthHeight = {height}",
        f"depthWidth = {width}",
        f"fx_color = {fx:.6f}",
        f"fx_depth = {fx:.6f}",
        f"fy_color = {fy:.6f}",
        f"fy_depth = {fy:.6f}",
        f"mx_color = {cx:.6f}",
        f"mx_depth = {cx:.6f}",
        f"my_color = {cy:.6f}",
        f"my_depth = {cy:.6f}",
        f"numColorFrames = {n_frames}",
        f"numDepthFrames = {n_frames}",
        "numIMUmeasurements = 0",
        f"sceneType = {scene_type}",
        "generator = simplerecon.data.synthetic",
    ]
    scene_dir = Path(scene_dir)
    atomic_write_bytes(scene_dir / f"{scene_dir.name}.txt", ("\n".join(lines) + "\n").encode())


def full_mesh_path(scene_dir: Path) -> Path:
    """``<scene>/<scene>_full.ply``: the complete room mesh."""
    return Path(scene_dir) / f"{Path(scene_dir).name}_full.ply"


def gt_mesh_path(scene_dir: Path) -> Path:
    """``<scene>/<scene>_vh_clean_2.ply``: the observed part (the evaluation GT)."""
    return Path(scene_dir) / f"{Path(scene_dir).name}_vh_clean_2.ply"


def write_mesh(scene_dir: Path, mesh: trimesh.Trimesh, max_edge: float | None = 0.1) -> Path:
    """The whole-room mesh as binary PLY ``<scene>/<scene>_full.ply``; long edges are subdivided to
    at most ``max_edge`` metres (None: not at all) so that vertex-based metrics see the whole
    surface. Returns the path written."""
    if max_edge:
        mesh = subdivide_mesh(mesh, max_edge)
    out = full_mesh_path(scene_dir)
    atomic_write_bytes(out, trimesh.exchange.ply.export_ply(mesh, encoding="binary"))
    return out


SUMMARY_NAME = "synth_summary.json"


def read_summary(scene_dir: Path) -> dict[str, Any]:
    """The scene's ``synth_summary.json`` (``{}`` if absent or unreadable): ``frames``, ``renderer``
    (the backend of every frame not listed), ``renderer_note`` (why that backend, when not GL) and
    ``raycast_frames`` (``[{"frame", "cause", "detail", ...}]``: frames ray cast instead, and why)."""
    try:
        out = json.loads((Path(scene_dir) / SUMMARY_NAME).read_text())
    except (OSError, ValueError):
        return {}
    return out if isinstance(out, dict) else {}


def write_summary(scene_dir: Path, summary: dict[str, Any]) -> None:
    """Write ``synth_summary.json`` (keys sorted, ray-cast frames in frame order, so that the same
    run gives the same bytes)."""
    out = dict(summary)
    out["raycast_frames"] = sorted(out.get("raycast_frames", []), key=lambda r: int(r["frame"]))
    atomic_write_bytes(Path(scene_dir) / SUMMARY_NAME, (json.dumps(out, indent=1, sort_keys=True) + "\n").encode())


def record_raycast_frames(scene_dir: Path, records: list[dict[str, Any]]) -> None:
    """Add ``records`` (``{"frame": i, "cause": ..., "detail": ...}``) to the scene's summary at once,
    replacing older records of the same frames, so that a resumed run still knows which frames
    were ray cast."""
    summary = read_summary(scene_dir)
    new = {int(r["frame"]) for r in records}
    kept = [r for r in summary.get("raycast_frames", []) if int(r["frame"]) not in new]
    summary["raycast_frames"] = kept + [dict(r, frame=int(r["frame"])) for r in records]
    write_summary(scene_dir, summary)
