"""Depth-map metrics with the SimpleRecon test protocol.

Protocol (official ``test.py`` / ``compute_depth_metrics_batched``):

* the prediction is upsampled to the ground-truth resolution with PyTorch ``nearest``
  interpolation (``F.interpolate(mode="nearest")``: source index floor(dst * in / out));
* a pixel is valid where the GT is finite and > 0.5 m; there is **no** upper depth cap;
* per frame: ``abs_diff = mean|d - p|``, ``abs_rel = mean |d - p| / d``,
  ``sq_rel = mean (d - p)^2 / d``, ``rmse = sqrt(mean (d - p)^2)``,
  ``rmse_log = sqrt(mean (log d - log p)^2)`` (metres / unitless), and with
  delta = max(d / p, p / d) the percentages ``a5, a10, a25, a2, a3`` of valid pixels with
  delta < 1.05, 1.10, 1.25, 1.25^2, 1.25^3 (0-100);
* frames without any valid GT are skipped; results are averaged over frames and, separately,
  over scenes (the mean of each scene's frame average).

A prediction that is invalid (NaN, inf or <= 0) at a valid GT pixel is, as in the official
NaN-masked code, left out of the continuous metrics and counted as a failure in the delta
percentages. Frames whose GT has no valid pixel give all-NaN metrics and are skipped by the
averaging helpers.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
from PIL import Image
from scipy import ndimage

from simplerecon.core.errors import ScanError, UserError
from simplerecon.core.image import check_depth_raw

__all__ = [
    "DEPTH_METRIC_KEYS",
    "MIN_GT_DEPTH",
    "upsample_nearest",
    "valid_gt_mask",
    "depth_edge_mask",
    "depth_metrics",
    "average_frames",
    "average_scenes",
    "read_predicted_depth",
]

#: Keys of :func:`depth_metrics`, in table order.
DEPTH_METRIC_KEYS: tuple[str, ...] = (
    "abs_diff",
    "abs_rel",
    "sq_rel",
    "rmse",
    "rmse_log",
    "a5",
    "a10",
    "a25",
    "a2",
    "a3",
)

#: GT depth must exceed this (metres) to be evaluated; no upper cap ("to match DVMVS").
MIN_GT_DEPTH = 0.5

_DELTAS = {"a5": 1.05, "a10": 1.10, "a25": 1.25, "a2": 1.25**2, "a3": 1.25**3}


def _as_hw(x, name: str) -> np.ndarray:
    if hasattr(x, "detach") and hasattr(x, "cpu"):  # a torch tensor (torch itself is not imported here)
        x = x.detach().cpu().numpy()
    a = np.asarray(x, dtype=np.float64)
    while a.ndim > 2 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 2:
        raise UserError(f"{name} must be a depth map [H, W] (leading 1s allowed), got shape {a.shape}")
    return a


def upsample_nearest(depth_hw: np.ndarray, size_hw: Sequence[int]) -> np.ndarray:
    """Resize a depth map to ``size_hw`` = (H, W) exactly as ``F.interpolate(mode="nearest")``.

    Source index along each axis is ``min(floor(dst * (in / out)), in - 1)`` computed in float32,
    the legacy PyTorch nearest rule used by the official evaluation (not "nearest-exact").
    """
    H, W = depth_hw.shape
    h, w = int(size_hw[0]), int(size_hw[1])
    if (H, W) == (h, w):
        return depth_hw

    def idx(n_in: int, n_out: int) -> np.ndarray:
        if n_out == 2 * n_in:  # PyTorch's exact fast path
            return np.arange(n_out) >> 1
        scale = np.float32(n_in / n_out)
        src = np.floor(np.arange(n_out, dtype=np.float32) * scale).astype(np.int64)
        return np.minimum(src, n_in - 1)

    return depth_hw[idx(H, h)][:, idx(W, w)]


def valid_gt_mask(gt_hw: np.ndarray, min_depth: float = MIN_GT_DEPTH) -> np.ndarray:
    """Boolean [H, W]: GT finite and strictly greater than ``min_depth`` metres."""
    gt = np.asarray(gt_hw, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.isfinite(gt) & (gt > min_depth)


def depth_edge_mask(gt_hw: np.ndarray, radius_px: int, log_jump: float = 0.1) -> np.ndarray:
    """Boolean [H, W]: pixels within ``radius_px`` pixels (square neighbourhood) of a GT depth edge.

    An edge lies between 4-neighbours whose GT depths (metres) differ by more than ``log_jump`` in
    log depth (0.1: about 10 %), or where one of them has no GT (NaN / ≤ 0: occlusion holes border
    edges). Used to score thin structures and object boundaries apart from the surfaces between them.
    """
    gt = np.asarray(gt_hw, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        g = np.where(np.isfinite(gt) & (gt > 0), np.log(gt), np.nan)
    with np.errstate(invalid="ignore"):
        dx = ~(np.abs(np.diff(g, axis=1)) <= log_jump)  # NaN on either side counts as an edge
        dy = ~(np.abs(np.diff(g, axis=0)) <= log_jump)
    edge = np.zeros(gt.shape, bool)
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    edge[1:] |= dy
    edge[:-1] |= dy
    if radius_px > 0:
        edge = ndimage.maximum_filter(edge, size=2 * int(radius_px) + 1, mode="constant", cval=False)
    return edge


def depth_metrics(pred_hw, gt_hw) -> dict[str, float]:
    """SimpleRecon depth metrics of one frame.

    Args:
        pred_hw: predicted z-depth in metres, [h, w] (NumPy or torch; leading 1-dims allowed),
            at any resolution; it is nearest-upsampled to the GT resolution. NaN / <= 0 = invalid.
        gt_hw: ground-truth z-depth in metres [H, W]; valid where finite and > 0.5 m.

    Returns:
        dict with :data:`DEPTH_METRIC_KEYS`: ``abs_diff``, ``rmse`` in metres, ``abs_rel``,
        ``sq_rel``, ``rmse_log`` unitless, ``a5 .. a3`` in percent (0-100). All NaN when the GT
        has no valid pixel; continuous metrics NaN when no valid pixel has a valid prediction.
    """
    gt = _as_hw(gt_hw, "gt_hw")
    pred = _as_hw(pred_hw, "pred_hw")
    # An empty prediction is treated as invalid everywhere.
    pred = np.full(gt.shape, np.nan) if pred.size == 0 else upsample_nearest(pred, gt.shape)
    valid = valid_gt_mask(gt)
    n_valid = int(valid.sum())
    if n_valid == 0:
        return dict.fromkeys(DEPTH_METRIC_KEYS, math.nan)

    d = gt[valid]
    p = pred[valid]
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(p) & (p > 0)
    out: dict[str, float] = {}
    if ok.any():
        dd, pp = d[ok], p[ok]
        err = dd - pp
        out["abs_diff"] = float(np.mean(np.abs(err)))
        out["abs_rel"] = float(np.mean(np.abs(err) / dd))
        out["sq_rel"] = float(np.mean(err**2 / dd))
        out["rmse"] = float(np.sqrt(np.mean(err**2)))
        out["rmse_log"] = float(np.sqrt(np.mean((np.log(dd) - np.log(pp)) ** 2)))
        delta = np.maximum(dd / pp, pp / dd)
    else:
        for k in ("abs_diff", "abs_rel", "sq_rel", "rmse", "rmse_log"):
            out[k] = math.nan
        delta = np.zeros(0)
    for k, t in _DELTAS.items():
        # Invalid predictions at valid GT pixels count as failures (denominator n_valid).
        out[k] = float(100.0 * np.count_nonzero(delta < t) / n_valid)
    return {k: out[k] for k in DEPTH_METRIC_KEYS}


def _is_skipped(m: Mapping[str, float]) -> bool:
    return all(not np.isfinite(m.get(k, math.nan)) for k in DEPTH_METRIC_KEYS)


def average_frames(frame_metrics: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """Mean of per-frame :func:`depth_metrics` dicts.

    Frames without valid GT (all-NaN dicts) are skipped; other NaN entries are ignored per key.
    Adds ``n_frames``, the number of frames averaged. Keys are NaN when nothing is left.
    """
    kept = [m for m in frame_metrics if not _is_skipped(m)]
    out: dict[str, float] = {}
    for k in DEPTH_METRIC_KEYS:
        vals = np.array([m[k] for m in kept], dtype=np.float64)
        vals = vals[np.isfinite(vals)]
        out[k] = float(vals.mean()) if vals.size else math.nan
    out["n_frames"] = len(kept)
    return out


def average_scenes(scene_frame_metrics: Mapping[str, Sequence[Mapping[str, float]]]) -> dict:
    """Frame- and scene-averaged metrics of several scenes.

    Args:
        scene_frame_metrics: scene name -> list of per-frame :func:`depth_metrics` dicts.

    Returns:
        ``{"frame_average": ..., "scene_average": ..., "scenes": {name: frame average}}``;
        ``frame_average`` pools the frames of all scenes, ``scene_average`` is the plain mean of
        the per-scene frame averages (scenes without a usable frame are skipped).
    """
    scenes = {name: average_frames(ms) for name, ms in scene_frame_metrics.items()}
    pooled = average_frames(m for ms in scene_frame_metrics.values() for m in ms)
    usable = [s for s in scenes.values() if s["n_frames"] > 0]
    scene_avg: dict[str, float] = {}
    for k in DEPTH_METRIC_KEYS:
        vals = np.array([s[k] for s in usable], dtype=np.float64)
        vals = vals[np.isfinite(vals)]
        scene_avg[k] = float(vals.mean()) if vals.size else math.nan
    scene_avg["n_scenes"] = len(usable)
    return {"frame_average": pooled, "scene_average": scene_avg, "scenes": scenes}


def _read_prediction_file(path: Path) -> np.ndarray:
    if path.suffix == ".npz":
        with np.load(path) as z:
            if "depth" not in z:
                raise UserError(f"{path}: prediction .npz has no key 'depth' (keys: {', '.join(z.files)})")
            return np.asarray(z["depth"], dtype=np.float32)
    if path.suffix == ".npy":
        return np.asarray(np.load(path), dtype=np.float32)
    with Image.open(path) as im:
        raw = np.asarray(im)
    if raw.dtype.kind not in "ui":
        raise UserError(f"{path}: prediction PNG must be 16-bit millimetres, got {raw.dtype}")
    try:
        check_depth_raw(raw, path, 1000.0)  # an 8-bit PNG cannot hold millimetres
    except ScanError as e:
        raise UserError(str(e)) from None
    d = raw.astype(np.float32) / 1000.0
    d[raw == 0] = np.nan
    return d


def read_predicted_depth(path: str | os.PathLike) -> np.ndarray:
    """A predicted depth map [H, W] float32 metres (NaN invalid) from one prediction file.

    ``.npz`` (key ``depth``, float metres, NaN invalid), ``.npy`` (float metres) or ``.png``
    (16-bit millimetres, 0 invalid; an 8-bit PNG is refused). :class:`UserError` naming the file
    when it cannot be read or is not [H, W] (leading 1-dims allowed).
    """
    path = Path(path)
    try:
        d = _read_prediction_file(path)
    except UserError:
        raise
    except Exception as e:
        raise UserError(f"{path}: cannot read predicted depth ({type(e).__name__}: {e})") from None
    d = np.squeeze(d)
    if d.ndim != 2:
        raise UserError(f"{path}: predicted depth must be [H, W], got shape {d.shape}")
    return d
