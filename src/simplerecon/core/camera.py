"""Lens distortion: the camera models of COLMAP / OpenCV / nerfstudio, and undistortion to a pinhole.

Distortion acts on normalised image coordinates ``(x, y) = ((u - cx) / fx, (v - cy) / fy)`` (pixel
centres at +0.5, as everywhere in the package). :func:`undistort_image` resamples an image taken
with a distorted camera into the pinhole camera of the *same* K and size, so the rest of the
package only ever sees pinhole images. Parameter order per model (COLMAP's names and order):

=================  =====================================================
SIMPLE_RADIAL      k
RADIAL             k1, k2
OPENCV             k1, k2, p1, p2            (OpenCV's k3 = 0)
OPENCV5            k1, k2, p1, p2, k3        (OpenCV's 5-parameter vector)
FULL_OPENCV        k1, k2, p1, p2, k3, k4, k5, k6  (rational model)
OPENCV_FISHEYE     k1, k2, k3, k4            (equidistant fisheye, cv2.fisheye)
=================  =====================================================
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from simplerecon.core.errors import ScanError

__all__ = ["Distortion", "DISTORTION_MODELS", "distort_normalized", "undistort_image"]

#: Model name -> number of parameters.
DISTORTION_MODELS = {
    "SIMPLE_RADIAL": 1,
    "RADIAL": 2,
    "OPENCV": 4,
    "OPENCV5": 5,
    "FULL_OPENCV": 8,
    "OPENCV_FISHEYE": 4,
}


@dataclass(frozen=True)
class Distortion:
    """A lens distortion model and its parameters (see the module docstring)."""

    model: str
    params: tuple[float, ...]

    def __post_init__(self) -> None:
        if self.model not in DISTORTION_MODELS:
            raise ScanError(f"unknown distortion model {self.model!r}; known: {', '.join(DISTORTION_MODELS)}")
        if len(self.params) != DISTORTION_MODELS[self.model]:
            raise ScanError(
                f"distortion model {self.model} takes {DISTORTION_MODELS[self.model]} parameters, "
                f"got {len(self.params)}"
            )

    @property
    def is_identity(self) -> bool:
        """True when every parameter is zero (a pinhole camera)."""
        return not any(float(p) for p in self.params)

    def opencv_coefficients(self) -> np.ndarray:
        """The coefficient vector OpenCV takes for this model (``cv2.undistort`` / ``cv2.fisheye``)."""
        p = [float(v) for v in self.params]
        if self.model == "SIMPLE_RADIAL":
            return np.array([p[0], 0.0, 0.0, 0.0, 0.0])
        if self.model == "RADIAL":
            return np.array([p[0], p[1], 0.0, 0.0, 0.0])
        if self.model == "OPENCV":
            return np.array([*p, 0.0])
        return np.array(p)  # OPENCV5, FULL_OPENCV (k1 k2 p1 p2 k3 k4 k5 k6), OPENCV_FISHEYE (k1..k4)


def distort_normalized(x: np.ndarray, y: np.ndarray, dist: Distortion) -> tuple[np.ndarray, np.ndarray]:
    """Distorted normalised coordinates of the undistorted ones ``(x, y)`` (arrays of any shape)."""
    p = [float(v) for v in dist.params]
    if dist.model == "OPENCV_FISHEYE":
        r = np.hypot(x, y)
        theta = np.arctan(r)
        t2 = theta * theta
        theta_d = theta * (1 + t2 * (p[0] + t2 * (p[1] + t2 * (p[2] + t2 * p[3]))))
        scale = np.where(r > 1e-12, theta_d / np.maximum(r, 1e-12), 1.0)
        return x * scale, y * scale
    k = dist.opencv_coefficients()
    k1, k2, p1, p2, k3 = k[:5]
    k4, k5, k6 = (k[5], k[6], k[7]) if len(k) == 8 else (0.0, 0.0, 0.0)
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


def undistort_image(image: np.ndarray, K_33: np.ndarray, dist: Distortion, nearest: bool = False) -> np.ndarray:
    """``image`` [H, W] or [H, W, C] of a distorted camera resampled into the pinhole camera of the same
    K (pixels, at this image's size) and size.

    Bilinear by default (colour); ``nearest`` for depth (NaN and 0 are never blended). Pixels that
    map outside the source image are 0 (NaN for float images sampled nearest).
    """
    if dist.is_identity:
        return image
    H, W = image.shape[:2]
    K = np.asarray(K_33, np.float64)
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    xd, yd = distort_normalized((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], dist)
    # source pixel index coordinates (centre of pixel i is at i + 0.5)
    rows = yd * K[1, 1] + K[1, 2] - 0.5
    cols = xd * K[0, 0] + K[0, 2] - 0.5
    inside = (rows > -0.5) & (rows < H - 0.5) & (cols > -0.5) & (cols < W - 0.5)
    if nearest:
        r = np.clip(np.floor(rows + 0.5).astype(np.int64), 0, H - 1)
        c = np.clip(np.floor(cols + 0.5).astype(np.int64), 0, W - 1)
        out = image[r, c]
        fill = np.nan if np.issubdtype(image.dtype, np.floating) else 0
        out[~inside] = fill
        return out
    src = image.astype(np.float32)
    chans = [src] if src.ndim == 2 else [src[..., i] for i in range(src.shape[2])]
    res = [ndimage.map_coordinates(ch, [rows, cols], order=1, mode="nearest") for ch in chans]
    out = res[0] if src.ndim == 2 else np.stack(res, -1)
    out[~inside] = 0
    if np.issubdtype(image.dtype, np.integer):
        out = np.clip(np.round(out), np.iinfo(image.dtype).min, np.iinfo(image.dtype).max)
    return out.astype(image.dtype)
