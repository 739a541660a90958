"""Live mode: frames arrive one at a time (phone, robot); depth and mesh follow incrementally.

>>> live = LiveReconstructor(model, mesh_every=10)
>>> for image, K, world_T_cam in stream:           # uint8 [H, W, 3], K [3, 3] at that size, 4x4
...     r = live.add_frame(image, K, world_T_cam)    # r.is_keyframe, r.depth, r.depth_ms, ...
>>> mesh = live.finish()                             # trimesh.Trimesh; live.latency() has p50 / p95

Per frame: the streaming DVMVS keyframe decision (:class:`~simplerecon.data.keyframes.KeyframeSelector`);
for a keyframe with sources, depth from ``model.predict`` with a
:class:`~simplerecon.model.MatchingFeatureCache`, so each frame's matching features are computed
once and reused whenever it serves as a source later; the depth map is fused into a
:class:`~simplerecon.fusion.fuser.TSDFFuser` at once, and the mesh is re-extracted every
``mesh_every`` keyframes (incrementally: only changed chunks are re-meshed). Poses are
``world_T_cam`` (camera-to-world, metres); a pose that is None or not finite counts as lost
tracking.
"""

from __future__ import annotations

import os
import time
from collections import OrderedDict
from collections.abc import Hashable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["LiveFrameResult", "LiveReconstructor"]


@dataclass
class LiveFrameResult:
    """Outcome of :meth:`LiveReconstructor.add_frame` (times in milliseconds)."""

    frame_id: Hashable
    is_keyframe: bool
    depth: np.ndarray | None = None  # float32 [h, w] metres (NaN invalid) when predicted
    K: np.ndarray | None = None  # [3, 3] intrinsics of ``depth``
    source_ids: tuple = ()
    depth_ms: float | None = None
    fusion_ms: float | None = None
    mesh_updated: bool = False
    mesh_ms: float | None = None


