"""Colourised depth, error and normal maps with a fixed, labelled colour scale.

All functions take NumPy arrays and return uint8 RGB images [H, W, 3]. Invalid values (NaN,
inf) are drawn in :data:`INVALID_RGB`. A fixed scale (``vmin``/``vmax`` given by the caller,
not taken from the data) makes images of different frames and methods comparable; the colour
bar drawn next to the image names that scale in metres.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from PIL import Image, ImageDraw, ImageFont

from simplerecon.core.errors import UserError
from simplerecon.core.geometry import normals_from_depth
from simplerecon.core.image import resize_nearest

__all__ = [
    "INVALID_RGB",
    "CMAPS",
    "apply_cmap",
    "colour_bar",
    "with_colour_bar",
    "depth_to_rgb",
    "error_to_rgb",
    "ratio_to_rgb",
    "normals_to_rgb",
    "depth_normals_rgb",
    "hstack",
    "vstack",
    "label_image",
]

INVALID_RGB = (0, 0, 0)

# Anchor colours (RGB in [0, 1]) at evenly spaced positions; interpolated linearly into a
# 256-entry table. Chosen by eye to be perceptually ordered, rainbow-like ("turbo"-style) for
# depth and dark-to-bright ("magma"-style) for errors.
_ANCHORS = {
    "turbo": [
        (0.19, 0.07, 0.23),
        (0.27, 0.35, 0.82),
        (0.16, 0.63, 0.97),
        (0.10, 0.86, 0.75),
        (0.40, 0.99, 0.39),
        (0.77, 0.94, 0.20),
        (0.99, 0.72, 0.21),
        (0.96, 0.40, 0.07),
        (0.80, 0.16, 0.01),
        (0.48, 0.02, 0.01),
    ],
    "magma": [
        (0.00, 0.00, 0.02),
        (0.11, 0.07, 0.28),
        (0.31, 0.07, 0.48),
        (0.51, 0.15, 0.51),
        (0.71, 0.21, 0.48),
        (0.90, 0.32, 0.39),
        (0.98, 0.53, 0.38),
        (1.00, 0.76, 0.53),
        (0.99, 0.99, 0.75),
    ],
    "gray": [(0.0, 0.0, 0.0), (1.0, 1.0, 1.0)],
    # diverging, for signed errors: blue (too near) - white (exact) - red (too far)
    "diverging": [
        (0.02, 0.19, 0.38),
        (0.26, 0.58, 0.76),
        (0.82, 0.90, 0.94),
        (0.97, 0.97, 0.97),
        (0.99, 0.86, 0.78),
        (0.84, 0.38, 0.30),
        (0.40, 0.00, 0.12),
    ],
}


def _lut(anchors: Sequence[tuple[float, float, float]]) -> np.ndarray:
    a = np.asarray(anchors, dtype=np.float64)
    x = np.linspace(0.0, 1.0, len(a))
    t = np.linspace(0.0, 1.0, 256)
    lut = np.stack([np.interp(t, x, a[:, c]) for c in range(3)], 1)
    return np.round(lut * 255).astype(np.uint8)


CMAPS: dict[str, np.ndarray] = {name: _lut(a) for name, a in _ANCHORS.items()}


def _cmap(name: str) -> np.ndarray:
    try:
        return CMAPS[name]
    except KeyError:
        raise UserError(f"unknown colour map {name!r}; use one of {sorted(CMAPS)}") from None


def apply_cmap(values_hw: np.ndarray, vmin: float, vmax: float, cmap: str = "turbo") -> np.ndarray:
    """Map values [H, W] linearly from [vmin, vmax] (clipped) to colours: uint8 [H, W, 3].

    Non-finite values are drawn as :data:`INVALID_RGB`.
    """
    if not vmax > vmin:
        raise UserError(f"colour scale needs vmax > vmin, got vmin={vmin}, vmax={vmax}")
    v = np.asarray(values_hw, dtype=np.float64)
    finite = np.isfinite(v)
    t = np.clip((np.where(finite, v, vmin) - vmin) / (vmax - vmin), 0.0, 1.0)
    out = _cmap(cmap)[np.round(t * 255).astype(np.int64)]
    out[~finite] = INVALID_RGB
    return out


def _font(size: int) -> ImageFont.ImageFont:
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: bitmap font without size
        return ImageFont.load_default()


def _ticks(vmin: float, vmax: float, n: int = 5) -> np.ndarray:
    return np.linspace(vmin, vmax, n)


def colour_bar(
    vmin: float,
    vmax: float,
    height: int,
    label: str = "depth [m]",
    cmap: str = "turbo",
    width: int = 90,
    n_ticks: int = 5,
) -> np.ndarray:
    """Vertical colour bar uint8 [height, width, 3]: ``vmax`` at the top, ``vmin`` at the bottom.

    Tick values (``n_ticks`` evenly spaced, two decimals) are written beside the bar and
    ``label`` (e.g. "depth [m]") above it.
    """
    height = max(int(height), 60)
    img = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(img)
    fs = max(9, min(14, height // 16))
    font = _font(fs)
    top, bottom = fs + 8, height - fs // 2 - 4
    bar_w = max(8, width // 5)
    x0 = 4
    ramp = np.linspace(1.0, 0.0, bottom - top)
    col = _cmap(cmap)[np.round(ramp * 255).astype(np.int64)]
    bar = np.repeat(col[:, None, :], bar_w, axis=1)
    img.paste(Image.fromarray(bar), (x0, top))
    draw.rectangle([x0 - 1, top - 1, x0 + bar_w, bottom], outline=(0, 0, 0))
    draw.text((2, 1), label, fill=(0, 0, 0), font=font)
    for v in _ticks(vmin, vmax, n_ticks):
        y = bottom - 1 - (v - vmin) / (vmax - vmin) * (bottom - top - 1)
        draw.line([x0 + bar_w, y, x0 + bar_w + 4, y], fill=(0, 0, 0))
        draw.text((x0 + bar_w + 6, y - fs / 2 - 1), f"{v:.2f}", fill=(0, 0, 0), font=font)
    return np.asarray(img)


def hstack(images: Sequence[np.ndarray], gap: int = 4, fill: int = 255) -> np.ndarray:
    """Place uint8 RGB images side by side (top-aligned, padded to the tallest)."""
    h = max(im.shape[0] for im in images)
    parts = []
    for i, im in enumerate(images):
        if im.shape[0] < h:
            im = np.concatenate([im, np.full((h - im.shape[0], *im.shape[1:]), fill, np.uint8)], 0)
        parts.append(im)
        if gap and i < len(images) - 1:
            parts.append(np.full((h, gap, 3), fill, np.uint8))
    return np.concatenate(parts, 1)


def vstack(images: Sequence[np.ndarray], gap: int = 4, fill: int = 255) -> np.ndarray:
    """Place uint8 RGB images one above the other (left-aligned, padded to the widest)."""
    return np.ascontiguousarray(
        hstack([np.ascontiguousarray(im.transpose(1, 0, 2)) for im in images], gap, fill).transpose(1, 0, 2)
    )


def with_colour_bar(image_hw3: np.ndarray, vmin: float, vmax: float, label: str, cmap: str) -> np.ndarray:
    """``image_hw3`` with a :func:`colour_bar` of the same height on its right."""
    return hstack([image_hw3, colour_bar(vmin, vmax, image_hw3.shape[0], label, cmap)])


def depth_to_rgb(
    depth_hw: np.ndarray, vmin: float = 0.0, vmax: float = 5.0, bar: bool = True, cmap: str = "turbo"
) -> np.ndarray:
    """Colourise depth [H, W] (metres, NaN invalid) on the fixed scale [vmin, vmax] m.

    With ``bar`` the result is wider than W: a colour bar labelled "depth [m]" is appended.
    """
    rgb = apply_cmap(depth_hw, vmin, vmax, cmap)
    return with_colour_bar(rgb, vmin, vmax, "depth [m]", cmap) if bar else rgb


def _on_gt_grid(pred_hw: np.ndarray, gt_hw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pred, gt) as float32, the prediction resized (nearest) to the GT's shape if they differ."""
    pred = np.asarray(pred_hw, np.float32)
    gt = np.asarray(gt_hw, np.float32)
    if pred.shape != gt.shape:
        pred = resize_nearest(pred, (gt.shape[1], gt.shape[0]))
    return pred, gt


