"""Image operations shared by every layer: resizing colour and depth, the depth-image codec.

Sizes are ``(width, height)`` in pixels. Depth images store ``depth_scale`` raw units per metre
(uint16 millimetres: 1000, 0 = invalid); in memory depth is float metres with NaN for invalid.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image

from simplerecon.core.errors import ScanError
from simplerecon.core.io import atomic_path

__all__ = [
    "Size",
    "RESAMPLE",
    "resize_nearest",
    "resize_color",
    "depth_to_uint16",
    "write_depth_png",
    "read_depth_raw",
]

Size = tuple[int, int]  # (width, height)

#: Resampling filters by name (PIL's; the official 7-Scenes loader resizes colour bicubic).
RESAMPLE = {
    "nearest": Image.Resampling.NEAREST,
    "bilinear": Image.Resampling.BILINEAR,
    "bicubic": Image.Resampling.BICUBIC,
}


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


def resize_color(img_hw3: np.ndarray, size: Size, resample: str = "bilinear") -> np.ndarray:
    """uint8 RGB [H, W, 3] resized to ``size`` = (width, height) with a :data:`RESAMPLE` filter.

    Returns a writable copy; an image already at ``size`` is copied unchanged.
    """
    if resample not in RESAMPLE:
        raise ValueError(f"unknown resample mode {resample!r}; use one of {sorted(RESAMPLE)}")
    img = np.ascontiguousarray(img_hw3, dtype=np.uint8)
    if (img.shape[1], img.shape[0]) == tuple(size):
        return img.copy()
    return np.array(Image.fromarray(img).resize(tuple(size), RESAMPLE[resample]))


def depth_to_uint16(depth_m: np.ndarray, depth_scale: float = 1000.0) -> np.ndarray:
    """Metres (NaN/<=0 invalid) to uint16 in ``depth_scale`` units per metre, 0 = invalid."""
    d = np.asarray(depth_m, dtype=np.float64) * depth_scale
    d = np.where(np.isfinite(d) & (d > 0), np.round(d), 0)
    return np.clip(d, 0, 65535).astype(np.uint16)


def write_depth_png(path: str | os.PathLike, depth_m: np.ndarray, depth_scale: float = 1000.0) -> None:
    """Write depth (metres) as a 16-bit PNG, atomically."""
    im = Image.fromarray(depth_to_uint16(depth_m, depth_scale))
    with atomic_path(path) as tmp:
        im.save(tmp, format="PNG")


def read_depth_raw(path: str | os.PathLike) -> np.ndarray:
    """Read a depth image (16-bit PNG, or .npy) as its raw array [H, W]; :class:`ScanError` naming the file."""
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
    except Exception as e:  # PIL raises many types for corrupt files
        raise ScanError(f"{path}: cannot read depth image ({type(e).__name__}: {e})") from None
    if arr.ndim != 2:
        raise ScanError(f"{path}: depth image must have one channel, got shape {arr.shape}")
    return arr
