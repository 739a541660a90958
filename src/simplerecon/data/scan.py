"""The one type every capture format is read into: a :class:`Scan` of :class:`Frame` s.

A frame knows where its files are and its calibration; pixels are loaded lazily, at any
requested resolution, with the intrinsics rescaled to match.

Conventions: ``world_T_cam`` is camera-to-world (X_w = world_T_cam @ X_c), OpenCV camera axes
(x right, y down, z forward), metres. ``K`` is a 3×3 pinhole matrix in pixels for an image of
``K_size`` = (width, height), pixel centres at +0.5. Depth files store ``depth_scale`` units per
metre (uint16 millimetres: 1000); zero, non-finite and out-of-range depth load as NaN.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
from PIL import Image

from simplerecon.geometry import scale_intrinsics

log = logging.getLogger(__name__)

Size = tuple[int, int]  # (width, height)


class ScanError(ValueError):
    """A capture that cannot be used; the message names the file and the problem."""


class FrameDroppedWarning(UserWarning):
    """A single frame of a scan was unusable and has been excluded."""


_RESAMPLE = {
    "nearest": Image.Resampling.NEAREST,
    "bilinear": Image.Resampling.BILINEAR,
    "bicubic": Image.Resampling.BICUBIC,
}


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

    def K_at(self, size: Size) -> np.ndarray:
        """3×3 colour intrinsics rescaled to an image of ``size`` = (width, height)."""
        return scale_intrinsics(self.K, self.K_size, size)

    def load_color(self, size: Size | None = None, resample: str = "bilinear") -> tuple[np.ndarray, np.ndarray]:
        """Colour image as uint8 [H, W, 3] RGB and its 3×3 intrinsics.

        ``size`` = (width, height); None keeps ``K_size`` (the calibrated resolution), resizing the
        file if its native size differs.
        """
        size = tuple(size) if size is not None else tuple(self.K_size)
        img = read_color(self.color_path)
        if img.shape[1] != size[0] or img.shape[0] != size[1]:
            if resample not in _RESAMPLE:
                raise ValueError(f"unknown resample mode {resample!r}; use one of {sorted(_RESAMPLE)}")
            img = np.asarray(Image.fromarray(img).resize(size, _RESAMPLE[resample]))
        return img, self.K_at(size)

    def load_depth(
        self, size: Size | None = None, min_depth: float = 1e-3, max_depth: float = 10.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Depth as float32 [H, W] metres (NaN where invalid) and its 3×3 intrinsics.

        Resized with nearest neighbour. Valid means ``min_depth < d < max_depth`` (the official
        ScanNet rule is 1e-3 < d < 10 m).
        """
        if self.depth_path is None:
            raise ScanError(f"frame {self.frame_id}: no depth file in this scan ({self.color_path.parent})")
        K0, size0 = (self.depth_K, self.depth_K_size) if self.depth_K is not None else (self.K, self.K_size)
        raw = read_depth_raw(self.depth_path)
        depth = raw.astype(np.float32) / np.float32(self.depth_scale)
        depth[~np.isfinite(depth) | (depth <= min_depth) | (depth >= max_depth)] = np.nan
        native = (depth.shape[1], depth.shape[0])
        # Calibration refers to size0; a depth file of another size is first treated as that size.
        size = tuple(size) if size is not None else tuple(size0)
        if native != size:
            depth = resize_nearest(depth, size)
        return depth, scale_intrinsics(K0, size0, size)


def resize_nearest(img: np.ndarray, size: Size) -> np.ndarray:
    """Nearest-neighbour resize of [H, W, ...] to ``size`` = (width, height), pixel-centre aligned.

    Sample for output pixel x is floor((x + 0.5) · W_in / W_out), the same as PyTorch
    ``interpolate(mode="nearest-exact")`` and PIL's NEAREST.
    """
    H, W = img.shape[:2]
    w, h = size
    ys = np.minimum(((np.arange(h) + 0.5) * (H / h)).astype(np.int64), H - 1)
    xs = np.minimum(((np.arange(w) + 0.5) * (W / w)).astype(np.int64), W - 1)
    return img[ys][:, xs]


def read_color(path: Path) -> np.ndarray:
    """Read an image file as uint8 RGB [H, W, 3]; :class:`ScanError` naming the file if unreadable."""
    try:
        with Image.open(path) as im:
            im.load()
            return np.asarray(im.convert("RGB"))
    except FileNotFoundError:
        raise ScanError(f"{path}: colour image not found") from None
    except Exception as e:  # PIL raises many types for corrupt files
        raise ScanError(f"{path}: cannot read colour image ({type(e).__name__}: {e})") from None


def read_depth_raw(path: Path) -> np.ndarray:
    """Read a depth image (16-bit PNG, or .npy / .exr-free float formats) as an array [H, W]."""
    path = Path(path)
    try:
        if path.suffix == ".npy":
            arr = np.load(path)
        else:
            with Image.open(path) as im:
                im.load()
                arr = np.asarray(im)
    except FileNotFoundError:
        raise ScanError(f"{path}: depth image not found") from None
    except Exception as e:
        raise ScanError(f"{path}: cannot read depth image ({type(e).__name__}: {e})") from None
    if arr.ndim != 2:
        raise ScanError(f"{path}: depth image must have one channel, got shape {arr.shape}")
    return arr


def check_pose(T: np.ndarray, where: str) -> np.ndarray:
    """Validate a pose as a finite 4×4 matrix with last row (0, 0, 0, 1); returns float64."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ScanError(f"{where}: pose must be 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ScanError(f"{where}: pose contains NaN or inf")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise ScanError(f"{where}: pose last row must be 0 0 0 1, got {T[3].tolist()}")
    return T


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
    """

    name: str
    root: Path
    frames: list[Frame]
    gt_mesh_path: Path | None = None
    format: str = "generic"
    dropped: list[tuple[str, str]] = field(default_factory=list)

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

    def subset(self, indices: Sequence[int]) -> "Scan":
        """A scan holding only the frames at ``indices`` (in that order)."""
        return replace(self, frames=[self.frames[i] for i in indices], dropped=list(self.dropped))

    def drop(self, frame_id: str, reason: str) -> None:
        """Exclude a frame, with a :class:`FrameDroppedWarning`."""
        self.frames = [f for f in self.frames if f.frame_id != frame_id]
        self.__dict__.pop("_index", None)
        self.dropped.append((frame_id, reason))
        warnings.warn(f"scan {self.name}: frame {frame_id} dropped: {reason}", FrameDroppedWarning, stacklevel=2)

    def validate_files(self) -> "Scan":
        """Drop frames whose colour or depth file is missing (with a warning); return self."""
        for f in list(self.frames):
            if not Path(f.color_path).is_file():
                self.drop(f.frame_id, f"missing colour image {f.color_path}")
            elif f.depth_path is not None and not Path(f.depth_path).is_file():
                self.drop(f.frame_id, f"missing depth image {f.depth_path}")
        if not self.frames:
            raise ScanError(f"{self.root}: scan {self.name} has no usable frames")
        return self