def error_to_rgb(
    pred_hw: np.ndarray, gt_hw: np.ndarray, vmax: float = 0.2, bar: bool = True, cmap: str = "magma"
) -> np.ndarray:
    """Colourise the absolute depth error |pred − gt| (metres) on the fixed scale [0, vmax] m.

    Pixels where either depth is invalid (NaN, or gt ≤ 0) are drawn as :data:`INVALID_RGB`.
    ``pred_hw`` is resized (nearest) to ``gt_hw``'s shape if they differ.
    """
    pred, gt = _on_gt_grid(pred_hw, gt_hw)
    err = np.abs(pred - gt)
    err[~(gt > 0)] = np.nan
    rgb = apply_cmap(err, 0.0, vmax, cmap)
    return with_colour_bar(rgb, 0.0, vmax, "|error| [m]", cmap) if bar else rgb


def ratio_to_rgb(
    pred_hw: np.ndarray, gt_hw: np.ndarray, vmax: float = 0.25, bar: bool = True, cmap: str = "diverging"
) -> np.ndarray:
    """Colourise the signed depth error ln(pred / gt) on the fixed scale [-vmax, vmax] (0.25: about 25 %
    too near or too far): red where the prediction is too far, blue where it is too near.

    Pixels where either depth is invalid (NaN, or ≤ 0) are drawn as :data:`INVALID_RGB`; ``pred_hw`` is
    resized (nearest) to ``gt_hw``'s shape if they differ. With ``bar``, a colour bar "ln(pred/gt)".
    """
    pred, gt = _on_gt_grid(pred_hw, gt_hw)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where((gt > 0) & (pred > 0), np.log(pred / gt), np.nan)
    rgb = apply_cmap(r, -vmax, vmax, cmap)
    return with_colour_bar(rgb, -vmax, vmax, "ln(pred/gt)", cmap) if bar else rgb


