"""The one type every capture format is read into: a :class:`Scan` of :class:`Frame` s.

A frame knows where its files are and its calibration; pixels are loaded lazily, at any
requested resolution, with the intrinsics rescaled to match.

Conventions: ``world_T_cam`` is camera-to-world (X_w = world_T_cam @ X_c), OpenCV camera axes
(x right, y down, z forward), metres. ``K`` is a 3×3 pinhole matrix in pixels for an image of
``K_size`` = (width, height), pixel centres at +0.5. Depth files store ``depth_scale`` units per
metre (uint16 millimetres: 1000); zero, non-finite and out-of-range depth load as NaN. A depth file
that cannot hold depth at its scale (an 8-bit PNG) is a :class:`ScanError` naming it; one whose
values cannot be depth at its scale (all over 65.5 m or all under 2 cm) gives a
:class:`~simplerecon.core.errors.SimpleReconWarning` naming it and the likely scale (once per folder).
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from PIL import Image

from simplerecon.core.camera import Distortion, undistort_image
from simplerecon.core.errors import FrameDroppedWarning, ScanError, SimpleReconWarning
from simplerecon.core.geometry import scale_intrinsics
from simplerecon.core.image import (
    DEFAULT_RESAMPLE,
    Size,
    implausible_depth_values,
    read_depth_raw,
    resize_color,
    resize_nearest,
)
from simplerecon.core.io import EmbeddedImage

log = logging.getLogger(__name__)

__all__ = [
    "Frame",
    "Scan",
    "ScanError",
    "FrameDroppedWarning",
    "Size",
    "resize_nearest",
    "read_depth_raw",
    "warn_implausible_depth",
    "scale_scan",
]


@dataclass(frozen=True)
class Frame:
    """One posed image of a capture.

    Attributes:
        frame_id: identifier as the format names it (ScanNet: "0", "1", ...).
        color_path: path of the colour image.
        K: 3×3 intrinsics (pixels) for an image of ``K_size`` = (width, height).
        K_size: resolution the intrinsics refer to.
        world_T_cam: 4×4 camera-to-world pose (metres, OpenCV axes).
        depth_path: optional depth image path.
        depth_scale: raw depth units per metre (e.g. 1000 for uint16 mm).
        depth_K: optional 3×3 intrinsics of the depth map at ``depth_K_size``; when None the
            depth map is assumed registered to colour and ``K``/``K_size`` are used.
        color_resample: how :meth:`load_color` resizes by default ("bilinear"; the official 7-Scenes
            loader resizes with "bicubic").
        distortion: lens distortion of the colour camera at ``K``/``K_size``
            (:class:`~simplerecon.core.camera.Distortion`), or None for a pinhole camera. Images are
            undistorted on load into the pinhole camera of the same K, so callers always get pinhole
            images; depth registered to colour gets the same undistortion (nearest neighbour).
        color_T_depth: optional 4×4 rigid transform from depth-camera to colour-camera points
            (metres) for a depth map with its own camera (``depth_K``); None: the same centre.
        index: position of the frame in the capture, counting frames that were dropped
            (ScanNet: the frame number). Used to detect gaps (lost tracking); None means
            "same as the position in :attr:`Scan.frames`".
    """

    frame_id: str
    color_path: Path
    K: np.ndarray
    K_size: Size
    world_T_cam: np.ndarray
    depth_path: Path | None = None
    depth_scale: float = 1000.0
    depth_K: np.ndarray | None = None
    depth_K_size: Size | None = None
    index: int | None = None
    color_T_depth: np.ndarray | None = None
    color_resample: str = DEFAULT_RESAMPLE
    distortion: Distortion | None = None

    @property
    def world_T_depth_cam(self) -> np.ndarray:
        """4×4 pose of the depth camera: ``world_T_cam`` composed with ``color_T_depth`` (if any)."""
        if self.color_T_depth is None:
            return self.world_T_cam
        return self.world_T_cam @ np.asarray(self.color_T_depth, dtype=np.float64)

    def K_at(self, size: Size) -> np.ndarray:
        """3×3 colour intrinsics rescaled to an image of ``size`` = (width, height)."""
        return scale_intrinsics(self.K, self.K_size, size)

    def load_color(self, size: Size | None = None, resample: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Colour image as uint8 [H, W, 3] RGB and its 3×3 intrinsics.

        ``size`` = (width, height); None keeps ``K_size`` (the calibrated resolution), resizing the
        file if its native size differs. ``resample`` None: the frame's ``color_resample``.
        """
        size = tuple(size) if size is not None else tuple(self.K_size)
        img = read_color(self.color_path)
        if self.distortion is not None and not self.distortion.is_identity:
            if (img.shape[1], img.shape[0]) != tuple(self.K_size):  # undistort at the calibrated size
                img = resize_color(img, self.K_size, resample or self.color_resample)
            img = undistort_image(img, self.K, self.distortion)
        if img.shape[1] != size[0] or img.shape[0] != size[1]:
            img = resize_color(img, size, resample or self.color_resample)
        return img, self.K_at(size)

    def load_depth(
        self, size: Size | None = None, min_depth: float = 1e-3, max_depth: float = 10.0, in_color: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """Depth as float32 [H, W] metres (NaN where invalid) and its 3×3 intrinsics.

        Resized with nearest neighbour. Valid means ``min_depth < d < max_depth`` (the official
        ScanNet rule is 1e-3 < d < 10 m). ``in_color``: a depth map with its own intrinsics
        (``depth_K``, ``color_T_depth``) is re-projected into the colour camera (:func:`register_depth`),
        pixel for pixel with the colour image; ``size`` then defaults to ``K_size`` and the colour K is
        returned.
        This is what training targets and depth metrics need.
        """
        if in_color and self.depth_K is not None:
            raw, K_native = self.load_depth(None, min_depth, max_depth)
            size = tuple(size) if size is not None else tuple(self.K_size)
            return register_depth(raw, K_native, self.K_at(size), size, self.color_T_depth), self.K_at(size)
        if self.depth_path is None:
            raise ScanError(f"frame {self.frame_id}: no depth file in this scan ({self.color_path.parent})")
        K0, size0 = (self.depth_K, self.depth_K_size) if self.depth_K is not None else (self.K, self.K_size)
        raw = read_depth_raw(self.depth_path, depth_scale=self.depth_scale)  # refuses an 8-bit PNG
        warn_implausible_depth(self.depth_path, raw, self.depth_scale)
        depth = raw.astype(np.float32) / np.float32(self.depth_scale)
        depth[~np.isfinite(depth) | (depth <= min_depth) | (depth >= max_depth)] = np.nan
        native = (depth.shape[1], depth.shape[0])
        if self.distortion is not None and not self.distortion.is_identity and self.depth_K is None:
            # depth registered to a distorted colour camera: the same undistortion, nearest neighbour
            if native != tuple(size0):
                depth = resize_nearest(depth, size0)
            depth = undistort_image(depth, K0, self.distortion, nearest=True)
            native = tuple(size0)
        # Calibration refers to size0; a depth file of another size is first treated as that size.
        size = tuple(size) if size is not None else tuple(size0)
        if native != size:
            depth = resize_nearest(depth, size)
        return depth, scale_intrinsics(K0, size0, size)


#: Folders already warned about by :func:`warn_implausible_depth`.
_DEPTH_WARNED: set[str] = set()


def warn_implausible_depth(path: Path, raw: np.ndarray, depth_scale: float) -> None:
    """A :class:`SimpleReconWarning` naming ``path`` when its raw values cannot be depth at
    ``depth_scale`` (:func:`~simplerecon.core.image.implausible_depth_values`), with the likely
    scale; once per folder, since the files of a folder share their units."""
    problem = implausible_depth_values(raw, depth_scale)
    folder = str(path.parent if hasattr(path, "parent") else Path(path).parent)
    if problem is None or folder in _DEPTH_WARNED:
        return
    _DEPTH_WARNED.add(folder)
    warnings.warn(
        f"{path}: {problem}. Depth read from it is meaningless: its frames drop out of depth scoring and "
        f"mislead training (further depth files in {folder} are not reported)",
        SimpleReconWarning,
        stacklevel=3,
    )


def register_depth(
    depth_hw: np.ndarray,
    K_depth: np.ndarray,
    K_color: np.ndarray,
    size: Size,
    color_T_depth: np.ndarray | None = None,
) -> np.ndarray:
    """Depth [H, W] (metres, NaN invalid) of a depth camera re-projected into a colour camera.

    Every valid depth pixel (centre at +0.5, intrinsics ``K_depth`` at the depth map's own size) is
    back-projected, moved by ``color_T_depth`` (4×4 rigid, depth-camera points to colour-camera
    points, metres; None = the same centre and axes) and projected with ``K_color`` (3×3, for an image
    of ``size`` = (width, height)); each colour pixel keeps the nearest surface (z-buffer) and its
    z-depth in the colour camera. Pixels nothing lands on are NaN.

    The splat is made on a colour grid a little coarser than the depth samples (0.9 colour pixels per
    depth pixel: no pinholes, and each cell's nearest surface is that of about one depth pixel, as the
    official preprocessing at 640×480 with focal 525 vs 585), then resized to ``size`` with nearest
    neighbour, so a small target samples the surface at its pixel centres rather than the nearest
    point of a whole footprint.
    """
    H, W = depth_hw.shape[:2]
    w, h = int(size[0]), int(size[1])
    Kc, Kd = np.asarray(K_color, np.float64)[:3, :3], np.asarray(K_depth, np.float64)[:3, :3]
    density = max(Kc[0, 0] / Kd[0, 0], Kc[1, 1] / Kd[1, 1])  # colour pixels per depth pixel
    sw, sh = max(1, round(0.9 * w / density)), max(1, round(0.9 * h / density))
    if (sw, sh) != (w, h):
        grid = register_depth_grid(depth_hw, Kd, scale_intrinsics(Kc, (w, h), (sw, sh)), (sw, sh), color_T_depth)
        return resize_nearest(grid, (w, h))
    return register_depth_grid(depth_hw, Kd, Kc, (w, h), color_T_depth)


def register_depth_grid(
    depth_hw: np.ndarray, K_depth: np.ndarray, K_color: np.ndarray, size: Size, color_T_depth: np.ndarray | None
) -> np.ndarray:
    """The z-buffered splat of :func:`register_depth` onto exactly the grid ``size`` (may leave holes
    where that grid is finer than the depth samples)."""
    w, h = int(size[0]), int(size[1])
    Kc, Kd = np.asarray(K_color, np.float64)[:3, :3], np.asarray(K_depth, np.float64)[:3, :3]
    v, u = np.nonzero(np.isfinite(depth_hw) & (depth_hw > 0))
    z = depth_hw[v, u].astype(np.float64)
    pts = np.linalg.solve(Kd, np.stack([u + 0.5, v + 0.5, np.ones_like(z)])) * z
    if color_T_depth is not None:
        T = np.asarray(color_T_depth, np.float64)
        pts = T[:3, :3] @ pts + T[:3, 3:4]
    pix = Kc @ pts
    zc = pts[2]
    front = zc > 1e-6
    x = np.floor(pix[0, front] / zc[front]).astype(np.int64)
    y = np.floor(pix[1, front] / zc[front]).astype(np.int64)
    zc = zc[front]
    inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    out = np.full(w * h, np.inf)
    np.minimum.at(out, y[inside] * w + x[inside], zc[inside])
    out[~np.isfinite(out)] = np.nan
    return out.reshape(h, w).astype(np.float32)


def read_text_file(path: Path, what: str) -> str:
    """Text of a small input file; :class:`ScanError` naming the file (as a ``what`` file) if missing or unreadable."""
    try:
        return Path(path).read_text()
    except FileNotFoundError:
        raise ScanError(f"{path}: {what} file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ScanError(f"{path}: cannot read {what} file ({type(e).__name__}: {e})") from None


def read_color(path: Path) -> np.ndarray:
    """Read an image file as uint8 RGB [H, W, 3]; :class:`ScanError` naming the file if unreadable."""
    try:
        with Image.open(path.open() if isinstance(path, EmbeddedImage) else path) as im:
            im.load()
            return np.asarray(im.convert("RGB"))
    except FileNotFoundError:
        raise ScanError(f"{path}: colour image not found") from None
    except Exception as e:  # PIL raises many types for corrupt files
        raise ScanError(f"{path}: cannot read colour image ({type(e).__name__}: {e})") from None


def check_pose(T: np.ndarray, where: str) -> np.ndarray:
    """Validate a pose as a finite 4×4 rigid matrix (last row 0 0 0 1, orthonormal rotation to
    1e-2); returns float64. ``where`` (usually the file) is named in the :class:`ScanError`."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ScanError(f"{where}: pose must be 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ScanError(f"{where}: pose contains NaN or inf")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise ScanError(f"{where}: pose last row must be 0 0 0 1, got {T[3].tolist()}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-2):
        raise ScanError(f"{where}: pose rotation is not orthonormal (not a rigid camera-to-world transform)")
    return T


def read_matrix_file(path: Path, what: str = "matrix") -> np.ndarray:
    """Read a whitespace-separated text matrix (one row per line) as float64 [rows, cols].

    ``nan`` / ``inf`` / ``-inf`` are parsed (ScanNet writes ``-inf`` poses for lost tracking).
    Raises :class:`ScanError` naming the file if it is missing, unreadable, ragged or empty.
    """
    path = Path(path)
    text = read_text_file(path, what)
    rows = []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].replace(",", " ").strip()
        if not line:
            continue
        try:
            rows.append([float(x) for x in line.split()])
        except ValueError:
            raise ScanError(f"{path}:{n}: {what} file holds a non-number: {line[:60]!r}") from None
    if not rows:
        raise ScanError(f"{path}: {what} file is empty")
    if len({len(r) for r in rows}) != 1:
        raise ScanError(f"{path}: {what} file has rows of different lengths {sorted({len(r) for r in rows})}")
    return np.asarray(rows, dtype=np.float64)


def read_pose_file(path: Path) -> np.ndarray:
    """Read one 4×4 ``world_T_cam`` text file and validate it with :func:`check_pose`.

    Raises :class:`ScanError` naming the file when it is missing, not 4×4, holds NaN/inf or is
    not a rigid transform (callers usually turn that into a dropped frame).
    """
    T = read_matrix_file(path, "pose")
    return check_pose(T, str(path))


def read_intrinsics_file(path: Path) -> np.ndarray:
    """Read intrinsics as a 3×3 float64 matrix from a text file holding a 3×3 or 4×4 matrix,
    or one line ``fx fy cx cy`` (pixels). :class:`ScanError` naming the file otherwise."""
    M = read_matrix_file(path, "intrinsics")
    if M.shape == (1, 4):
        fx, fy, cx, cy = M[0]
        M = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    elif M.shape == (4, 4):
        M = M[:3, :3].copy()
    elif M.shape != (3, 3):
        raise ScanError(f"{path}: intrinsics must be 3x3, 4x4 or 'fx fy cx cy', got shape {M.shape}")
    if not np.all(np.isfinite(M)) or M[0, 0] <= 0 or M[1, 1] <= 0:
        raise ScanError(f"{path}: intrinsics must be finite with positive focal lengths, got {M.tolist()}")
    return M


def image_size(path: Path) -> Size:
    """(width, height) of an image file, reading only its header; :class:`ScanError` if unreadable."""
    try:
        if isinstance(path, EmbeddedImage):
            if path.shape is not None:
                return path.shape[1], path.shape[0]
            with Image.open(path.open()) as im:
                return im.size
        if Path(path).suffix == ".npy":
            arr = np.load(path, mmap_mode="r")
            return int(arr.shape[1]), int(arr.shape[0])
        with Image.open(path) as im:
            return im.size
    except FileNotFoundError:
        raise ScanError(f"{path}: image not found") from None
    except Exception as e:
        raise ScanError(f"{path}: cannot read image ({type(e).__name__}: {e})") from None


#: At most this many frame drops are reported one by one; further ones are summarised.
MAX_DROP_WARNINGS = 5


def assemble_scan(
    name: str,
    root: Path,
    frames: list[Frame],
    dropped: list[tuple[str, str]],
    fmt: str,
    gt_mesh_path: Path | None = None,
) -> Scan:
    """Build a :class:`Scan` from a reader's valid frames and ``dropped`` (frame_id, reason).

    Emits one :class:`FrameDroppedWarning` per dropped frame (the first
    :data:`MAX_DROP_WARNINGS`, then one summary) and raises :class:`ScanError` naming ``root``
    if no frame is usable.
    """
    for fid, reason in dropped[:MAX_DROP_WARNINGS]:
        warnings.warn(f"scan {name}: frame {fid} dropped: {reason}", FrameDroppedWarning, stacklevel=3)
    if len(dropped) > MAX_DROP_WARNINGS:
        warnings.warn(
            f"scan {name}: {len(dropped) - MAX_DROP_WARNINGS} more frames dropped (see Scan.dropped)",
            FrameDroppedWarning,
            stacklevel=3,
        )
    if not frames:
        detail = f" ({len(dropped)} dropped; first: frame {dropped[0][0]}: {dropped[0][1]})" if dropped else ""
        raise ScanError(f"{root}: scan {name} has no usable frames{detail}")
    return Scan(name=name, root=Path(root), frames=frames, gt_mesh_path=gt_mesh_path, format=fmt, dropped=list(dropped))


@dataclass
class Scan:
    """A posed capture: an ordered list of valid frames plus optional ground truth.

    Attributes:
        name: scan identifier (ScanNet: "scene0707_00"; 7-Scenes: "chess/seq-01").
        root: folder the scan was read from.
        frames: valid frames in capture order.
        gt_mesh_path: optional ground-truth mesh (PLY).
        format: the reader that produced it ("scannet", "sensreader", "7scenes", "generic").
        dropped: (frame_id, reason) of frames excluded while reading.
        metric: whether the poses are in metres (False: structure from motion or a normalised scene
            without a known scale; :func:`~simplerecon.pipeline.scale.ensure_metric` estimates one).
        metric_note: with ``metric`` False, the file that makes the poses non-metric and why.
    """

    name: str
    root: Path
    frames: list[Frame]
    gt_mesh_path: Path | None = None
    format: str = "generic"
    dropped: list[tuple[str, str]] = field(default_factory=list)
    metric: bool = True
    metric_note: str = ""

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self) -> Iterator[Frame]:
        return iter(self.frames)

    def __getitem__(self, i: int) -> Frame:
        return self.frames[i]

    @property
    def frame_ids(self) -> list[str]:
        return [f.frame_id for f in self.frames]

    @property
    def has_depth(self) -> bool:
        return bool(self.frames) and all(f.depth_path is not None for f in self.frames)

    def index_of(self, frame_id: str) -> int:
        """Position of ``frame_id`` in :attr:`frames`; :class:`KeyError` if absent."""
        try:
            return self._index[frame_id]
        except AttributeError:
            self._index = {f.frame_id: i for i, f in enumerate(self.frames)}
            return self._index[frame_id]

    def poses(self) -> np.ndarray:
        """All ``world_T_cam`` poses as [N, 4, 4] float64."""
        return np.stack([f.world_T_cam for f in self.frames]) if self.frames else np.zeros((0, 4, 4))

    def subset(self, indices: Sequence[int]) -> Scan:
        """A scan holding only the frames at ``indices`` (in that order)."""
        return replace(self, frames=[self.frames[i] for i in indices], dropped=list(self.dropped))

    def drop(self, frame_id: str, reason: str) -> None:
        """Exclude a frame, with a :class:`FrameDroppedWarning`."""
        self.frames = [f for f in self.frames if f.frame_id != frame_id]
        self.__dict__.pop("_index", None)
        self.dropped.append((frame_id, reason))
        warnings.warn(f"scan {self.name}: frame {frame_id} dropped: {reason}", FrameDroppedWarning, stacklevel=2)

    def validate_files(self) -> Scan:
        """Drop frames whose colour or depth file is missing (with a warning); return self."""

        def exists(p) -> bool:  # an image inside a stream file exists when that file does
            return Path(p.file if isinstance(p, EmbeddedImage) else p).is_file()

        for f in list(self.frames):
            if not exists(f.color_path):
                self.drop(f.frame_id, f"missing colour image {f.color_path}")
            elif f.depth_path is not None and not exists(f.depth_path):
                self.drop(f.frame_id, f"missing depth image {f.depth_path}")
        if not self.frames:
            raise ScanError(f"{self.root}: scan {self.name} has no usable frames")
        return self


def scale_scan(scan: Scan, scale: float) -> Scan:
    """``scan`` with every camera position multiplied by ``scale`` (metres per pose unit), marked metric.

    Depth files are untouched (they are metric already when present)."""
    if not scale > 0:
        raise ScanError(f"scan {scan.name}: the scale must be positive, got {scale}")
    frames = []
    for f in scan.frames:
        T = np.array(f.world_T_cam, dtype=np.float64)
        T[:3, 3] *= scale
        frames.append(replace(f, world_T_cam=T))
    return replace(scan, frames=frames, metric=True, metric_note="")
