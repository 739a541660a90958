"""COLMAP sparse-model reader (``format="colmap"``), text and binary.

Layouts (the model folder holds ``cameras``, ``images`` and ``points3D`` as ``.txt`` or ``.bin``)::

    <scan>/images/<NAME>            the images the model names (NAME may hold sub-folders)
    <scan>/sparse/0/                the model (also ``<scan>/sparse/`` directly); an undistorted
                                    ``dense/`` workspace is a scan folder of this layout too
    <scan>/depth/<stem>.png|.npy    optional metric depth registered to the images
    <scan>/scale.txt                optional: metres per model unit (one number)

Conventions, as COLMAP documents them: ``images`` hold ``cam_from_world`` as a unit quaternion
(QW, QX, QY, QZ) and translation (TX, TY, TZ), camera axes x right, y down, z forward (OpenCV's);
intrinsics are pixels with the image origin at the top-left corner of the top-left pixel (pixel
centres at +0.5, the package's convention). Camera models SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL,
RADIAL, OPENCV, OPENCV_FISHEYE and FULL_OPENCV are read; distortion is undone on load.

COLMAP reconstructions have no metric scale. Positions are multiplied by ``scale.txt`` when it is
present; else, with metric ``depth/``, by the median ratio of that depth to the depth of the model's own
points (``points3D``) seen in the frames, with a warning saying so; else the model units are used as
they are, the scan is marked non-metric (``Scan.metric``) and a warning names the file that fixes it.
"""

from __future__ import annotations

import struct
import warnings
from pathlib import Path

import numpy as np

from simplerecon.core.camera import Distortion
from simplerecon.core.errors import ScanError, SimpleReconWarning
from simplerecon.core.geometry import invert_pose, make_K
from simplerecon.data.formats._common import FrameEntry, build_frames, natural_key
from simplerecon.data.scan import Scan, assemble_scan, read_text_file

__all__ = ["is_colmap", "read_colmap", "model_folder", "read_cameras", "read_images", "quaternion_to_rotation"]

# COLMAP model id -> (name, number of parameters)
CAMERA_MODELS = {
    0: ("SIMPLE_PINHOLE", 3),
    1: ("PINHOLE", 4),
    2: ("SIMPLE_RADIAL", 4),
    3: ("RADIAL", 5),
    4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8),
    6: ("FULL_OPENCV", 12),
}
_MODEL_IDS = {name: (mid, n) for mid, (name, n) in CAMERA_MODELS.items()}


def model_folder(scan: Path) -> Path | None:
    """The folder holding the model files (``sparse/0`` or ``sparse``), or None."""
    for cand in (scan / "sparse" / "0", scan / "sparse"):
        if any((cand / f"cameras{ext}").is_file() for ext in (".bin", ".txt")):
            return cand
    return None


def is_colmap(path: Path) -> bool:
    """True if ``path`` holds ``images/`` and a COLMAP model under ``sparse/``."""
    p = Path(path)
    return (p / "images").is_dir() and model_folder(p) is not None


def quaternion_to_rotation(qw: float, qx: float, qy: float, qz: float) -> np.ndarray:
    """3×3 rotation of a (normalised) Hamilton quaternion (w, x, y, z), as COLMAP stores it."""
    q = np.array([qw, qx, qy, qz], np.float64)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _camera(model: str, width: int, height: int, p: list[float], where: str):
    """(K [3, 3], (w, h), distortion or None) of a COLMAP camera."""
    if model == "SIMPLE_PINHOLE":
        return make_K(p[0], p[0], p[1], p[2], size4=False), (width, height), None
    if model == "PINHOLE":
        return make_K(p[0], p[1], p[2], p[3], size4=False), (width, height), None
    if model in ("SIMPLE_RADIAL", "RADIAL"):
        dist = Distortion(model, tuple(p[3:]))
        return make_K(p[0], p[0], p[1], p[2], size4=False), (width, height), dist
    if model in ("OPENCV", "OPENCV_FISHEYE", "FULL_OPENCV"):
        dist = Distortion(model, tuple(p[4:]))
        return make_K(p[0], p[1], p[2], p[3], size4=False), (width, height), dist
    raise ScanError(f"{where}: camera model {model} is not supported ({', '.join(_MODEL_IDS)})")