def normals_to_rgb(normals_3hw: np.ndarray) -> np.ndarray:
    """Unit normals [3, H, W] (camera frame, OpenCV axes) to uint8 RGB [H, W, 3].

    Uses the usual normal-map look (OpenGL axes, z towards the viewer): colour =
    ((−n_x, n_y, n_z) + 1) / 2 · 255. A wall facing the camera has n = (0, 0, 1) in the
    convention of :func:`simplerecon.core.geometry.normals_from_depth` and is drawn (128, 128, 255);
    a floor seen by a level camera (n = (0, 1, 0), y down) is drawn (128, 255, 128).
    Non-finite normals are black.
    """
    n = np.asarray(normals_3hw, np.float64)
    finite = np.all(np.isfinite(n), axis=0)
    m = np.nan_to_num(n) * np.array([-1.0, 1.0, 1.0])[:, None, None]
    rgb = np.clip((m + 1.0) * 0.5, 0.0, 1.0).transpose(1, 2, 0)
    out = np.round(rgb * 255).astype(np.uint8)
    out[~finite] = INVALID_RGB
    return out


def depth_normals_rgb(depth_hw: np.ndarray, K_33: np.ndarray) -> np.ndarray:
    """Normal map of a depth map [H, W] (metres, NaN invalid) with intrinsics K [3, 3] at its size.

    Normals come from :func:`simplerecon.core.geometry.normals_from_depth` (blurred depth, camera frame).
    """
    d = torch.from_numpy(np.asarray(depth_hw, np.float32))[None, None]
    K = np.eye(4)
    K[:3, :3] = np.asarray(K_33, np.float64)
    invK = torch.from_numpy(np.linalg.inv(K)).float()[None]
    with torch.no_grad():
        n = normals_from_depth(d, invK)[0].numpy()
    return normals_to_rgb(n)


def label_image(image_hw3: np.ndarray, text: str) -> np.ndarray:
    """Copy of the image with ``text`` written in a white box at the top-left."""
    img = Image.fromarray(np.ascontiguousarray(image_hw3))
    draw = ImageDraw.Draw(img)
    font = _font(max(9, min(14, img.height // 14)))
    box = draw.textbbox((3, 2), text, font=font)
    draw.rectangle([box[0] - 2, box[1] - 2, box[2] + 2, box[3] + 2], fill=(255, 255, 255))
    draw.text((3, 2), text, fill=(0, 0, 0), font=font)
    return np.asarray(img)
