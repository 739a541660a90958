"""Per-scene camera variety of the ``"wide"`` generator style: field of view, principal point,
motion blur along the trajectory, defocus and JPEG quality.

The ``"base"`` style keeps one camera for every scene (ScanNet-like K, sharp, JPEG 90). A model
trained only on it sees a single field of view and perfectly sharp frames; real captures differ
in all of these. The draws depend only on the scene seed (and the frame index), so scans stay
deterministic.

Both blurs act on the finished uint8 photo and use the exact GT depth, so they cost a few
milliseconds per frame instead of extra renders:

* motion blur: each pixel averages the image along the path its surface point travels during
  the exposure (the flow to the next pose, from depth and the relative pose, times the exposure
  fraction of the frame interval), centred on the frame's own pose;
* defocus: a thin-lens circle of confusion ``c = a · |1/z - 1/z_focus|`` pixels, realised by
  blending the image with Gaussian blurs of increasing width.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter

from simplerecon.core.geometry import make_K

__all__ = ["SceneCamera", "scene_camera", "scannet_intrinsics", "motion_blur", "defocus", "STYLES"]

SCANNET_FOCAL_640 = 577.870605  # ScanNet depth-camera focal length at 640×480 (pixels)
STYLES = ("base", "wide")
HFOV_RANGE_DEG = (45.0, 75.0)  # phones (wide lens ~65-75°), ScanNet (58°), webcams and DSLRs (45°)
PRINCIPAL_JITTER = 0.02  # principal point offset, fraction of the image size
EXPOSURE_FRACTION = (0.0, 0.7)  # exposure time / frame interval (1/30 s frames, 1/60 s exposure = 0.5)
DEFOCUS_PROB = 0.5
DEFOCUS_PX_M = (0.3, 2.0)  # circle of confusion (px at 640 wide) per dioptre of defocus
JPEG_RANGE = (60, 95)


@dataclass(frozen=True)
class SceneCamera:
    """Camera of one scan: ``K_33`` (pixels), ``exposure_fraction`` (motion blur, 0 = none),
    ``coc_px_m`` and ``focus_m`` (defocus: circle of confusion in pixels per dioptre, 0 = sharp;
    focus distance in metres), the JPEG quality range ``jpeg`` (min, max), the relative std of the
    slow auto-exposure drift ``exposure_drift`` and whether materials may be ``glossy``."""

    K_33: np.ndarray
    exposure_fraction: float = 0.0
    coc_px_m: float = 0.0
    focus_m: float = 1.5
    jpeg: tuple[int, int] = (90, 90)
    exposure_drift: float = 0.12
    glossy: bool = False

    def jpeg_quality(self, seed: int, i: int) -> int:
        """JPEG quality of frame ``i`` (drawn per frame from ``jpeg``)."""
        lo, hi = self.jpeg
        return lo if lo == hi else int(np.random.default_rng([seed, 7, i]).integers(lo, hi + 1))


def scannet_intrinsics(width: int, height: int, focal_640: float = SCANNET_FOCAL_640) -> np.ndarray:
    """ScanNet-like 3×3 pinhole K (pixels) for ``width`` × ``height`` pixels: fx = focal·W/640,
    fy = focal·H/480, principal point at the image centre (pixel-corner origin)."""
    return make_K(focal_640 * width / 640.0, focal_640 * height / 480.0, width / 2.0, height / 2.0, size4=False)


def scene_camera(
    style: str, seed: int, width: int, height: int, focal_640: float = SCANNET_FOCAL_640, jpeg_quality: int = 90
) -> SceneCamera:
    """The camera of the scene ``seed`` in ``style`` (see :data:`STYLES`) at ``width`` x ``height``
    pixels. ``"base"``: fx = focal_640 · W / 640, fy = focal_640 · H / 480, centred principal
    point, no blur, matte materials, JPEG ``jpeg_quality``. ``"wide"``: horizontal field of view
    uniform in :data:`HFOV_RANGE_DEG` (square pixels), principal point within
    :data:`PRINCIPAL_JITTER`, motion blur, defocus in half the scenes, per-frame JPEG quality in
    :data:`JPEG_RANGE`, twice the exposure drift, glossy materials."""
    if style == "base":
        return SceneCamera(scannet_intrinsics(width, height, focal_640), jpeg=(jpeg_quality, jpeg_quality))
    if style != "wide":
        raise ValueError(f"unknown generator style {style!r}; use one of {STYLES}")
    rng = np.random.default_rng([seed, 6])
    hfov = math.radians(rng.uniform(*HFOV_RANGE_DEG))
    f = (width / 2.0) / math.tan(hfov / 2.0)
    cx = width * (0.5 + rng.uniform(-PRINCIPAL_JITTER, PRINCIPAL_JITTER))
    cy = height * (0.5 + rng.uniform(-PRINCIPAL_JITTER, PRINCIPAL_JITTER))
    exposure = float(rng.uniform(*EXPOSURE_FRACTION))
    coc = float(rng.uniform(*DEFOCUS_PX_M)) * width / 640.0 if rng.uniform() < DEFOCUS_PROB else 0.0
    focus = float(np.exp(rng.uniform(np.log(0.6), np.log(4.0))))
    return SceneCamera(make_K(f, f, cx, cy, size4=False), exposure, coc, focus, JPEG_RANGE, 0.25, True)


def _pixel_flow(depth_hw: np.ndarray, K_33: np.ndarray, next_T_cam_44: np.ndarray) -> np.ndarray:
    """Flow [2, H, W] (pixels; u, v) of each pixel's surface point from this camera to the camera
    ``next_T_cam_44`` (this camera -> next camera). Zero where the depth is invalid."""
    H, W = depth_hw.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64) + 0.5
    z = np.nan_to_num(depth_hw.astype(np.float64), nan=0.0)
    ok = z > 0
    x = (u - K_33[0, 2]) / K_33[0, 0] * z
    y = (v - K_33[1, 2]) / K_33[1, 1] * z
    P = np.stack([x, y, z], 0).reshape(3, -1)
    Q = next_T_cam_44[:3, :3] @ P + next_T_cam_44[:3, 3:4]
    zq = np.where(Q[2] > 1e-3, Q[2], np.nan)
    u2 = (K_33[0, 0] * Q[0] / zq + K_33[0, 2]).reshape(H, W)
    v2 = (K_33[1, 1] * Q[1] / zq + K_33[1, 2]).reshape(H, W)
    flow = np.stack([u2 - u, v2 - v], 0)
    flow[:, ~ok | ~np.isfinite(flow).all(0)] = 0.0
    return flow


def _bilinear(flat_n3: np.ndarray, H: int, W: int, x_hw: np.ndarray, y_hw: np.ndarray) -> np.ndarray:
    """Bilinear samples [H, W, 3] of an image given as ``flat_n3`` [H·W, 3] at pixel-index
    coordinates (``x_hw``, ``y_hw``), clamped to the border (edge pixels repeat)."""
    x = np.clip(x_hw, 0, W - 1)
    y = np.clip(y_hw, 0, H - 1)
    x0 = np.minimum(x.astype(np.int32), W - 2) if W > 1 else np.zeros_like(x, np.int32)
    y0 = np.minimum(y.astype(np.int32), H - 2) if H > 1 else np.zeros_like(y, np.int32)
    wx = (x - x0)[..., None]
    wy = (y - y0)[..., None]
    i = y0 * W + x0
    dx, dy = (1 if W > 1 else 0), (W if H > 1 else 0)
    top = flat_n3[i] * (1 - wx) + flat_n3[i + dx] * wx
    bottom = flat_n3[i + dy] * (1 - wx) + flat_n3[i + dy + dx] * wx
    return top * (1 - wy) + bottom * wy


def motion_blur(
    image_hw3: np.ndarray,
    depth_hw: np.ndarray,
    K_33: np.ndarray,
    next_T_cam_44: np.ndarray,
    fraction: float,
    samples: int = 7,
) -> np.ndarray:
    """Average ``image_hw3`` (uint8) over ``samples`` positions (more for long smears: two per pixel
    of the longest one, at most 10) along each pixel's motion during the exposure: ``fraction`` of
    the flow to the next camera (``next_T_cam_44``: this camera -> next camera), centred on this
    frame. Returns uint8 [H, W, 3]; ``fraction`` 0 returns the input."""
    if fraction <= 0:
        return image_hw3
    flow = _pixel_flow(depth_hw, K_33, next_T_cam_44) * float(fraction)
    if float(np.abs(flow).max()) < 0.25:  # under a quarter pixel: invisible
        return image_hw3
    H, W, _ = image_hw3.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    flat = image_hw3.reshape(-1, 3).astype(np.float32)
    fu, fv = flow[0].astype(np.float32), flow[1].astype(np.float32)
    acc = np.zeros((H, W, 3), np.float32)
    # midpoints of equal parts of the exposure, at least two per pixel of the longest smear
    samples = int(min(10, max(samples, math.ceil(2.0 * float(np.hypot(fu, fv).max())))))
    for t in (np.arange(samples, dtype=np.float32) + 0.5) / samples - 0.5:
        acc += _bilinear(flat, H, W, u + t * fu, v + t * fv)
    return np.clip(acc / samples + 0.5, 0, 255).astype(np.uint8)


def defocus(image_hw3: np.ndarray, depth_hw: np.ndarray, coc_px_m: float, focus_m: float) -> np.ndarray:
    """Thin-lens defocus of a uint8 [H, W, 3] image: blur of about ``coc_px_m · |1/z - 1/focus_m|``
    pixels (circle-of-confusion diameter; z = ``depth_hw`` in metres), made by interpolating
    between Gaussian blurs of sigma 0, 0.5, 1, 2 and 4 pixels (sigma = diameter / 2)."""
    if coc_px_m <= 0:
        return image_hw3
    z = np.nan_to_num(depth_hw.astype(np.float32), nan=float(focus_m))
    sigma = 0.5 * coc_px_m * np.abs(1.0 / np.maximum(z, 0.05) - 1.0 / focus_m)
    levels = np.array([0.0, 0.5, 1.0, 2.0, 4.0], np.float32)
    sigma = np.clip(sigma, 0.0, levels[-1])
    if float(sigma.max()) < 0.2:
        return image_hw3
    img = image_hw3.astype(np.float32)
    out = np.zeros_like(img)
    prev = img
    for k in range(1, len(levels)):
        cur = gaussian_filter(img, (float(levels[k]), float(levels[k]), 0.0), mode="nearest", truncate=3.0)
        lo, hi = levels[k - 1], levels[k]
        w_hi = np.clip((sigma - lo) / (hi - lo), 0.0, 1.0)
        inside = (sigma >= lo) & ((sigma < hi) | (k == len(levels) - 1))
        out += np.where(inside[..., None], prev * (1 - w_hi[..., None]) + cur * w_hi[..., None], 0.0)
        prev = cur
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)
