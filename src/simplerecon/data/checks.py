"""Convention checks of a capture, before any network work: poses the wrong way round, other camera axes,
a scale that cannot be metric, rotated images, intrinsics for another image size.

Each finding is one message naming the scan (or file) and the fix; :func:`check_conventions` returns
them and :func:`warn_conventions` emits them as :class:`~simplerecon.core.errors.SimpleReconWarning`.

Pose direction and axes are judged from the data: with depth, each candidate reading of the poses
(as given; inverted; OpenGL axes) re-projects a frame's depth into its neighbour, and the reading whose
depths agree best wins; without depth, the reading whose consecutive frustums overlap (the point 2 m
along one camera's axis seen by the next) wins. A finding needs a clear margin, so ordinary captures
give none.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import numpy as np
from PIL import Image

from simplerecon.core.errors import ScanError, SimpleReconWarning
from simplerecon.core.geometry import invert_pose
from simplerecon.core.io import EmbeddedImage
from simplerecon.data.scan import Frame, Scan

__all__ = ["check_conventions", "warn_conventions", "median_baseline", "READINGS"]

_GL = np.diag([1.0, -1.0, -1.0, 1.0])
#: Candidate readings of a pose file: name -> world_T_cam from the stored matrix.
READINGS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "as given": lambda T: T,
    "world-to-camera (inverted)": invert_pose,
    "OpenGL camera axes": lambda T: T @ _GL,
}
MIN_BASELINE_M, MAX_BASELINE_M = 1e-3, 1.0
_CHECK_SIZE = (64, 48)  # depth maps are compared at this size (width, height): cheap, enough to decide


def median_baseline(scan: Scan, step: int = 1) -> float:
    """Median distance (metres) between the centres of frames ``step`` apart."""
    c = np.stack([f.world_T_cam[:3, 3] for f in scan.frames])
    if len(c) <= step:
        return 0.0
    return float(np.median(np.linalg.norm(c[step:] - c[:-step], axis=1)))


def _pairs(scan: Scan, n: int) -> list[tuple[Frame, Frame]]:
    """Up to ``n`` pairs of frames a little apart (a fifth of the capture, at most 30 frames, at least 1)."""
    frames = scan.frames
    gap = max(1, min(30, len(frames) // 5))
    idx = np.linspace(0, max(0, len(frames) - gap - 1), num=min(n, max(1, len(frames) - gap))).astype(int)
    return [(frames[i], frames[i + gap]) for i in sorted(set(idx.tolist())) if i + gap < len(frames)]


def _project(P_n3: np.ndarray, K: np.ndarray, cam_T_world: np.ndarray, size: tuple[int, int]):
    cam = P_n3 @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
    z = cam[:, 2]
    zs = np.where(z > 1e-6, z, 1.0)
    u, v = K[0, 0] * cam[:, 0] / zs + K[0, 2], K[1, 1] * cam[:, 1] / zs + K[1, 2]
    ok = (z > 1e-6) & (u >= 0) & (u < size[0]) & (v >= 0) & (v < size[1])
    return u, v, z, ok


def _depth_agreement(a: Frame, b: Frame, depths: tuple, read: Callable, size=_CHECK_SIZE) -> float:
    """Fraction of a's depth pixels that land in b's image with b's depth within 5 %; ``depths`` is
    ((depth_a, K_a), (depth_b, K_b)) at ``size``."""
    (da, Ka), (db, Kb) = depths
    vv, uu = np.nonzero(np.isfinite(da))
    if len(uu) < 20:
        return float("nan")
    z = da[vv, uu]
    X = np.stack([(uu + 0.5 - Ka[0, 2]) / Ka[0, 0] * z, (vv + 0.5 - Ka[1, 2]) / Ka[1, 1] * z, z], 1)
    Ta, Tb = read(np.asarray(a.world_T_cam)), read(np.asarray(b.world_T_cam))
    P = X @ Ta[:3, :3].T + Ta[:3, 3]
    u, v, zb, ok = _project(P, Kb, invert_pose(Tb), size)
    d = np.full(len(u), np.nan)
    d[ok] = db[np.clip(v[ok].astype(int), 0, size[1] - 1), np.clip(u[ok].astype(int), 0, size[0] - 1)]
    return float(np.mean(np.abs(d - zb) < 0.05 * zb))  # NaN comparisons count as disagreement


def _pair_depths(pairs: list[tuple[Frame, Frame]]) -> list[tuple] | None:
    """Each pair's depth maps at the check size, each frame read once; None when some cannot be read."""
    loaded: dict = {}
    try:
        for f in {f.frame_id: f for pair in pairs for f in pair}.values():
            loaded[f.frame_id] = f.load_depth(_CHECK_SIZE, in_color=True)
    except ScanError:
        return None
    return [(loaded[a.frame_id], loaded[b.frame_id]) for a, b in pairs]


