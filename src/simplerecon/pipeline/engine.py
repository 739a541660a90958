"""The one per-keyframe step of every reconstruction: sources -> predict -> clean -> fuse -> latency.

``reconstruct`` (offline, :mod:`simplerecon.pipeline.reconstruct`), ``live`` (a stream,
:mod:`simplerecon.pipeline.live`) and ``demo`` all run :class:`ReconstructionEngine`; they differ
only in how they choose keyframes and sources and what they write. Images reach the network at
its input size, resized the way the capture format says (:func:`model_input`,
:func:`resize_input`), so a frame gives the same depth whichever mode processes it.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Hashable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch
import trimesh

from simplerecon.core.geometry import scale_intrinsics
from simplerecon.core.image import Size, resize_color
from simplerecon.data.scan import Frame
from simplerecon.fusion import TSDFFuser
from simplerecon.fusion.confidence import ConfidenceFilter
from simplerecon.fusion.config import FusionConfig
from simplerecon.fusion.consistency import ConsistencyFilter, DepthView, nearest_views
from simplerecon.model import DepthModel, MatchingFeatureCache

__all__ = [
    "KeyframeInput",
    "KeyframeResult",
    "LatencyLog",
    "EngineObserver",
    "ReconstructionEngine",
    "clean_depth",
    "color_for_depth",
    "model_input",
    "resize_input",
]

#: How colour is brought to the depth resolution for colour fusion.
COLOR_FUSION_RESAMPLE = "bicubic"
#: Earlier keyframes kept for the consistency filter of a stream (its neighbours are the nearest of these).
PAST_VIEWS = 32


@dataclass
class KeyframeInput:
    """One view as the network takes it: uint8 RGB [H, W, 3] at the model's input size, its K [3, 3]
    (pixels, at that size) and ``world_T_cam`` [4, 4] (camera-to-world, metres)."""

    frame_id: Hashable
    image: np.ndarray
    K: np.ndarray
    world_T_cam: np.ndarray


@dataclass
class KeyframeResult:
    """A fused keyframe: depth float32 [h, w] metres (NaN invalid) with its K [3, 3], the pose, the
    sources used, the colour fused (uint8 [h, w, 3] or None) and the stage times (milliseconds).
    With the confidence or consistency filter, ``fused_depth`` is the filtered depth that was fused
    (``depth`` stays the keyframe's own) and ``kept`` the fraction of its valid pixels that passed
    (both None without a filter). ``confidence``: the cost volume's map [h, w] the confidence filter
    was given (None without one)."""

    frame_id: Hashable
    depth: np.ndarray
    K: np.ndarray
    world_T_cam: np.ndarray
    source_ids: tuple = ()
    color: np.ndarray | None = None
    depth_ms: float | None = None
    fusion_ms: float | None = None
    kept: float | None = None
    fused_depth: np.ndarray | None = None
    confidence: np.ndarray | None = None


def model_input(frame: Frame, size: Size) -> KeyframeInput:
    """A scan frame at the network's input ``size`` = (width, height), resized with the frame's own
    filter (``frame.color_resample``: bicubic for 7-Scenes, bilinear otherwise)."""
    img, K = frame.load_color(size)
    return KeyframeInput(frame.frame_id, np.array(img), np.asarray(K, np.float64), np.asarray(frame.world_T_cam))


def resize_input(
    frame_id: Hashable, image: np.ndarray, K_33: np.ndarray, world_T_cam: np.ndarray, size: Size, resample: str
) -> KeyframeInput:
    """A streamed frame (uint8 [H, W, 3], K at that size) brought to the network's input ``size``
    with the ``resample`` filter, the same operation as :meth:`Frame.load_color`."""
    h, w = image.shape[:2]
    img = resize_color(image, size, resample)
    K = np.asarray(K_33, np.float64)
    if (w, h) != tuple(size):
        K = scale_intrinsics(K, (w, h), size)
    return KeyframeInput(frame_id, img, K, np.asarray(world_T_cam, np.float64))


def clean_depth(depth_hw: np.ndarray) -> np.ndarray:
    """float32 depth with every non-finite or non-positive value as NaN (invalid)."""
    d = np.asarray(depth_hw, np.float32)
    return np.where(np.isfinite(d) & (d > 0), d, np.nan).astype(np.float32)


def color_for_depth(image_hw3: np.ndarray, depth_shape: tuple[int, int]) -> np.ndarray:
    """The colour image at the depth map's resolution ``(h, w)``, for colour fusion."""
    h, w = depth_shape
    if image_hw3.shape[:2] == (h, w):
        return image_hw3
    return resize_color(image_hw3, (w, h), COLOR_FUSION_RESAMPLE)


@dataclass
class LatencyLog:
    """Per-stage times in milliseconds, with one summary for every mode."""

    times_ms: dict[str, list[float]] = field(default_factory=dict)

    def add(self, stage: str, ms: float) -> None:
        """Record ``ms`` milliseconds for ``stage``."""
        self.times_ms.setdefault(stage, []).append(float(ms))

    def get(self, stage: str) -> list[float]:
        """The times of ``stage`` (milliseconds), in order."""
        return self.times_ms.get(stage, [])

    def summary(self, stages: Sequence[str] | None = None) -> dict[str, dict[str, Any]]:
        """``{stage: {"n", "p50_ms", "p95_ms", "mean_ms"}}`` (None where a stage has no sample)."""
        return {s: latency_summary(self.get(s)) for s in (stages or list(self.times_ms))}


def latency_summary(times_ms: Sequence[float]) -> dict[str, Any]:
    """n, p50, p95 and mean of times in milliseconds (None where there is no sample)."""
    a = np.asarray(times_ms, np.float64)
    if not a.size:
        return {"n": 0, "p50_ms": None, "p95_ms": None, "mean_ms": None}
    return {
        "n": int(a.size),
        "p50_ms": float(np.percentile(a, 50)),
        "p95_ms": float(np.percentile(a, 95)),
        "mean_ms": float(a.mean()),
    }


class EngineObserver(Protocol):
    """Watches an engine (e.g. :class:`~simplerecon.pipeline.rerun_log.RerunLogger`): called after each
    fused keyframe (with the keyframe's input image at any size, or None) and each mesh extraction."""

    def on_keyframe(self, kf: KeyframeResult, image: np.ndarray | None) -> None: ...

    def on_mesh(self, mesh: trimesh.Trimesh) -> None: ...


class ReconstructionEngine:
    """Depth for keyframes and their fusion into one TSDF, timed per stage.

    Args:
        model: the depth network (``model.predict`` API); it stays on its own device.
        fusion: TSDF settings.
        device: the fuser's device.
        color: fuse colour (the keyframe image at the depth resolution).
        flip_average: predict each keyframe also mirrored and keep the geometric mean.
        feature_cache: a :class:`~simplerecon.model.MatchingFeatureCache` to reuse the matching
            features of frames seen before (streaming), or None.
        observer: an :class:`EngineObserver` told of every fused keyframe and mesh extraction
            (the Rerun live view), or None. It sees the results; it changes nothing.
    """

    def __init__(
        self,
        model: DepthModel,
        fusion: FusionConfig | None = None,
        device: str = "cpu",
        color: bool = False,
        flip_average: bool = False,
        feature_cache: MatchingFeatureCache | None = None,
        observer: EngineObserver | None = None,
        precision: str = "auto",
    ) -> None:
        self.model = model
        self.precision = precision
        self.observer = observer
        self.fusion = (fusion or FusionConfig()).validate()
        self.fuser = TSDFFuser.from_config(self.fusion, device)
        self.color = color
        self.flip_average = flip_average
        self.feature_cache = feature_cache
        self.latency = LatencyLog()
        self.consistency = ConsistencyFilter.from_config(self.fusion)
        self.confidence = ConfidenceFilter.from_config(self.fusion)
        self._past: deque[DepthView] = deque(maxlen=PAST_VIEWS)  # a stream's earlier keyframes

    @property
    def input_size(self) -> Size:
        """(width, height) of the network input."""
        return tuple(self.model.image_size)

    def predict(
        self, ref: KeyframeInput, sources: Sequence[KeyframeInput]
    ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray | None]:
        """Depth of ``ref`` from its ``sources``: (float32 [h, w] metres, NaN invalid; K [3, 3]; milliseconds;
        the cost volume's confidence float32 [h, w], see :class:`~simplerecon.model.DepthPrediction`, or None)."""
        if not sources:
            raise ValueError(f"keyframe {ref.frame_id}: no source frame")
        ids = [ref.frame_id, *(s.frame_id for s in sources)] if self.feature_cache is not None else None
        t0 = time.perf_counter()
        with torch.inference_mode():
            pred = self.model.predict(
                ref.image,
                ref.K,
                ref.world_T_cam,
                [s.image for s in sources],
                np.stack([s.K for s in sources]),
                np.stack([s.world_T_cam for s in sources]),
                feature_cache=self.feature_cache,
                frame_ids=ids,
                flip_average=self.flip_average,
                precision=self.precision,
            )
        depth = clean_depth(pred.depth.float().cpu().numpy())
        K = pred.K.cpu().numpy().astype(np.float64)
        conf = None if pred.confidence is None else pred.confidence.float().cpu().numpy()
        ms = 1000 * (time.perf_counter() - t0)
        self.latency.add("depth", ms)
        return depth, K, ms, conf

    def fuse(
        self,
        frame_id: Hashable,
        depth_hw: np.ndarray,
        K_33: np.ndarray,
        world_T_cam: np.ndarray,
        image=None,
        neighbours: Sequence[DepthView] | None = None,
        confidence: np.ndarray | None = None,
    ) -> KeyframeResult:
        """Integrate one depth map (``image`` at any size: its colour is fused when ``color`` is set).

        With the confidence filter (``fusion.confidence_ratio > 0``) pixels of low cost-volume
        ``confidence`` (float32 [h, w], from :meth:`predict`; None: none dropped) are dropped first.
        With the consistency filter (``fusion.consistency_views > 0``) the depth is then checked
        against ``neighbours`` (offline: the keyframe's nearest before and after it, their own depth
        unfiltered), or, when None, against the nearest of the earlier keyframes fused this way (a
        stream: past views only). ``kept``: the fraction of valid pixels that passed both.
        """
        col = color_for_depth(image, depth_hw.shape) if (self.color and image is not None) else None
        kept = fused = None
        if self.confidence.enabled and confidence is not None:
            fused, kept = self.confidence.apply(depth_hw, confidence)
        if self.consistency.enabled:
            checked, kept_c = self._filter(
                depth_hw if fused is None else fused, K_33, world_T_cam, neighbours, depth_hw
            )
            fused, kept = checked, kept_c * (1.0 if kept is None else kept)
        t0 = time.perf_counter()
        self.fuser.integrate(depth_hw if fused is None else fused, K_33, world_T_cam, col)
        ms = 1000 * (time.perf_counter() - t0)
        self.latency.add("fusion", ms)
        out = KeyframeResult(frame_id, depth_hw, K_33, np.asarray(world_T_cam), color=col, fusion_ms=ms, kept=kept)
        out.fused_depth, out.confidence = fused, confidence
        return out

    def _filter(self, depth_hw, K_33, world_T_cam, neighbours, own_depth_hw) -> tuple[np.ndarray, float]:
        """The consistency-filtered depth and the fraction kept, timed as stage "consistency"; a stream
        remembers ``own_depth_hw`` (the unfiltered depth) for the keyframes after it."""
        t0 = time.perf_counter()
        view = DepthView(depth_hw, np.asarray(K_33), np.asarray(world_T_cam))
        if neighbours is None:  # a stream: the nearest earlier keyframes
            past = list(self._past)
            near = nearest_views(view.world_T_cam, [v.world_T_cam for v in past], self.consistency.views)
            neighbours = [past[i] for i in near]
            self._past.append(DepthView(own_depth_hw, view.K, view.world_T_cam))
        depth, kept = self.consistency.apply(view, neighbours)
        self.latency.add("consistency", 1000 * (time.perf_counter() - t0))
        return depth, kept

    def notify(self, kf: KeyframeResult, image: np.ndarray | None = None) -> None:
        """Tell the observer (if any) of a fused keyframe."""
        if self.observer is not None:
            self.observer.on_keyframe(kf, image)

    def step(self, ref: KeyframeInput, sources: Sequence[KeyframeInput]) -> KeyframeResult:
        """Predict ``ref``'s depth from ``sources`` and fuse it (the observer is told)."""
        depth, K, depth_ms, conf = self.predict(ref, sources)
        out = self.fuse(ref.frame_id, depth, K, ref.world_T_cam, ref.image, confidence=conf)
        out.source_ids, out.depth_ms = tuple(s.frame_id for s in sources), depth_ms
        self.notify(out, ref.image)
        return out

    def extract_mesh(self, single_walled: bool = True) -> trimesh.Trimesh:
        """The current mesh (only changed chunks are re-meshed), timed as stage "mesh_update"."""
        t0 = time.perf_counter()
        mesh = self.fuser.extract_mesh(single_walled=single_walled)
        self.latency.add("mesh_update", 1000 * (time.perf_counter() - t0))
        if self.observer is not None:
            self.observer.on_mesh(mesh)
        return mesh
