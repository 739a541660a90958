"""Image operations shared by every layer: resizing colour and depth, the depth-image codec.

Sizes are ``(width, height)`` in pixels. Depth images store ``depth_scale`` raw units per metre
(uint16 millimetres: 1000, 0 = invalid); in memory depth is float metres with NaN for invalid.
A depth file that cannot hold depth at its scale (an 8-bit PNG at 1000 units per metre holds at
most 0.255 m) is refused by :func:`check_depth_raw`; one whose values cannot be depth at its scale
(all beyond 65.5 m, or all under 2 cm) is described by :func:`implausible_depth_values`.
"""

from __future__ import annotations

import math
import os
import zlib
from pathlib import Path

import numpy as np
from PIL import Image

from simplerecon.core.errors import ScanError, UserError
from simplerecon.core.io import EmbeddedImage, atomic_path

__all__ = [
    "Size",
    "RESAMPLE",
    "DEFAULT_RESAMPLE",
    "resize_nearest",
    "resize_color",
    "depth_to_uint16",
    "write_depth_png",
    "read_depth_raw",
    "check_depth_raw",
    "implausible_depth_values",
    "MIN_DEPTH_RANGE",
    "IMPLAUSIBLE_NEAR",
    "IMPLAUSIBLE_FAR",
]

Size = tuple[int, int]  # (width, height)

#: Colour resize filter unless a capture format says otherwise (7-Scenes: bicubic, as its official loader).
DEFAULT_RESAMPLE = "bilinear"
#: Resampling filters by name (PIL's).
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


def resize_color(img_hw3: np.ndarray, size: Size, resample: str = DEFAULT_RESAMPLE) -> np.ndarray:
    """uint8 RGB [H, W, 3] resized to ``size`` = (width, height) with a :data:`RESAMPLE` filter.

    Returns a writable copy; an image already at ``size`` is copied unchanged.
    """
    if resample not in RESAMPLE:
        raise UserError(f"unknown resample mode {resample!r}; use one of {sorted(RESAMPLE)}")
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


def read_depth_raw(path: str | os.PathLike, depth_scale: float | None = None) -> np.ndarray:
    """Read a depth image (16-bit PNG, or .npy) as its raw array [H, W]; :class:`ScanError` naming the file.

    With ``depth_scale`` (raw units per metre) the array type is also checked with
    :func:`check_depth_raw` (an 8-bit PNG is refused).
    """
    path = path if isinstance(path, EmbeddedImage) else Path(path)
    try:
        if isinstance(path, EmbeddedImage) and path.codec != "encoded":
            arr = _decode_ushort(path)
        elif path.suffix == ".npy":
            arr = np.load(path)
        else:
            with Image.open(path.open() if isinstance(path, EmbeddedImage) else path) as im:
                im.load()
                arr = np.asarray(im)
    except FileNotFoundError:
        raise ScanError(f"{path}: depth image not found") from None
    except Exception as e:  # PIL raises many types for corrupt files
        raise ScanError(f"{path}: cannot read depth image ({type(e).__name__}: {e})") from None
    if arr.ndim != 2:
        hint = ""
        if arr.ndim == 3 and arr.shape[2] in (3, 4) and arr.dtype == np.uint8:
            hint = " (an 8-bit colour image; depth images must be 16-bit single-channel)"
        raise ScanError(f"{path}: depth image must have one channel, got shape {arr.shape}{hint}")
    if depth_scale is not None:
        check_depth_raw(arr, path, depth_scale)
    return arr


def _decode_ushort(src: EmbeddedImage) -> np.ndarray:
    """uint16 [H, W] of a zlib-compressed or raw embedded depth image."""
    data = src.read_bytes()
    if src.codec == "zlib_ushort":
        data = zlib.decompress(data)
    elif src.codec != "raw_ushort":
        raise ValueError(f"unknown depth codec {src.codec!r}")
    h, w = src.shape
    arr = np.frombuffer(data, dtype="<u2")
    if arr.size != h * w:
        raise ValueError(f"{arr.size} depth values for a {w}x{h} image")
    return arr.reshape(h, w).copy()


