"""Metric scale of a capture whose poses are in unknown units, estimated by the depth network itself.

Structure from motion gives poses up to a scale. The network's cost volume matches along depth planes in
metres (0.25-5 m) and its image encoder has learned how big rooms and furniture look, so its depth agrees
with the frames only when the poses are in metres: with the translations multiplied by a candidate
factor ``s``, each reference frame's predicted depth is used to warp its sources onto it, and the
photometric error of that warp (SSIM + L1, minimum over sources, per-frame brightness fit; the
self-supervised loss of :mod:`simplerecon.selfsup.losses`) is lowest near the true scale. Measured on a
real capture (docs/experiments.md): the error falls from 0.068 at 0.7x to 0.050 at 1x and rises to 0.064
at 1.4x.

:func:`estimate_scale` scans candidates on a coarse logarithmic grid, refines around the best, fits a
parabola in log scale, and reports the spread of the per-view minima. :func:`ensure_metric` applies the
user's ``--scale``, else the estimate for a scan its reader marked non-metric.
"""

from __future__ import annotations

import logging
import time
import warnings
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from simplerecon.core.errors import ScanError, SimpleReconWarning
from simplerecon.core.geometry import invert_pose, scale_intrinsics
from simplerecon.data.keyframes import select_sources
from simplerecon.data.scan import Scan, scale_scan
from simplerecon.model import DepthModel
from simplerecon.pipeline.engine import KeyframeInput, ReconstructionEngine, model_input
from simplerecon.selfsup.losses import photometric_loss

__all__ = ["ScaleEstimate", "estimate_scale", "ensure_metric", "typical_step"]

log = logging.getLogger(__name__)

#: Candidate steps between frames used as sources (metres) the coarse grid spans: from a slow pan
#: (5 mm) to photos a metre apart.
STEP_RANGE_M = (0.005, 1.0)
#: Coarse grid ratio (sqrt 2) and the fine grid around its best (2^(1/8) steps, +-sqrt 2).
COARSE_RATIO = 2**0.5
#: Frames either side of a reference that may serve as the network's sources.
SOURCE_WINDOW = 30
FINE_STEPS = np.arange(-4, 5) / 8


@dataclass
class ScaleEstimate:
    """Metres per pose unit (the minimum of the views' summed error), the spread of the views' own minima
    around it (relative: 0.05 = 5 %) and their median, the views used, the scored candidates
    ``[(scale, mean error)]`` and the time taken (seconds)."""

    scale: float
    spread: float
    views: list[str]
    candidates: list[tuple[float, float]] = field(default_factory=list)
    per_view: list[float] = field(default_factory=list)
    view_median: float = 0.0
    seconds: float = 0.0
    method: str = "photometric"

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__.items())


def typical_step(poses_n44: np.ndarray) -> float:
    """Median distance between consecutive camera centres (pose units); 0 for fewer than 2 poses."""
    c = np.asarray(poses_n44)[:, :3, 3]
    d = np.linalg.norm(np.diff(c, axis=0), axis=1)
    d = d[d > 0]
    return float(np.median(d)) if d.size else 0.0


def _to_tensor(img_hw3: np.ndarray, hw: tuple[int, int]) -> torch.Tensor:
    x = torch.from_numpy(img_hw3).permute(2, 0, 1)[None].float() / 255
    return F.interpolate(x, size=hw, mode="area")


def _K44(K: np.ndarray) -> torch.Tensor:
    out = np.eye(4)
    out[:3, :3] = K
    return torch.from_numpy(out).float()[None]


class _Scorer:
    """Photometric error of chosen reference views for a candidate scale (inputs loaded once)."""

    def __init__(self, model: DepthModel, scan: Scan, refs: list[int], precision: str):
        self.engine = ReconstructionEngine(model, precision=precision)
        self.scan, self.refs = scan, refs
        self.poses = scan.poses()
        self._inputs: dict[int, KeyframeInput] = {}

    def _input(self, i: int, s: float) -> KeyframeInput:
        if i not in self._inputs:
            self._inputs[i] = model_input(self.scan[i], self.engine.input_size)
        x = self._inputs[i]
        T = x.world_T_cam.copy()
        T[:3, 3] *= s
        return replace(x, world_T_cam=T)

    def inputs(self, r: int, s: float, n: int) -> list[int]:
        """The network's sources for ``r`` at candidate scale ``s``: chosen by metric baseline among the
        frames near it, as the reconstruction would choose them at that scale."""
        lo, hi = max(0, r - SOURCE_WINDOW), min(len(self.poses), r + SOURCE_WINDOW + 1)
        cand = [j for j in range(lo, hi) if j != r]
        P = self.poses[cand].copy()
        P[:, :3, 3] *= s
        ref = self.poses[r].copy()
        ref[:3, 3] *= s
        return [cand[k] for k in select_sources(ref, P, n)]

    def errors(self, s: float, n_sources: int) -> np.ndarray:
        """Per reference view: the photometric error with the poses' translations times ``s``."""
        out = []
        for r in self.refs:
            ref = self._input(r, s)
            # scored against the network's own sources: fixed judges (the nearest frames in capture order)
            # put the HoloLens optimum 23 % low, these 6 % high (docs/experiments.md)
            srcs = [self._input(j, s) for j in self.inputs(r, s, n_sources)]
            depth, K, _, _ = self.engine.predict(ref, srcs)
            h, w = depth.shape
            size = self.engine.input_size
            src_K = torch.cat([_K44(scale_intrinsics(x.K, size, (w, h))) for x in srcs])[None]
            src_T_ref = np.stack([invert_pose(x.world_T_cam) @ ref.world_T_cam for x in srcs])
            d = torch.from_numpy(np.nan_to_num(depth, nan=float(np.nanmedian(depth))))[None, None]
            ref_t = _to_tensor(ref.image, (h, w))
            src_t = torch.cat([_to_tensor(x.image, (h, w)) for x in srcs])[None]
            with torch.no_grad():
                loss, _ = photometric_loss(
                    ref_t, src_t, d, _K44(K), src_K, torch.from_numpy(src_T_ref).float()[None], automask=False
                )
            out.append(float(loss))
        return np.asarray(out)


