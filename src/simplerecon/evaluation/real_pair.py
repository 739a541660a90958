"""Validation on real photographs: the Middlebury 2014 Motorcycle stereo pair shipped with scikit-image.

``skimage.data.stereo_motorcycle()`` gives the rectified left/right images (uint8 [500, 741, 3]) and
the left image's ground-truth disparity (float32 [500, 741], pixels, NaN where unknown), 4x
downsampled (block mean) from the 2964 x 2000 benchmark images. Its docstring gives the calibration
for the downsampled images: focal length 994.978 px, principal point (311.193, 254.877) px, principal
point offset between the cameras ``doffs`` = 31.086 px (cx of the right camera = cx of the left +
doffs) and baseline 193.001 mm. Ground-truth depth is ``baseline * f / (disparity + doffs)``
(2.1 - 5.0 m, median 2.75 m); a left pixel at column x shows in the right image at x - disparity.

Pixel centres: the docstring's numbers are the full-resolution ones divided by 4 with pixel centres
at integers; under this package's convention (centres at +0.5, K scales exactly with the image) the
block-mean image has ``cx = (cx_full + 0.5) / 4`` = docstring + 0.125 px (cy likewise). Both cameras
move by the same amount, so disparities and depths do not depend on it.

The pair is for validation only: the synthetic training rooms must not use these photographs
(:data:`simplerecon.data.synthetic.textures.VALIDATION_ONLY_IMAGES`).

Protocol of :func:`predict_pair_depth` / :func:`sgbm_depth` / :func:`pair_metrics`: both methods see
the same pixels (the pair resized to the network's input size, see :func:`resize_pair`); their depth
is nearest-upsampled to the ground-truth grid (the SimpleRecon protocol's upsampling,
:func:`~simplerecon.evaluation.depth.upsample_nearest`) and scored with
:func:`~simplerecon.evaluation.depth.depth_metrics` on the valid GT pixels inside a depth range
(the model's ``min_depth .. max_depth``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from simplerecon.core.errors import UserError
from simplerecon.core.geometry import make_K, scale_intrinsics
from simplerecon.core.image import resize_color, resize_nearest
from simplerecon.evaluation.depth import depth_metrics, upsample_nearest, valid_gt_mask

__all__ = [
    "MOTORCYCLE_CALIBRATION",
    "StereoPair",
    "SgbmResult",
    "motorcycle_pair",
    "disparity_to_depth",
    "crop_to_aspect",
    "resize_pair",
    "predict_pair_depth",
    "sgbm_depth",
    "fill_invalid_along_rows",
    "pair_metrics",
]

#: Calibration of ``skimage.data.stereo_motorcycle`` (its docstring), for the 741 x 500 images: pixels and metres.
MOTORCYCLE_CALIBRATION = {
    "focal_px": 994.978,
    "cx_px": 311.193,
    "cy_px": 254.877,
    "doffs_px": 31.086,
    "baseline_m": 0.193001,
    "size": (741, 500),
}
#: Shift of the docstring's principal point to the +0.5 pixel-centre convention (4x block mean), pixels.
_CENTRE_SHIFT_PX = 0.5 / 4


@dataclass(frozen=True)
class StereoPair:
    """A rectified stereo pair with ground truth for the left (reference) image.

    * ``left``, ``right``: uint8 RGB [H, W, 3].
    * ``K_left_44``, ``K_right_44``: float64 [4, 4] intrinsics in pixels at (W, H), centres at +0.5.
    * ``left_world_T_cam_44`` (identity), ``right_world_T_cam_44`` (+baseline along x): camera-to-world,
      OpenCV axes, metres.
    * ``gt_depth_hw``: float32 [H, W] z-depth of the left image in metres, NaN where unknown.
    * ``gt_disparity_hw``: float32 [H, W] left-image disparity in pixels (right column = x - disparity), NaN unknown.
    * ``max_disparity_px``: the disparity search range handed to a stereo method (the GT's maximum, as
      Middlebury's ``ndisp``), pixels at this size.
    """

    name: str
    left: np.ndarray
    right: np.ndarray
    K_left_44: np.ndarray
    K_right_44: np.ndarray
    left_world_T_cam_44: np.ndarray
    right_world_T_cam_44: np.ndarray
    gt_depth_hw: np.ndarray
    gt_disparity_hw: np.ndarray
    max_disparity_px: float

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the images, pixels."""
        return int(self.left.shape[1]), int(self.left.shape[0])

    @property
    def baseline_m(self) -> float:
        """Distance between the camera centres, metres."""
        return float(np.linalg.norm(self.right_world_T_cam_44[:3, 3] - self.left_world_T_cam_44[:3, 3]))

    @property
    def doffs_px(self) -> float:
        """cx of the right camera minus cx of the left one, pixels."""
        return float(self.K_right_44[0, 2] - self.K_left_44[0, 2])


def disparity_to_depth(disparity_hw: np.ndarray, pair: StereoPair) -> np.ndarray:
    """Left-image disparity (pixels at the pair's size; NaN / <= -doffs invalid) -> z-depth, float32 metres (NaN)."""
    d = np.asarray(disparity_hw, dtype=np.float64) + pair.doffs_px
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.where(np.isfinite(d) & (d > 0), pair.baseline_m * pair.K_left_44[0, 0] / d, np.nan)
    return z.astype(np.float32)


def motorcycle_pair() -> StereoPair:
    """The Middlebury 2014 Motorcycle pair of scikit-image at 741 x 500 with its calibration (module docstring)."""
    # lazy: scikit-image is only needed for this validation pair, not to import the evaluation package
    from skimage.data import stereo_motorcycle

    left, right, disparity = stereo_motorcycle()
    cal = MOTORCYCLE_CALIBRATION
    if (left.shape[1], left.shape[0]) != cal["size"]:
        raise UserError(
            f"stereo_motorcycle() images are {left.shape[1]}x{left.shape[0]}, calibration is for {cal['size']}"
        )
    f, cy = cal["focal_px"], cal["cy_px"] + _CENTRE_SHIFT_PX
    cx_left = cal["cx_px"] + _CENTRE_SHIFT_PX
    right_world_T_cam = np.eye(4)
    right_world_T_cam[0, 3] = cal["baseline_m"]
    disp = np.where(np.isfinite(disparity), disparity, np.nan).astype(np.float32)
    pair = StereoPair(
        name="middlebury2014-motorcycle",
        left=np.ascontiguousarray(left),
        right=np.ascontiguousarray(right),
        K_left_44=make_K(f, f, cx_left, cy),
        K_right_44=make_K(f, f, cx_left + cal["doffs_px"], cy),
        left_world_T_cam_44=np.eye(4),
        right_world_T_cam_44=right_world_T_cam,
        gt_depth_hw=np.zeros(0, np.float32),
        gt_disparity_hw=disp,
        max_disparity_px=float(np.nanmax(disp)),
    )
    return replace(pair, gt_depth_hw=disparity_to_depth(disp, pair))


def crop_to_aspect(pair: StereoPair, size: Sequence[int]) -> StereoPair:
    """Centre crop (columns or rows, the same for both images) to the aspect ratio of ``size`` = (w, h).

    Only the principal points move (by the crop offset, pixels); disparities are unchanged.
    """
    W, H = pair.size
    target = float(size[0]) / float(size[1])
    w, h = (round(H * target), H) if W / H > target else (W, round(W / target))
    x0, y0 = (W - w) // 2, (H - h) // 2
    if (w, h) == (W, H):
        return pair
    shift = np.eye(4)
    shift[0, 2], shift[1, 2] = -x0, -y0
    crop = (slice(y0, y0 + h), slice(x0, x0 + w))
    return replace(
        pair,
        left=np.ascontiguousarray(pair.left[crop]),
        right=np.ascontiguousarray(pair.right[crop]),
        K_left_44=shift @ pair.K_left_44,
        K_right_44=shift @ pair.K_right_44,
        gt_depth_hw=np.ascontiguousarray(pair.gt_depth_hw[crop]),
        gt_disparity_hw=np.ascontiguousarray(pair.gt_disparity_hw[crop]),
    )


def resize_pair(pair: StereoPair, size: Sequence[int]) -> StereoPair:
    """The pair at ``size`` = (w, h): images bilinear (PIL, antialiased when shrinking), K scaled exactly,
    GT depth nearest, GT disparity nearest and scaled by the width ratio (pixels at the new size)."""
    size = (int(size[0]), int(size[1]))
    if size == pair.size:
        return pair
    sx = size[0] / pair.size[0]
    return replace(
        pair,
        left=resize_color(pair.left, size, "bilinear"),
        right=resize_color(pair.right, size, "bilinear"),
        K_left_44=scale_intrinsics(pair.K_left_44, pair.size, size),
        K_right_44=scale_intrinsics(pair.K_right_44, pair.size, size),
        gt_depth_hw=resize_nearest(pair.gt_depth_hw, size),
        gt_disparity_hw=(resize_nearest(pair.gt_disparity_hw, size) * sx).astype(np.float32),
        max_disparity_px=pair.max_disparity_px * sx,
    )


def predict_pair_depth(model: Any, pair: StereoPair, *, precision: str = "fp32") -> np.ndarray:
    """Depth of the left image by a SimpleRecon depth model, on the pair's GT grid (float32 [H, W], metres).

    ``model``: a :class:`simplerecon.model.DepthModel` (or anything with its ``image_size``, ``config`` and
    ``predict``). The left image is the reference; the model takes ``num_views - 1`` sources and a stereo
    pair has one, so the right image is passed as every source (the same image and pose repeated).
    The pair is resized to the model's input size (:func:`resize_pair`; anisotropic when the aspect
    ratios differ, with K scaled per axis; use :func:`crop_to_aspect` first to avoid it). The output
    (model size / 2) is nearest-upsampled to the pair's grid (:func:`upsample_nearest`, the protocol's rule).
    """
    small = resize_pair(pair, model.image_size)
    n_src = int(model.config.num_views) - 1
    pred = model.predict(
        small.left,
        small.K_left_44,
        small.left_world_T_cam_44,
        [small.right] * n_src,
        np.stack([small.K_right_44] * n_src),
        np.stack([small.right_world_T_cam_44] * n_src),
        precision=precision,
    )
    depth_hw = pred.depth.detach().cpu().numpy().astype(np.float32)
    return upsample_nearest(depth_hw, pair.gt_depth_hw.shape).astype(np.float32)


@dataclass(frozen=True)
class SgbmResult:
    """:func:`sgbm_depth` output on the pair's GT grid: ``depth_hw`` (invalid pixels filled along the row),
    ``raw_depth_hw`` (NaN where SGBM gave no disparity), float32 metres; ``density``: valid fraction
    of the SGBM disparity map at the size it ran (0-1); ``size``: that (w, h)."""

    depth_hw: np.ndarray
    raw_depth_hw: np.ndarray
    density: float
    size: tuple[int, int]


def fill_invalid_along_rows(values_hw: np.ndarray) -> np.ndarray:
    """NaN pixels take the nearest finite value in their row (the left one on ties); all-NaN rows stay NaN."""
    v = np.asarray(values_hw, dtype=np.float32)
    H, W = v.shape
    ok = np.isfinite(v)
    cols = np.arange(W)
    left = np.maximum.accumulate(np.where(ok, cols, -1), axis=1)  # last valid column at or before x
    right = np.minimum.accumulate(np.where(ok, cols, W)[:, ::-1], axis=1)[:, ::-1]  # first at or after x
    d_left = np.where(left >= 0, cols - left, np.iinfo(np.int64).max)
    d_right = np.where(right < W, right - cols, np.iinfo(np.int64).max)
    src = np.where(d_left <= d_right, left, right)
    rows = np.arange(H)[:, None]
    filled = v[rows, np.clip(src, 0, W - 1)]
    return np.where(ok.any(axis=1, keepdims=True), filled, np.nan).astype(np.float32)


def _sgbm_disparity(left: np.ndarray, right: np.ndarray, max_disparity_px: float, block_size: int) -> np.ndarray:
    """OpenCV StereoSGBM (3-way) disparity of the left image, float32 pixels, NaN invalid."""
    # lazy: OpenCV is an optional extra, only this stereo baseline uses it
    import cv2

    num_disp = max(16, 16 * math.ceil(max_disparity_px / 16.0))
    bs2 = block_size * block_size
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=num_disp,
        blockSize=block_size,
        P1=8 * 3 * bs2,
        P2=32 * 3 * bs2,
        disp12MaxDiff=1,
        preFilterCap=63,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    raw = sgbm.compute(np.ascontiguousarray(left), np.ascontiguousarray(right)).astype(np.float32) / 16.0
    return np.where(raw >= 0, raw, np.nan).astype(np.float32)


def sgbm_depth(pair: StereoPair, size: Sequence[int] | None = None, *, block_size: int = 5) -> SgbmResult:
    """Left-image depth by OpenCV StereoSGBM, on the pair's GT grid.

    Runs at ``size`` = (w, h) (default: the pair's own; pass the network's input size so that both
    methods see the same pixels, :func:`resize_pair`) with numDisparities the smallest multiple of 16
    covering ``pair.max_disparity_px`` at that size, blockSize 5, P1 = 8*3*bs^2, P2 = 32*3*bs^2,
    uniquenessRatio 10, speckle filter (window 100, range 2), disp12MaxDiff 1, MODE_SGBM_3WAY.
    Disparity -> depth with the (resized) calibration, then nearest-upsampled to the GT grid. Pixels
    without a disparity are filled by :func:`fill_invalid_along_rows` (at SGBM's resolution) in
    ``depth_hw`` so that every method is scored on the same pixels; ``raw_depth_hw`` keeps them NaN.
    """
    small = resize_pair(pair, size if size is not None else pair.size)
    disparity_hw = _sgbm_disparity(small.left, small.right, small.max_disparity_px, block_size)
    raw_hw = disparity_to_depth(disparity_hw, small)
    filled_hw = disparity_to_depth(fill_invalid_along_rows(disparity_hw), small)
    shape = pair.gt_depth_hw.shape
    return SgbmResult(
        depth_hw=upsample_nearest(filled_hw, shape).astype(np.float32),
        raw_depth_hw=upsample_nearest(raw_hw, shape).astype(np.float32),
        density=float(np.isfinite(disparity_hw).mean()),
        size=small.size,
    )


def pair_metrics(
    pred_depth_hw: np.ndarray, gt_depth_hw: np.ndarray, depth_range: tuple[float, float] | None = None
) -> dict[str, float]:
    """:func:`~simplerecon.evaluation.depth.depth_metrics` of one prediction (metres) against GT (metres, NaN / 0 invalid).

    ``depth_range`` = (min, max) metres: GT pixels outside it are left out (e.g. the model's
    ``min_depth, max_depth``); depth_metrics' own 0.5 m floor still applies. Adds ``n_scored`` (GT
    pixels scored) and ``pred_valid_pct`` (percent of them with a finite, positive prediction).
    """
    gt = np.asarray(gt_depth_hw, dtype=np.float64).copy()
    if depth_range is not None:
        with np.errstate(invalid="ignore"):
            gt[~((gt >= depth_range[0]) & (gt <= depth_range[1]))] = np.nan
    gt[~np.isfinite(gt) | (gt <= 0)] = np.nan
    out = depth_metrics(pred_depth_hw, gt)
    scored = valid_gt_mask(gt)
    pred = upsample_nearest(np.asarray(pred_depth_hw, dtype=np.float64), gt.shape)
    with np.errstate(invalid="ignore"):
        pred_ok = np.isfinite(pred) & (pred > 0)
    n = int(scored.sum())
    out["n_scored"] = n
    out["pred_valid_pct"] = float(100.0 * np.count_nonzero(pred_ok & scored) / n) if n else math.nan
    return out
