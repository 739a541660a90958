"""Writers for the supported layouts (the inverse of the readers).

Used to build small scans in tests and to export any :class:`Scan`-like data to a layout the
official tools read. Inputs: colour uint8 [N, H, W, 3] (or a list), depth float metres [N, h, w]
with NaN/0 invalid (optional), poses ``world_T_cam`` [N, 4, 4] (camera-to-world, OpenCV axes),
K [3, 3] pixels at the colour resolution (ScanNet/SensReader: at the depth resolution, as the
official code assumes). Every file is written atomically (temp file, then ``os.replace``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from simplerecon.core.geometry import invert_pose
from simplerecon.core.image import depth_to_uint16, write_depth_png  # noqa: F401  (re-exported here)
from simplerecon.core.io import atomic_path, atomic_write_text
from simplerecon.data.formats.sevenscenes import WORLD_ROTATION


def write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    atomic_write_text(path, text)


def write_matrix(path: Path, M: np.ndarray) -> None:
    """Write a 2-D matrix as text rows (``-inf``/``nan`` kept, as ScanNet does)."""
    M = np.atleast_2d(np.asarray(M, dtype=np.float64))
    write_text(
        path, "\n".join(" ".join(repr(float(x)) if not math.isfinite(x) else f"{x:.9g}" for x in r) for r in M) + "\n"
    )


def write_image(path: Path, img: np.ndarray) -> None:
    """Write a uint8 RGB image (format from the suffix)."""
    path = Path(path)
    fmt = {"jpg": "JPEG", "jpeg": "JPEG", "png": "PNG"}[path.suffix.lower().lstrip(".")]
    im = Image.fromarray(np.asarray(img, dtype=np.uint8))
    opts = {"quality": 95} if fmt == "JPEG" else {}
    with atomic_path(path) as tmp:
        im.save(tmp, format=fmt, **opts)


def _K44(K: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = np.asarray(K)[:3, :3]
    return out


def write_scannet(
    out_root: Path,
    scene: str,
    colors: Sequence[np.ndarray],
    poses: np.ndarray,
    K: np.ndarray,
    depths: Sequence[np.ndarray] | None = None,
) -> Path:
    """Write ``<out_root>/<scene>`` in the official ScanNet exported layout; returns the folder.

    ``K`` is the intrinsics at the depth resolution (= colour resolution when no depth).
    """
    d = Path(out_root) / scene
    sd = d / "sensor_data"
    h, w = depths[0].shape if depths is not None else colors[0].shape[:2]
    ch, cw = colors[0].shape[:2]
    for i, (c, T) in enumerate(zip(colors, poses)):
        write_image(sd / f"frame-{i:06d}.color.jpg", c)
        write_matrix(sd / f"frame-{i:06d}.pose.txt", T)
        if depths is not None:
            write_depth_png(sd / f"frame-{i:06d}.depth.png", depths[i])
    meta = {
        "colorWidth": cw,
        "colorHeight": ch,
        "depthWidth": w,
        "depthHeight": h,
        "numColorFrames": len(colors),
        "numDepthFrames": len(colors) if depths is not None else 0,
    }
    write_text(d / f"{scene}.txt", "".join(f"{k} = {v}\n" for k, v in meta.items()))
    write_matrix(d / "intrinsic" / "intrinsic_depth.txt", _K44(K))
    return d


def write_sensreader(
    out_root: Path,
    scene: str,
    colors: Sequence[np.ndarray],
    poses: np.ndarray,
    K: np.ndarray,
    depths: Sequence[np.ndarray] | None = None,
) -> Path:
    """Write ``<out_root>/<scene>`` as SensReader exports it (color/ depth/ pose/ intrinsic/)."""
    d = Path(out_root) / scene
    for i, (c, T) in enumerate(zip(colors, poses)):
        write_image(d / "color" / f"{i}.jpg", c)
        write_matrix(d / "pose" / f"{i}.txt", T)
        if depths is not None:
            write_depth_png(d / "depth" / f"{i}.png", depths[i])
    write_matrix(d / "intrinsic" / ("intrinsic_depth.txt" if depths is not None else "intrinsic_color.txt"), _K44(K))
    return d


def write_sevenscenes(
    out_root: Path,
    scene: str,
    seq: str,
    colors: Sequence[np.ndarray],
    poses: np.ndarray,
    depths: Sequence[np.ndarray] | None = None,
    projected: bool = True,
    undo_world_rotation: bool = True,
) -> Path:
    """Write ``<out_root>/<scene>/<seq>`` in the 7-Scenes layout; returns the sequence folder.

    With ``undo_world_rotation`` the poses are given in the reader's z-up world and the inverse of
    the reader's Rx(π/2) rotation is applied before writing, so reading them back round-trips.
    """
    d = Path(out_root) / scene / seq
    for i, (c, T) in enumerate(zip(colors, poses)):
        stem = d / f"frame-{i:06d}"
        write_image(Path(f"{stem}.color.png"), c)
        T = invert_pose(WORLD_ROTATION) @ T if undo_world_rotation else T
        write_matrix(Path(f"{stem}.pose.txt"), T)
        if depths is not None:
            write_depth_png(Path(f"{stem}.depth.proj.png" if projected else f"{stem}.depth.png"), depths[i])
    return d


def write_generic(
    out_dir: Path,
    colors: Sequence[np.ndarray],
    poses: np.ndarray,
    K: np.ndarray,
    depths: Sequence[np.ndarray] | None = None,
    single_pose_file: bool = False,
    stems: Sequence[str] | None = None,
) -> Path:
    """Write a generic folder (images/, K.txt, poses/ or poses.txt, depth/); returns it."""
    d = Path(out_dir)
    stems = list(stems) if stems is not None else [f"{i:05d}" for i in range(len(colors))]
    for s, c in zip(stems, colors):
        write_image(d / "images" / f"{s}.png", c)
    if single_pose_file:
        write_matrix(d / "poses.txt", np.asarray(poses).reshape(-1, 16))
    else:
        for s, T in zip(stems, poses):
            write_matrix(d / "poses" / f"{s}.txt", T)
    write_matrix(d / "K.txt", np.asarray(K)[:3, :3])
    if depths is not None:
        for s, dep in zip(stems, depths):
            write_depth_png(d / "depth" / f"{s}.png", dep)
    return d


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a 3x3 rotation (the inverse of the COLMAP reader's)."""
    R = np.asarray(R, np.float64)
    m = (
        np.array(
            [
                [R[0, 0] - R[1, 1] - R[2, 2], R[1, 0] + R[0, 1], R[2, 0] + R[0, 2], R[2, 1] - R[1, 2]],
                [R[1, 0] + R[0, 1], R[1, 1] - R[0, 0] - R[2, 2], R[2, 1] + R[1, 2], R[0, 2] - R[2, 0]],
                [R[2, 0] + R[0, 2], R[2, 1] + R[1, 2], R[2, 2] - R[0, 0] - R[1, 1], R[1, 0] - R[0, 1]],
                [R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], R[0, 0] + R[1, 1] + R[2, 2]],
            ]
        )
        / 3.0
    )
    w, v = np.linalg.eigh(m)
    x, y, z, qw = v[:, np.argmax(w)]
    q = np.array([qw, x, y, z])
    return q if q[0] >= 0 else -q