def _parabola_min(x: np.ndarray, y: np.ndarray) -> float:
    """The minimum of the least-squares parabola through all points (x: log scale): the error's basin is
    wide and flat near the optimum, so a fit through every point of the window is steadier than one
    through the lowest three. The lowest point when the fit opens downwards or leaves the window."""
    i = int(np.argmin(y))
    if len(x) < 3:
        return float(x[i])
    a, b, _ = np.polyfit(x, y, 2)
    if a <= 0:
        return float(x[i])
    return float(np.clip(-b / (2 * a), x.min(), x.max()))


def estimate_scale(
    model: DepthModel,
    scan: Scan,
    n_views: int = 8,
    precision: str = "auto",
    progress: bool = False,
    around: float | None = None,
) -> ScaleEstimate:
    """Metres per pose unit of ``scan`` (its poses in any units), from the network's photometric agreement.

    ``n_views`` reference frames spread over the capture are predicted at each candidate scale.
    ``around`` (metres per pose unit known within +-40 %) skips the coarse grid: only the fine one
    around it is scored. Raises :class:`ScanError` when the camera does not move (no translation to scale).
    """

    t0 = time.perf_counter()
    step = typical_step(scan.poses())
    if step <= 0:
        raise ScanError(f"{scan.root}: the camera does not move; a scale cannot be estimated")
    n = len(scan)
    refs = sorted({int(round(v)) for v in np.linspace(min(3, n - 1), max(0, n - 4), n_views)})
    scorer = _Scorer(model, scan, refs, precision)
    n_src = model.config.num_sources
    lo, hi = (np.log(v / step) for v in STEP_RANGE_M)
    coarse = np.exp(np.arange(lo, hi + 1e-9, np.log(COARSE_RATIO))) if around is None else np.array([around])
    scored: dict[float, np.ndarray] = {}
    bar = tqdm(total=len(coarse) + len(FINE_STEPS), desc="estimating scale", unit="candidate",
               disable=None if progress else True)  # fmt: skip
    for s in coarse:
        scored[float(s)] = scorer.errors(float(s), n_src)
        bar.update()
    best = min(scored, key=lambda s: scored[s].mean())
    for k in FINE_STEPS:
        s = float(best * 2.0**k)
        if s not in scored:
            scored[s] = scorer.errors(s, n_src)
        bar.update()
    bar.close()
    xs = np.array(sorted(scored))
    fine = xs[(xs >= best / COARSE_RATIO * 0.999) & (xs <= best * COARSE_RATIO * 1.001)]
    errs = np.stack([scored[float(s)] for s in fine])  # [candidates, views]
    # the summed error (all views share one scale), not the median of the views' own minima: on the
    # HoloLens walk with its true poses the former is 5.7 % high, the latter 0.5 %, but on SfM poses of its
    # second half (scale drift along the walk) -6 % against -18 % (docs/experiments.md)
    scale = float(np.exp(_parabola_min(np.log(fine), errs.mean(1))))
    per_view = [float(np.exp(_parabola_min(np.log(fine), errs[:, v]))) for v in range(errs.shape[1])]
    view_median = float(np.exp(np.median(np.log(per_view))))
    spread = float(np.median(np.abs(np.log(np.asarray(per_view) / scale))))
    return ScaleEstimate(
        scale=scale,
        spread=float(np.expm1(spread)),
        views=[scan[r].frame_id for r in refs],
        candidates=[(float(s), float(scored[float(s)].mean())) for s in xs],
        per_view=per_view,
        view_median=view_median,
        seconds=time.perf_counter() - t0,
    )


def ensure_metric(
    model: DepthModel, scan: Scan, scale: float | None = None, precision: str = "auto", progress: bool = False
) -> tuple[Scan, dict[str, Any] | None]:
    """``scan`` in metres: with ``scale`` (the user's metres per pose unit) its translations times that;
    else, when its reader marked it non-metric (``scan.metric`` False), times the network's estimate, with a
    warning naming the file and the estimate. Returns the scan and a record of what was applied (None:
    nothing changed)."""
    if scale is not None:
        return scale_scan(scan, scale), {"scale": scale, "method": "given"}
    if scan.metric:
        return scan, None
    est = estimate_scale(model, scan, precision=precision, progress=progress)
    warnings.warn(
        f"{scan.metric_note or scan.root}: the poses are not in metres; estimated scale {est.scale:.4g} m per "
        f"pose unit (spread {100 * est.spread:.1f} %) applied. Pass --scale to set it.",
        SimpleReconWarning,
        stacklevel=2,
    )
    return scale_scan(scan, est.scale), {**est.to_json(), "method": "estimated (photometric)"}