#: An integer depth image must be able to hold at least this depth (metres) at its depth scale.
MIN_DEPTH_RANGE = 2.0
#: Depth values (metres) that no capture of a room holds: all of a file's values under
#: :data:`IMPLAUSIBLE_NEAR` or all over :data:`IMPLAUSIBLE_FAR` (the range of uint16 millimetres)
#: mean the depth scale (units) is wrong.
IMPLAUSIBLE_NEAR = 0.02
IMPLAUSIBLE_FAR = 65.535


def _units(depth_scale: float) -> str:
    return "millimetres" if depth_scale == 1000 else ("metres" if depth_scale == 1 else f"1/{depth_scale:g} m")


def check_depth_raw(raw: np.ndarray, path: str | os.PathLike, depth_scale: float) -> None:
    """Refuse a raw depth array whose type cannot hold depth at ``depth_scale`` units per metre.

    Integer types must reach :data:`MIN_DEPTH_RANGE` metres (an 8-bit PNG at 1000 units per metre
    stops at 0.255 m: it is a visualisation, not depth); boolean and non-numeric arrays are refused;
    float arrays pass (see :func:`implausible_depth_values` for their values). Raises
    :class:`ScanError` naming the file, what is wrong and the fix.
    """
    kind = np.asarray(raw).dtype
    if kind.kind == "f":
        return
    if kind.kind not in "ui":
        raise ScanError(
            f"{path}: depth image has values of type {kind} (a 1-bit or non-numeric image); depth images must be "
            f"16-bit single-channel PNGs in {_units(depth_scale)} ({depth_scale:g} units per metre) or float .npy"
        )
    top = np.iinfo(kind).max
    if top / depth_scale >= MIN_DEPTH_RANGE:
        return
    bits = kind.itemsize * 8
    if bits < 16:
        raise ScanError(
            f"{path}: depth image is {bits}-bit (values 0..{top}), which at {depth_scale:g} units per metre "
            f"cannot hold depth beyond {top / depth_scale:.3g} m; depth PNGs must be 16-bit single-channel "
            f"({_units(depth_scale)}): re-save the depth as uint16 (e.g. simplerecon.core.image.write_depth_png)"
        )
    raise ScanError(
        f"{path}: a {bits}-bit depth image at {depth_scale:g} units per metre cannot hold depth beyond "
        f"{top / depth_scale:.3g} m; the depth scale is too large for this file (check it)"
    )


def implausible_depth_values(raw: np.ndarray, depth_scale: float) -> str | None:
    """Why the valid (finite, > 0) values of a raw depth array cannot be depth at ``depth_scale``
    units per metre, with the likely scale; None when they can (or there is none).

    Implausible: all under :data:`IMPLAUSIBLE_NEAR` m or all over :data:`IMPLAUSIBLE_FAR` m (e.g.
    millimetres read as metres, or metres read as millimetres).
    """
    a = np.asarray(raw)
    with np.errstate(invalid="ignore"):
        vals = a[np.isfinite(a) & (a > 0)] if a.dtype.kind == "f" else a[a > 0]
    if vals.size == 0:
        return None
    lo, hi = float(vals.min()) / depth_scale, float(vals.max()) / depth_scale
    if IMPLAUSIBLE_NEAR <= hi and lo <= IMPLAUSIBLE_FAR:
        return None
    median = float(np.median(vals)) / depth_scale
    likely = depth_scale * 10.0 ** round(math.log10(median / 2.0))  # a 2 m median at the likely scale
    where = f"all under {IMPLAUSIBLE_NEAR:g} m" if hi < IMPLAUSIBLE_NEAR else f"all over {IMPLAUSIBLE_FAR:g} m"
    return (
        f"depth values {lo:.4g}..{hi:.4g} m (median {median:.4g} m) at depth_scale {depth_scale:g} are {where}: "
        f"not depth in {_units(depth_scale)}; the depth scale is likely {likely:g} ({_units(likely)}; "
        f"generic scans: write {likely:g} to depth_scale.txt)"
    )