def write_colmap_text(
    out_dir: Path,
    colors: Sequence[np.ndarray],
    poses: np.ndarray,
    K: np.ndarray,
    stems: Sequence[str] | None = None,
    pose_scale: float = 1.0,
) -> Path:
    """Write a COLMAP text model scan (images/, sparse/0/cameras|images|points3D.txt, one PINHOLE camera);
    positions are multiplied by ``pose_scale`` (model units per metre: COLMAP's own models have no metric
    scale). Returns the folder."""
    d = Path(out_dir)
    stems = list(stems) if stems is not None else [f"{i:05d}" for i in range(len(colors))]
    h, w = np.asarray(colors[0]).shape[:2]
    rows = []
    for i, (s, c, T) in enumerate(zip(stems, colors, poses), start=1):
        write_image(d / "images" / f"{s}.png", c)
        cam_T_world = invert_pose(np.asarray(T, np.float64))
        q, t = rotation_to_quaternion(cam_T_world[:3, :3]), cam_T_world[:3, 3] * pose_scale
        rows += [" ".join([str(i), *(f"{v:.12g}" for v in (*q, *t)), "1", f"{s}.png"]), ""]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    model = d / "sparse" / "0"
    write_text(model / "cameras.txt", f"1 PINHOLE {w} {h} {fx:.12g} {fy:.12g} {cx:.12g} {cy:.12g}\n")
    write_text(model / "images.txt", "\n".join(rows) + "\n")
    write_text(model / "points3D.txt", "")
    return d