def _frustum_overlap(a: Frame, b: Frame, read: Callable) -> float:
    """Mean of the fractions of a grid of points 1.5 m and 3 m in front of each camera that the other sees."""
    Ta, Tb = read(np.asarray(a.world_T_cam)), read(np.asarray(b.world_T_cam))
    out = []
    for T0, f0, T1, f1 in ((Ta, a, Tb, b), (Tb, b, Ta, a)):
        (w, h), K = f0.K_size, f0.K
        u, v = np.meshgrid(np.linspace(0.1, 0.9, 5) * w, np.linspace(0.1, 0.9, 5) * h)
        rays = np.stack([(u.ravel() - K[0, 2]) / K[0, 0], (v.ravel() - K[1, 2]) / K[1, 1], np.ones(u.size)], 1)
        X = np.concatenate([rays * 1.5, rays * 3.0])
        P = X @ T0[:3, :3].T + T0[:3, 3]
        out.append(float(np.mean(_project(P, f1.K, invert_pose(T1), f1.K_size)[3])))
    return float(np.mean(out))


def _reading_scores(scan: Scan, n_pairs: int) -> dict[str, float]:
    pairs = _pairs(scan, n_pairs)
    depths = _pair_depths(pairs) if scan.has_depth else None
    scores = {}
    for name, read in READINGS.items():
        if depths is not None:
            vals = [_depth_agreement(a, b, d, read) for (a, b), d in zip(pairs, depths)]
        else:
            vals = [_frustum_overlap(a, b, read) for a, b in pairs]
        vals = [v for v in vals if np.isfinite(v)]
        scores[name] = float(np.mean(vals)) if vals else float("nan")
    return scores


def _pose_findings(scan: Scan, n_pairs: int) -> list[str]:
    if len(scan.frames) < 3:
        return []
    scores = _reading_scores(scan, n_pairs)
    given = scores["as given"]
    best = max(scores, key=lambda k: -1.0 if not np.isfinite(scores[k]) else scores[k])
    if best == "as given" or not np.isfinite(given) or scores[best] < given + 0.25:
        return []
    fix = {
        "world-to-camera (inverted)": "invert the poses (they look world-to-camera; the package wants camera-to-world)",
        "OpenGL camera axes": "multiply each pose by diag(1, -1, -1, 1) (they look like OpenGL camera axes; the "
        "package wants OpenCV: x right, y down, z forward)",
    }[best]
    return [
        f"scan {scan.name} ({scan.root}): consecutive views agree far better with the poses read as {best} "
        f"({scores[best]:.0%} vs {given:.0%} as given): {fix}"
    ]


def _scale_findings(scan: Scan) -> list[str]:
    if len(scan.frames) < 2:
        return []
    b = median_baseline(scan)
    if b < MIN_BASELINE_M and b > 0:
        return [
            f"scan {scan.name}: median baseline between frames is {b * 1000:.3f} mm: the poses cannot be in "
            "metres (a scale file or the capture's scale option fixes it, e.g. scale.txt for COLMAP)"
        ]
    if b > MAX_BASELINE_M:
        return [
            f"scan {scan.name}: median baseline between frames is {b:.2f} m: the poses are likely not in "
            "metres (or frames are far apart); give the metres-per-unit scale (scale.txt for COLMAP)"
        ]
    return []


def _image_findings(scan: Scan) -> list[str]:
    f = scan.frames[0]
    out = []
    try:
        with Image.open(f.color_path.open() if isinstance(f.color_path, EmbeddedImage) else f.color_path) as im:
            orientation = im.getexif().get(0x0112, 1)
            native = im.size
    except OSError:
        return []
    if orientation not in (1, None):
        out.append(
            f"{f.color_path}: EXIF orientation {orientation}: images are used as stored (not rotated); "
            "rotate the files (e.g. `mogrify -auto-orient`) if the intrinsics refer to the rotated image"
        )
    kw, kh = f.K_size
    if (native[0] > native[1]) != (kw > kh) and native[0] != native[1]:
        out.append(
            f"{f.color_path}: the image is {native[0]}x{native[1]} but the intrinsics are for {kw}x{kh}: "
            "a portrait/landscape mix-up; rotate the images or give intrinsics for their orientation"
        )
    elif abs(native[0] / native[1] - kw / kh) > 0.02:
        out.append(
            f"{f.color_path}: image aspect {native[0]}x{native[1]} differs from the intrinsics' {kw}x{kh}: "
            "intrinsics for another image size; give them at the images' size"
        )
    cx, cy = f.K[0, 2] / kw, f.K[1, 2] / kh
    if not (0.25 < cx < 0.75 and 0.25 < cy < 0.75):
        out.append(
            f"scan {scan.name}: the principal point ({f.K[0, 2]:.1f}, {f.K[1, 2]:.1f}) is far from the centre "
            f"of a {kw}x{kh} image: intrinsics for another image size?"
        )
    return out


def check_conventions(scan: Scan, n_pairs: int = 12) -> list[str]:
    """Findings (one message each, naming the scan or file and the fix) about the capture's conventions."""
    return [*_image_findings(scan), *_scale_findings(scan), *_pose_findings(scan, n_pairs)]


def warn_conventions(scan: Scan, n_pairs: int = 12) -> list[str]:
    """:func:`check_conventions`, each finding also emitted as a :class:`SimpleReconWarning`."""
    found = check_conventions(scan, n_pairs)
    for msg in found:
        warnings.warn(msg, SimpleReconWarning, stacklevel=2)
    return found
