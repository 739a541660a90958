"""TUM RGB-D reader (``format="tum"``): the sequences of the TUM RGB-D benchmark.

Layout (as the benchmark publishes it)::

    <scan>/rgb.txt            "timestamp filename" per colour image (# comments)
    <scan>/depth.txt          "timestamp filename" per depth image
    <scan>/groundtruth.txt    "timestamp tx ty tz qx qy qz qw": the colour camera's optical centre in
                              the motion-capture world (camera-to-world; quaternion x, y, z, w)
    <scan>/rgb/*.png, <scan>/depth/*.png   depth: uint16, 5000 units per metre, 0 = missing
    <scan>/K.txt              optional: intrinsics at the images' size overriding the published ones

Timestamps are associated as the benchmark's ``associate.py`` does (closest pairs within 0.02 s,
each used once) for depth; a pose is interpolated between the two ground-truth samples around the
image (linear in position, spherical in rotation) when both lie within 0.05 s, else the image is
dropped. The published intrinsics of the Kinect of each recording (``freiburg1/2/3`` in the folder
name) are used with their distortion, which is undone on load; another name uses the ROS default
(525, 525, 319.5, 239.5) with a warning. As for ScanNet, the principal point is used as published.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from simplerecon.core.camera import Distortion
from simplerecon.core.errors import ScanError, SimpleReconWarning
from simplerecon.core.geometry import make_K
from simplerecon.data.formats._common import FrameEntry, build_frames
from simplerecon.data.scan import Scan, assemble_scan, image_size, read_intrinsics_file, read_text_file

__all__ = ["is_tum", "read_tum", "TUM_CAMERAS", "associate"]

TUM_SIZE = (640, 480)
TUM_DEPTH_SCALE = 5000.0
#: Published colour-camera calibration: (fx, fy, cx, cy), distortion d0..d4 (OpenCV k1 k2 p1 p2 k3).
TUM_CAMERAS = {
    "freiburg1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "freiburg2": ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "freiburg3": ((535.4, 539.2, 320.1, 247.6), (0.0, 0.0, 0.0, 0.0, 0.0)),
}
ROS_DEFAULT = (525.0, 525.0, 319.5, 239.5)
MAX_DEPTH_DT = 0.02  # associate.py's default max_difference (s)
MAX_POSE_GAP = 0.05  # ground-truth samples farther than this from the image: no pose (s)


def is_tum(path: Path) -> bool:
    """True if ``path`` holds ``rgb.txt`` and ``groundtruth.txt``."""
    p = Path(path)
    return (p / "rgb.txt").is_file() and (p / "groundtruth.txt").is_file()


def _rows(path: Path, n_min: int) -> list[list[str]]:
    rows = []
    for n, line in enumerate(read_text_file(path, "TUM list").splitlines(), 1):
        if line.strip() and not line.lstrip().startswith("#"):
            f = line.split()
            if len(f) < n_min:
                raise ScanError(f"{path}:{n}: expected at least {n_min} fields, got {line!r}")
            rows.append(f)
    return rows


def associate(a: np.ndarray, b: np.ndarray, max_dt: float) -> dict[int, int]:
    """Index pairs ``{i: j}`` of timestamps ``a[i]``, ``b[j]`` closer than ``max_dt``: the closest pairs
    first, each timestamp used once (the benchmark's association rule)."""
    if len(a) == 0 or len(b) == 0:
        return {}
    j = np.searchsorted(b, a)
    cand = []
    for i, jj in enumerate(j):
        for k in (jj - 1, jj, jj + 1):
            if 0 <= k < len(b) and abs(a[i] - b[k]) < max_dt:
                cand.append((abs(a[i] - b[k]), i, k))
    out, used = {}, set()
    for _, i, k in sorted(cand):
        if i not in out and k not in used:
            out[i] = k
            used.add(k)
    return out


def _interpolated_poses(t: np.ndarray, gt: np.ndarray) -> list[np.ndarray | None]:
    """Camera-to-world 4×4 at times ``t`` from ground-truth rows [N, 8] (t, tx ty tz, qx qy qz qw)."""
    order = np.argsort(gt[:, 0])
    gt = gt[order]
    times, rots = gt[:, 0], Rotation.from_quat(gt[:, 4:8])
    slerp = Slerp(times, rots) if len(times) > 1 else None
    out: list[np.ndarray | None] = []
    for ti in t:
        k = int(np.searchsorted(times, ti))
        lo, hi = max(k - 1, 0), min(k, len(times) - 1)
        if abs(times[lo] - ti) > MAX_POSE_GAP or abs(times[hi] - ti) > MAX_POSE_GAP:
            near = lo if abs(times[lo] - ti) <= abs(times[hi] - ti) else hi
            out.append(_pose(gt[near, 1:4], rots[near]) if abs(times[near] - ti) < MAX_DEPTH_DT else None)
            continue
        if lo == hi or slerp is None:
            out.append(_pose(gt[lo, 1:4], rots[lo]))
            continue
        w = (ti - times[lo]) / (times[hi] - times[lo])
        out.append(_pose((1 - w) * gt[lo, 1:4] + w * gt[hi, 1:4], slerp([ti])[0]))
    return out


def _pose(t: np.ndarray, r: Rotation) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = r.as_matrix()
    T[:3, 3] = t
    return T


def _camera(root: Path) -> tuple[np.ndarray, Distortion | None]:
    if (root / "K.txt").is_file():
        return read_intrinsics_file(root / "K.txt")[:3, :3], None
    m = re.search(r"freiburg[123]", root.name)
    if m is None:
        warnings.warn(
            f"{root}: no freiburg1/2/3 in the folder name and no K.txt: using the ROS default intrinsics "
            f"{ROS_DEFAULT}; put the camera's K (at the images' size) in {root / 'K.txt'}",
            SimpleReconWarning,
            stacklevel=4,
        )
        return make_K(*ROS_DEFAULT, size4=False), None
    (fx, fy, cx, cy), d = TUM_CAMERAS[m.group(0)]
    dist = Distortion("OPENCV5", d)
    return make_K(fx, fy, cx, cy, size4=False), None if dist.is_identity else dist


def read_tum(path: Path) -> Scan:
    """Read a TUM RGB-D sequence folder (see the module docstring)."""
    root = Path(path)
    rgb = _rows(root / "rgb.txt", 2)
    depth = _rows(root / "depth.txt", 2) if (root / "depth.txt").is_file() else []
    try:
        gt = np.array([[float(v) for v in r[:8]] for r in _rows(root / "groundtruth.txt", 8)])
    except ValueError:
        raise ScanError(f"{root / 'groundtruth.txt'}: expected 'timestamp tx ty tz qx qy qz qw' numbers") from None
    t_rgb = np.array([float(r[0]) for r in rgb])
    t_depth = np.array([float(r[0]) for r in depth])
    pairs = associate(t_rgb, t_depth, MAX_DEPTH_DT)
    poses = _interpolated_poses(t_rgb, gt) if len(gt) else [None] * len(rgb)
    K, dist = _camera(root)
    entries = []
    for i, row in enumerate(rgb):
        color = root / row[1]
        d = root / depth[pairs[i]][1] if i in pairs else None
        entries.append(
            FrameEntry(
                frame_id=f"{row[0]}",
                index=i,
                color_path=color if color.is_file() else None,
                pose=poses[i],
                depth_path=d if d is not None and d.is_file() else None,
                depth_expected=bool(depth),
                distortion=dist,
            )
        )
    size = TUM_SIZE
    if (root / "K.txt").is_file():  # the user's calibration, at the images' own size
        first = next((e.color_path for e in entries if e.color_path is not None), None)
        size = image_size(first) if first is not None else TUM_SIZE
    frames, dropped = build_frames(entries, K, size, depth_scale=TUM_DEPTH_SCALE)
    return assemble_scan(root.name, root, frames, dropped, "tum")
