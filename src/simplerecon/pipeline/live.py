"""Live mode: frames arrive one at a time (phone, robot); depth and mesh follow incrementally.

>>> live = LiveReconstructor(model, mesh_every=10)
>>> for image, K, world_T_cam in stream:           # uint8 [H, W, 3], K [3, 3] at that size, 4x4
...     r = live.add_frame(image, K, world_T_cam)    # r.is_keyframe, r.depth, r.depth_ms, ...
>>> mesh = live.finish()                             # trimesh.Trimesh; live.latency() has p50 / p95

With ``workers=N`` (N > 1) the depth of N keyframes is predicted at the same time in worker threads
(PyTorch releases the GIL; give each worker one intra-op thread), while the calling thread fuses the
finished ones in keyframe order: ``add_frame`` then returns at once, and each result's ``completed``
lists the keyframes fused during that call (``finish`` fuses the rest). Depth, fusion order and mesh
are the same as with one worker.

Per frame: the streaming DVMVS keyframe decision (:class:`~simplerecon.data.keyframes.KeyframeSelector`);
for a keyframe with sources, the shared per-keyframe step of every mode
(:class:`~simplerecon.pipeline.engine.ReconstructionEngine`: predict with a
:class:`~simplerecon.model.MatchingFeatureCache`, so each frame's matching features are computed once
and reused whenever it serves as a source later; clean; fuse), and the mesh is re-extracted every
``mesh_every`` keyframes (incrementally: only changed chunks are re-meshed). Poses are
``world_T_cam`` (camera-to-world, metres); a pose that is None or not finite counts as lost tracking.

For a replay on a clock (frames arrive at the capture's pace, the newest keyframe is taken when the
reconstructor is busy and the older waiting ones are dropped) the two halves of ``add_frame`` are
separate: :meth:`LiveReconstructor.decide` (the keyframe decision, microseconds), then
:meth:`LiveReconstructor.submit` or :meth:`LiveReconstructor.drop` for a keyframe with sources;
:mod:`simplerecon.pipeline.realtime` runs that loop.

With ``rerun`` / ``rerun_save`` (:class:`~simplerecon.pipeline.rerun_log.RerunLogger`, the same
engine observer as ``reconstruct``) each keyframe's colour, depth and camera and every mesh update
go to the Rerun viewer or an ``.rrd`` recording; :meth:`LiveReconstructor.finish` closes it.
"""

from __future__ import annotations

import os
import time
import warnings
from collections import deque
from collections.abc import Callable, Hashable
from concurrent import futures
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import trimesh

from simplerecon.core.cache import LRUCache
from simplerecon.core.errors import ScanError
from simplerecon.core.image import DEFAULT_RESAMPLE
from simplerecon.data.keyframes import BUFFER_SIZE, KeyframeSelector
from simplerecon.fusion import save_mesh_ply
from simplerecon.fusion.meshing import save_mesh
from simplerecon.model import DepthModel, MatchingFeatureCache
from simplerecon.pipeline.config import LiveConfig
from simplerecon.pipeline.engine import KeyframeInput, ReconstructionEngine, resize_input
from simplerecon.pipeline.outputs import atomic_write_json
from simplerecon.pipeline.report import scan_up
from simplerecon.pipeline.rerun_log import RerunLogger, open_rerun

__all__ = ["LiveFrameResult", "LiveReconstructor"]

#: Frames kept for use as sources (the keyframe buffer plus a margin).
_KEEP_FRAMES = BUFFER_SIZE + 4


@dataclass
class LiveFrameResult:
    """Outcome of :meth:`LiveReconstructor.add_frame` (times in milliseconds)."""

    frame_id: Hashable
    is_keyframe: bool
    depth: np.ndarray | None = None  # float32 [h, w] metres (NaN invalid) when predicted
    K: np.ndarray | None = None  # [3, 3] intrinsics of ``depth``
    confidence: np.ndarray | None = None  # float32 [h, w] the cost volume's contrast (DepthPrediction.confidence)
    source_ids: tuple = ()
    depth_ms: float | None = None
    fusion_ms: float | None = None
    mesh_updated: bool = False
    mesh_ms: float | None = None
    pending: bool = False  # depth still being predicted by a worker (``workers > 1``)
    completed: list[LiveFrameResult] = field(default_factory=list)  # keyframes fused during this call
    dropped: bool = False  # a keyframe whose depth was never predicted (:meth:`LiveReconstructor.drop`)
    # (reference input, source inputs) of a decided keyframe with sources, until submitted or dropped
    _job: tuple | None = field(default=None, repr=False, compare=False)

    @property
    def needs_depth(self) -> bool:
        """Whether this is a decided keyframe with sources still to submit or drop."""
        return self._job is not None