class LiveReconstructor:
    """Incremental depth + TSDF fusion over a stream of posed frames.

    Args:
        model: :class:`~simplerecon.model.DepthModel`.
        voxel_size: TSDF voxel size (metres).
        max_depth: fusion max depth (metres).
        fuser: "torch" or "open3d".
        device: fuser device ("cpu", "cuda").
        mesh_every: re-extract the mesh every N keyframes (0: only in :meth:`finish`).
        use_feature_cache: reuse matching features of earlier frames (off only to measure it).
        color: fuse colour.
    """

    def __init__(
        self,
        model,
        voxel_size: float = 0.04,
        max_depth: float = 3.0,
        fuser: str = "torch",
        device: str = "cpu",
        mesh_every: int = 10,
        use_feature_cache: bool = True,
        color: bool = False,
    ):
        from simplerecon.data.keyframes import BUFFER_SIZE, KeyframeSelector
        from simplerecon.fusion import TSDFFuser
        from simplerecon.model import MatchingFeatureCache

        self.model = model
        self.size = tuple(model.image_size)
        self.selector = KeyframeSelector(num_sources=model.config.num_sources)
        self.fuser = TSDFFuser(voxel_size=voxel_size, max_depth=max_depth, backend=fuser, device=device)
        self.cache = MatchingFeatureCache(capacity=BUFFER_SIZE + 4) if use_feature_cache else None
        self.mesh_every = int(mesh_every)
        self.color = color
        # Keyframe images at the model size, for frames that can still be sources.
        self._images: OrderedDict[Hashable, tuple[np.ndarray, np.ndarray, np.ndarray]] = OrderedDict()
        self._capacity = BUFFER_SIZE + 4
        self.mesh = None
        self.n_frames = 0
        self.n_keyframes = 0
        self.n_predicted = 0
        self.depth_ms: list[float] = []
        self.fusion_ms: list[float] = []
        self.mesh_ms: list[float] = []
        self.keyframe_decision_ms: list[float] = []

    def _resize(self, image: np.ndarray, K_33: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from PIL import Image

        from simplerecon.core.geometry import scale_intrinsics

        h, w = image.shape[:2]
        if (w, h) == self.size:
            return np.array(image, dtype=np.uint8), np.asarray(K_33, np.float64)
        img = np.array(Image.fromarray(np.ascontiguousarray(image)).resize(self.size, Image.Resampling.BILINEAR))
        return img, scale_intrinsics(np.asarray(K_33, np.float64), (w, h), self.size)

    def add_frame(
        self,
        image: np.ndarray,
        K_33: np.ndarray,
        world_T_cam: np.ndarray | None,
        frame_id: Hashable | None = None,
        gap: int = 1,
    ) -> LiveFrameResult:
        """Offer the next frame: uint8 RGB [H, W, 3], K [3, 3] (pixels, at that size), 4×4 camera-to-world.

        ``gap`` = capture frames since the previous call (> 1 when frames were skipped).
        """
        import torch

        fid = self.n_frames if frame_id is None else frame_id
        self.n_frames += 1
        t0 = time.perf_counter()
        is_kf, sources = self.selector.push(fid, world_T_cam, gap=gap)
        self.keyframe_decision_ms.append(1000 * (time.perf_counter() - t0))
        out = LiveFrameResult(fid, bool(is_kf))
        if not is_kf:
            return out
        self.n_keyframes += 1
        img, K = self._resize(image, K_33)
        T = np.asarray(world_T_cam, np.float64)
        srcs = [s for s in sources if s in self._images]
        self._images[fid] = (img, K, T)
        while len(self._images) > self._capacity:
            self._images.popitem(last=False)
        if not srcs:
            return out
        t0 = time.perf_counter()
        with torch.inference_mode():
            pred = self.model.predict(
                img,
                K,
                T,
                [self._images[s][0] for s in srcs],
                np.stack([self._images[s][1] for s in srcs]),
                np.stack([self._images[s][2] for s in srcs]),
                feature_cache=self.cache,
                frame_ids=[fid, *srcs] if self.cache is not None else None,
            )
        depth = pred.depth.float().cpu().numpy()
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan).astype(np.float32)
        Kd = pred.K.cpu().numpy().astype(np.float64)
        out.depth_ms = 1000 * (time.perf_counter() - t0)
        self.depth_ms.append(out.depth_ms)
        self.n_predicted += 1
        col = None
        if self.color:
            from PIL import Image

            h, w = depth.shape
            col = np.asarray(Image.fromarray(img).resize((w, h), Image.Resampling.BILINEAR))
        t0 = time.perf_counter()
        self.fuser.integrate(depth, Kd, T, col)
        out.fusion_ms = 1000 * (time.perf_counter() - t0)
        self.fusion_ms.append(out.fusion_ms)
        out.depth, out.K, out.source_ids = depth, Kd, tuple(srcs)
        if self.mesh_every > 0 and self.n_predicted % self.mesh_every == 0:
            t0 = time.perf_counter()
            self.mesh = self.fuser.extract_mesh()
            out.mesh_ms = 1000 * (time.perf_counter() - t0)
            self.mesh_ms.append(out.mesh_ms)
            out.mesh_updated = True
        return out

    def latency(self) -> dict[str, Any]:
        """p50 / p95 / mean (ms) of depth, fusion and mesh updates, plus counts."""

        def stats(a: list[float]) -> dict[str, Any]:
            if not a:
                return {"n": 0, "p50_ms": None, "p95_ms": None, "mean_ms": None}
            x = np.asarray(a)
            return {
                "n": int(x.size),
                "p50_ms": float(np.percentile(x, 50)),
                "p95_ms": float(np.percentile(x, 95)),
                "mean_ms": float(x.mean()),
            }

        return {
            "frames": self.n_frames,
            "keyframes": self.n_keyframes,
            "predicted": self.n_predicted,
            "feature_cache": self.cache is not None,
            "depth": stats(self.depth_ms),
            "fusion": stats(self.fusion_ms),
            "mesh_update": stats(self.mesh_ms),
            "keyframe_decision": stats(self.keyframe_decision_ms),
        }

    def finish(self, out_dir: str | os.PathLike | None = None):
        """Final mesh (``trimesh.Trimesh``); with ``out_dir`` also writes ``mesh.ply`` and ``latency.json``."""
        self.mesh = self.fuser.extract_mesh()
        if out_dir is not None:
            from simplerecon.fusion.meshing import save_mesh_ply
            from simplerecon.pipeline.reconstruct import atomic_write_json

            out = Path(out_dir)
            out.mkdir(parents=True, exist_ok=True)
            save_mesh_ply(self.mesh, out / "mesh.ply")
            atomic_write_json(out / "latency.json", self.latency())
        return self.mesh