def _read_cameras_txt(path: Path) -> dict[int, tuple]:
    cams = {}
    for n, line in enumerate(read_text_file(path, "COLMAP cameras").splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        f = line.split()
        try:
            cams[int(f[0])] = (f[1], int(f[2]), int(f[3]), [float(v) for v in f[4:]])
        except (ValueError, IndexError):
            raise ScanError(f"{path}:{n}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS...") from None
    return cams


def _read_cameras_bin(path: Path) -> dict[int, tuple]:
    data, cams, off = path.read_bytes(), {}, 8
    try:
        (n,) = struct.unpack_from("<Q", data, 0)
        for _ in range(n):
            cid, mid, w, h = struct.unpack_from("<iiQQ", data, off)
            off += 24
            name, k = CAMERA_MODELS.get(mid, (f"model {mid}", 0))
            if k == 0:
                raise ScanError(f"{path}: camera {cid}: unsupported camera model id {mid}")
            cams[cid] = (name, int(w), int(h), list(struct.unpack_from(f"<{k}d", data, off)))
            off += 8 * k
    except struct.error:
        raise ScanError(f"{path}: truncated COLMAP cameras.bin") from None
    return cams


def _read_images_txt(path: Path) -> list[tuple]:
    lines = [ln for ln in read_text_file(path, "COLMAP images").splitlines() if not ln.startswith("#")]
    out = []
    for n in range(0, len(lines) - 1, 2):  # an image line, then its 2D points line
        f = lines[n].split()
        if not f:
            continue
        try:
            q, t = [float(v) for v in f[1:5]], [float(v) for v in f[5:8]]
            out.append((int(f[0]), q, t, int(f[8]), " ".join(f[9:])))
        except (ValueError, IndexError):
            raise ScanError(
                f"{path}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {lines[n]!r}"
            ) from None
    return out


def _read_images_bin(path: Path) -> list[tuple]:
    data, out, off = path.read_bytes(), [], 8
    try:
        (n,) = struct.unpack_from("<Q", data, 0)
        for _ in range(n):
            iid, qw, qx, qy, qz, tx, ty, tz, cid = struct.unpack_from("<i7di", data, off)
            off += 64
            end = data.index(b"\x00", off)
            name = data[off:end].decode()
            (npts,) = struct.unpack_from("<Q", data, end + 1)
            off = end + 1 + 8 + 24 * npts  # points2D: x, y (double), point3D_id (int64)
            out.append((iid, [qw, qx, qy, qz], [tx, ty, tz], cid, name))
    except (struct.error, ValueError):
        raise ScanError(f"{path}: truncated COLMAP images.bin") from None
    return out


def read_cameras(model: Path) -> dict[int, tuple]:
    """``{camera_id: (model name, width, height, params)}`` of ``cameras.bin`` or ``cameras.txt``."""
    return (
        _read_cameras_bin(model / "cameras.bin")
        if (model / "cameras.bin").is_file()
        else _read_cameras_txt(model / "cameras.txt")
    )


def read_images(model: Path) -> list[tuple]:
    """``[(image_id, qvec (w, x, y, z), tvec, camera_id, name)]`` of ``images.bin`` or ``images.txt``."""
    return (
        _read_images_bin(model / "images.bin")
        if (model / "images.bin").is_file()
        else _read_images_txt(model / "images.txt")
    )


def _scale(root: Path) -> float | None:
    f = root / "scale.txt"
    if not f.is_file():
        return None
    try:
        s = float(read_text_file(f, "scale").split()[0])
    except (ValueError, IndexError):
        raise ScanError(f"{f}: expected one number (metres per model unit)") from None
    if not s > 0:
        raise ScanError(f"{f}: the scale must be positive, got {s}")
    return s


def _entries(root: Path, model: Path) -> list[FrameEntry]:
    cams = {cid: _camera(*c, where=f"{model}: camera {cid}") for cid, c in read_cameras(model).items()}
    entries = []
    for iid, q, t, cid, name in read_images(model):
        if cid not in cams:
            raise ScanError(f"{model}: image {name} names camera {cid}, which cameras does not define")
        K, size, dist = cams[cid]
        cam_from_world = np.eye(4)
        cam_from_world[:3, :3] = quaternion_to_rotation(*q)
        cam_from_world[:3, 3] = t
        color = root / "images" / name
        stem = Path(name).with_suffix("")
        depth = next((d for d in (root / "depth" / f"{stem}.png", root / "depth" / f"{stem}.npy") if d.is_file()), None)
        entries.append(
            FrameEntry(
                str(stem),
                iid,
                color if color.is_file() else None,
                invert_pose(cam_from_world),
                depth,
                False,
                K,
                size,
                dist,
            )
        )
    entries.sort(key=lambda e: natural_key(e.frame_id))
    for i, e in enumerate(entries):
        e.index = i
    return entries


def read_points3d(model: Path) -> np.ndarray:
    """World points [N, 3] (model units) of ``points3D.bin`` / ``points3D.txt``; empty if there is none."""
    if (model / "points3D.bin").is_file():
        data, pts, off = (model / "points3D.bin").read_bytes(), [], 8
        try:
            (n,) = struct.unpack_from("<Q", data, 0)
            for _ in range(n):
                x, y, z = struct.unpack_from("<3d", data, off + 8)
                (track,) = struct.unpack_from("<Q", data, off + 43)
                off += 51 + 8 * track  # id, xyz, rgb, error, track length, (image id, point2D index) pairs
                pts.append((x, y, z))
        except struct.error:
            raise ScanError(f"{model / 'points3D.bin'}: truncated COLMAP points3D.bin") from None
        return np.asarray(pts, np.float64).reshape(-1, 3)
    if (model / "points3D.txt").is_file():
        rows = [
            ln.split()[1:4]
            for ln in read_text_file(model / "points3D.txt", "COLMAP points").splitlines()
            if ln.strip() and not ln.startswith("#")
        ]
        try:
            return np.asarray(rows, np.float64).reshape(-1, 3)
        except ValueError:
            raise ScanError(f"{model / 'points3D.txt'}: expected POINT3D_ID X Y Z ...") from None
    return np.zeros((0, 3))


def scale_from_depth(frames, points_n3: np.ndarray, max_frames: int = 20) -> float | None:
    """Metres per model unit: the median ratio of metric depth to the model points' depth where both
    exist (up to ``max_frames`` frames); None without enough agreement (under 50 samples)."""
    ratios = []
    step = max(1, len(frames) // max_frames)
    for f in frames[::step]:
        if f.depth_path is None or len(points_n3) == 0:
            continue
        depth, K = f.load_depth(size=f.K_size, in_color=True)
        cam = points_n3 @ invert_pose(f.world_T_cam)[:3, :3].T + invert_pose(f.world_T_cam)[:3, 3]
        z = cam[:, 2]
        front = z > 1e-9
        u = np.floor(K[0, 0] * cam[front, 0] / z[front] + K[0, 2]).astype(int)
        v = np.floor(K[1, 1] * cam[front, 1] / z[front] + K[1, 2]).astype(int)
        ok = (u >= 0) & (u < depth.shape[1]) & (v >= 0) & (v < depth.shape[0])
        d = depth[v[ok], u[ok]]
        good = np.isfinite(d)
        ratios.append(d[good] / z[front][ok][good])
    r = np.concatenate(ratios) if ratios else np.zeros(0)
    return float(np.median(r)) if r.size >= 50 else None


def read_colmap(path: Path) -> Scan:
    """Read a COLMAP model folder (see the module docstring)."""
    root = Path(path)
    model = model_folder(root)
    if model is None:
        raise ScanError(f"{root}: no COLMAP model (sparse/0/cameras.bin|txt or sparse/cameras.bin|txt)")
    entries = _entries(root, model)
    scale = _scale(root)
    first = next((e.depth_path for e in entries if e.depth_path is not None), None)
    depth_scale = 1.0 if first is not None and first.suffix == ".npy" else 1000.0
    if scale is None and first is not None:
        frames, _ = build_frames(entries, None, None, depth_scale=depth_scale)
        scale = scale_from_depth(frames, read_points3d(model))
        if scale is not None:
            warnings.warn(
                f"{root}: no scale.txt: the COLMAP model's scale was estimated from the capture's metric depth "
                f"({scale:.6g} m per model unit); write the scale to scale.txt to set it",
                SimpleReconWarning,
                stacklevel=3,
            )
    metric = scale is not None
    if scale is None:
        warnings.warn(
            f"{root}: COLMAP models have no metric scale and no scale.txt was found: the poses are in model "
            "units; `reconstruct` estimates the scale with the network (or pass --scale, or write the metres per "
            "model unit to scale.txt in the scan folder).",
            SimpleReconWarning,
            stacklevel=3,
        )
        scale = 1.0
    for e in entries:
        if isinstance(e.pose, np.ndarray):
            e.pose = e.pose.copy()
            e.pose[:3, 3] *= scale
    frames, dropped = build_frames(entries, None, None, depth_scale=depth_scale)
    scan = assemble_scan(root.name, root, frames, dropped, "colmap")
    if not metric:
        scan.metric, scan.metric_note = False, f"{model} (COLMAP model without scale.txt or depth)"
    return scan