class _LazyInput:
    """A keyframe's network input made on first use: a replay from disk decodes a keyframe only when
    its depth is predicted or it serves as a source (a dropped keyframe may never be decoded). A frame
    that cannot be read raises the same :class:`ScanError` on every use without reading it again."""

    def __init__(self, make: Callable[[], KeyframeInput]) -> None:
        self._make: Callable[[], KeyframeInput] | None = make
        self._value: KeyframeInput | None = None
        self._error: ScanError | None = None

    def get(self) -> KeyframeInput:
        if self._error is not None:
            raise self._error
        if self._value is None:
            try:
                self._value = self._make()
            except ScanError as e:
                self._error = e
                raise
            finally:
                self._make = None  # drop the closure (it may hold a frame) once it has run
        return self._value


def _resolve(x: KeyframeInput | _LazyInput) -> KeyframeInput:
    return x.get() if isinstance(x, _LazyInput) else x


class LiveReconstructor:
    """Incremental depth + TSDF fusion over a stream of posed frames.

    Args:
        model: :class:`~simplerecon.model.DepthModel`.
        config: :class:`~simplerecon.pipeline.config.LiveConfig` (fusion settings, device,
            ``mesh_every``, ``use_feature_cache``, ``color``); keyword arguments change single fields,
            with fusion settings flat (``voxel_size=``, ``max_depth=``, ``trunc_voxels=``, ``fuser=``).
        name: the stream's name (the Rerun recording id).
    """

    def __init__(
        self, model: DepthModel, config: LiveConfig | None = None, name: str = "live", **settings: Any
    ) -> None:
        self.config = LiveConfig.from_kwargs(config, **settings).validate()
        cfg = self.config
        self.model = model
        self.size = tuple(model.image_size)
        self.selector = KeyframeSelector(num_sources=model.config.num_sources)
        self.cache = MatchingFeatureCache(capacity=_KEEP_FRAMES) if cfg.use_feature_cache else None
        self.rerun: RerunLogger | None = open_rerun(cfg.rerun, cfg.rerun_save, name) if cfg.rerun_enabled else None
        self.engine = ReconstructionEngine(
            model,
            cfg.fusion,
            cfg.device,
            cfg.color,
            feature_cache=self.cache,
            observer=self.rerun,
            precision=cfg.precision,
        )
        self.fuser = self.engine.fuser
        self.mesh_every = int(cfg.mesh_every)
        # keyframes that can still be sources (a replay's are made on first use)
        self._inputs: LRUCache[KeyframeInput | _LazyInput] = LRUCache(_KEEP_FRAMES)
        self.mesh: trimesh.Trimesh | None = None
        self.n_frames = self.n_keyframes = self.n_predicted = self.n_dropped = 0
        self.keyframe_poses: list[np.ndarray] = []
        self.workers = int(cfg.workers)
        self._pool = ThreadPoolExecutor(self.workers, thread_name_prefix="sr-depth") if self.workers > 1 else None
        self._pending: deque[tuple[LiveFrameResult, KeyframeInput, list[KeyframeInput], Future]] = deque()
        #: a real-time replay's summary (:class:`~simplerecon.pipeline.realtime.RealtimeStats`), in ``latency()``
        self.realtime: dict[str, Any] | None = None

    @property
    def depth_ms(self) -> list[float]:
        return self.engine.latency.get("depth")

    @property
    def fusion_ms(self) -> list[float]:
        return self.engine.latency.get("fusion")

    @property
    def mesh_ms(self) -> list[float]:
        return self.engine.latency.get("mesh_update")

    @property
    def keyframe_decision_ms(self) -> list[float]:
        return self.engine.latency.get("keyframe_decision")

    def add_frame(
        self,
        image: np.ndarray | Callable[[], np.ndarray],
        K_33: np.ndarray,
        world_T_cam: np.ndarray | None,
        frame_id: Hashable | None = None,
        gap: int = 1,
        resample: str = DEFAULT_RESAMPLE,
    ) -> LiveFrameResult:
        """Offer the next frame: uint8 RGB [H, W, 3], K [3, 3] (pixels, at that size), 4×4 camera-to-world.
        ``image`` may also be a function returning the image, called only when the frame is a keyframe
        (a replay from disk then decodes only keyframes).

        ``gap`` = capture frames since the previous call (> 1 when frames were skipped). ``resample``:
        the filter that brings the image to the network's input size (a scan frame's
        ``color_resample``: bicubic for 7-Scenes), as offline reconstruction does.
        """
        out = self.decide(image, K_33, world_T_cam, frame_id, gap, resample)
        if out.needs_depth:
            out.completed = self.submit(out, wait=True)
        return out

    def decide(
        self,
        image: np.ndarray | Callable[[], np.ndarray],
        K_33: np.ndarray,
        world_T_cam: np.ndarray | None,
        frame_id: Hashable | None = None,
        gap: int = 1,
        resample: str = DEFAULT_RESAMPLE,
    ) -> LiveFrameResult:
        """The keyframe decision for the next frame (arguments as :meth:`add_frame`), no depth yet.

        A keyframe becomes a possible source of later keyframes at once (its image is made when first
        needed); one with sources comes back with ``needs_depth`` set, for :meth:`submit` or :meth:`drop`.
        Its sources are fixed here, from the keyframes decided before it, so a keyframe predicted late
        gets the same sources (and depth) as in a stream fed without waiting.
        """
        fid = self.n_frames if frame_id is None else frame_id
        self.n_frames += 1
        t0 = time.perf_counter()
        is_kf, sources = self.selector.push(fid, world_T_cam, gap=gap)
        self.engine.latency.add("keyframe_decision", 1000 * (time.perf_counter() - t0))
        out = LiveFrameResult(fid, bool(is_kf))
        if not is_kf:
            return out
        self.n_keyframes += 1
        self.keyframe_poses.append(np.asarray(world_T_cam, np.float64))
        size = self.size
        if callable(image):
            ref = _LazyInput(lambda: resize_input(fid, image(), K_33, world_T_cam, size, resample))
        else:
            ref = resize_input(fid, image, K_33, world_T_cam, size, resample)
        srcs = [self._inputs[s] for s in sources if s in self._inputs]  # before the put: the same LRU order
        self._inputs.put(fid, ref)
        if srcs:
            out._job = (ref, srcs)
        return out

    @property
    def busy(self) -> bool:
        """Whether :meth:`submit` would wait: every depth worker has a keyframe (always False with
        one worker, where ``submit`` itself does the work)."""
        return self._pool is not None and len(self._pending) >= self.workers

    @property
    def in_flight(self) -> int:
        """Keyframes submitted to the workers and not fused yet."""
        return len(self._pending)

    def submit(self, out: LiveFrameResult, wait: bool = False) -> list[LiveFrameResult]:
        """Predict and fuse a keyframe from :meth:`decide`; returns the keyframes fused during the call.

        One worker: done before returning (``[out]``). ``workers > 1``: handed to a worker (``out.pending``)
        and the finished keyframes at the head of the queue are fused; ``wait`` also waits until at most
        ``workers`` are in flight (what :meth:`add_frame` does). Raises :class:`ValueError` for a result
        that needs no depth.
        """
        if out._job is None:
            raise ValueError(f"frame {out.frame_id}: not a keyframe waiting for depth (submitted or dropped?)")
        lazy_ref, lazy_srcs = out._job
        out._job = None
        ref = _resolve(lazy_ref)  # an unreadable frame raises here (and is skipped as a source later)
        srcs = self._sources(lazy_srcs)
        if not srcs:
            return []
        if self._pool is None:
            self._fused(out, self.engine.step(ref, srcs))
            return [out]
        out.pending = True
        self._pending.append((out, ref, srcs, self._pool.submit(self.engine.predict, ref, srcs)))
        return self._collect(wait=wait and len(self._pending) > self.workers)

    @staticmethod
    def _sources(lazy: list) -> list[KeyframeInput]:
        """The inputs of a keyframe's sources; one whose image cannot be read is left out (the error was
        reported when that frame's own depth was asked for, or is reported here if it never was)."""
        srcs = []
        for x in lazy:
            try:
                srcs.append(_resolve(x))
            except ScanError as e:
                warnings.warn(f"source frame skipped: {e}", stacklevel=3)
        return srcs

    def drop(self, out: LiveFrameResult) -> None:
        """Give up a keyframe from :meth:`decide` without predicting its depth (a real-time stream that
        fell behind); it stays a possible source of later keyframes."""
        if out._job is None:
            raise ValueError(f"frame {out.frame_id}: not a keyframe waiting for depth (submitted or dropped?)")
        out._job, out.dropped = None, True
        self.n_dropped += 1

    def wait(self, timeout: float | None = None) -> list[LiveFrameResult]:
        """Wait up to ``timeout`` seconds for the oldest keyframe in flight, then fuse the finished ones
        at the head of the queue (keyframe order); returns them. No wait when none is in flight."""
        if self._pending:
            futures.wait([self._pending[0][3]], timeout=timeout)
        return self._collect()

    def warm_up(
        self,
        image: np.ndarray | Callable[[], np.ndarray],
        K_33: np.ndarray,
        world_T_cam: np.ndarray,
        resample: str = DEFAULT_RESAMPLE,
    ) -> float:
        """One throw-away prediction per depth worker (arguments as :meth:`add_frame`); returns seconds.

        A network's first calls pay one-time costs (memory pools, kernel choice) that an app pays while
        it starts, before its camera runs; a real-time replay does this before its clock starts so its
        lag is the stream's. Nothing is cached, fused or timed in :meth:`latency`."""
        t0 = time.perf_counter()
        img = image() if callable(image) else image
        ref = resize_input("warm-up", img, K_33, world_T_cam, self.size, resample)
        n = max(1, int(self.model.config.num_sources))
        poses = np.repeat(ref.world_T_cam[None], n, 0)
        poses[:, 0, 3] += 0.05 * np.arange(1, n + 1)  # a baseline, so the cost volume is not degenerate
        prec = self.config.precision

        def predict() -> None:
            with torch.inference_mode():
                srcs = [ref.image] * n
                self.model.predict(
                    ref.image, ref.K, ref.world_T_cam, srcs, np.stack([ref.K] * n), poses, precision=prec
                )

        if self._pool is None:
            predict()
        else:
            for f in [self._pool.submit(predict) for _ in range(self.workers)]:
                f.result()
        return time.perf_counter() - t0

    def _fused(self, out: LiveFrameResult, kf) -> None:
        """Record a fused keyframe in its result; re-extract the mesh on schedule."""
        self.n_predicted += 1
        out.depth, out.K, out.source_ids, out.confidence = kf.depth, kf.K, kf.source_ids, kf.confidence
        out.depth_ms, out.fusion_ms, out.pending = kf.depth_ms, kf.fusion_ms, False
        if self.mesh_every > 0 and self.n_predicted % self.mesh_every == 0:
            self.mesh = self.engine.extract_mesh()
            out.mesh_ms, out.mesh_updated = self.mesh_ms[-1], True

    def _collect(self, wait: bool = False, drain: bool = False) -> list[LiveFrameResult]:
        """Fuse finished predictions in keyframe order: the done ones at the head of the queue; with
        ``wait`` until at most ``workers`` are in flight, with ``drain`` all of them."""
        done = []
        while self._pending:
            out, ref, srcs, fut = self._pending[0]
            if not (fut.done() or drain or (wait and len(self._pending) > self.workers)):
                break
            self._pending.popleft()
            depth, K, depth_ms, conf = fut.result()
            kf = self.engine.fuse(ref.frame_id, depth, K, ref.world_T_cam, ref.image, confidence=conf)
            kf.source_ids, kf.depth_ms = tuple(s.frame_id for s in srcs), depth_ms
            self.engine.notify(kf, ref.image)
            self._fused(out, kf)
            done.append(out)
        return done

    def latency(self) -> dict[str, Any]:
        """p50 / p95 / mean (ms) of depth, fusion and mesh updates, plus counts; after a real-time replay
        also ``"realtime"`` (keyframe lag in seconds, dropped keyframes and their ids)."""
        out = {
            "frames": self.n_frames,
            "keyframes": self.n_keyframes,
            "predicted": self.n_predicted,
            "dropped": self.n_dropped,
            "feature_cache": self.cache is not None,
            **self.engine.latency.summary(["depth", "fusion", "mesh_update", "keyframe_decision"]),
        }
        if self.realtime is not None:
            out["realtime"] = self.realtime
        return out

    def finish(self, out_dir: str | os.PathLike | None = None) -> trimesh.Trimesh:
        """Final mesh; with ``out_dir`` also writes ``mesh.ply``, the ``exports`` (``mesh.glb``) and
        ``latency.json``. Fuses the keyframes still being predicted first; closes the Rerun recording
        and the workers."""
        try:
            self._collect(drain=True)
            self.mesh = self.engine.extract_mesh()
        finally:
            if self._pool is not None:
                self._pool.shutdown(wait=True, cancel_futures=True)
            if self.rerun is not None:
                self.rerun.close()
        if out_dir is not None:
            out = Path(out_dir)
            out.mkdir(parents=True, exist_ok=True)
            save_mesh_ply(self.mesh, out / "mesh.ply")
            for fmt in self.config.exports:
                save_mesh(self.mesh, out / f"mesh.{fmt}", up=scan_up(np.asarray(self.keyframe_poses)))
            atomic_write_json(out / "latency.json", self.latency())
        return self.mesh
