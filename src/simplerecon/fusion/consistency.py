"""Multi-view depth consistency: reproject a view's pixels into its neighbours and compare depths.

One concept used twice: the depth filter before TSDF integration (:class:`ConsistencyFilter`,
settings ``FusionConfig.consistency_*``) and point-cloud fusion
(:func:`simplerecon.fusion.pointcloud.fuse_point_cloud`). Both call :func:`depth_agreement`: a world
point projected into view j (pinhole, pixel centres at +0.5, nearest pixel) agrees with view j when
view j has a valid depth ``d_j`` there and ``|z - d_j| < abs_tol + rel_tol * d_j`` (``z``: the point's
depth in view j).

The filter keeps a pixel of a keyframe when it agrees with at least ``min(min_views, checked)`` of the
keyframe's neighbours, ``checked`` being the neighbours in whose image the pixel lands on a valid
depth: a pixel no neighbour can check (outside their images, or on their holes) is kept, a pixel that
neighbours see elsewhere (a floater in free space, a wrong plane in front of or behind the surface)
is dropped. Neighbours are the ``consistency_views`` nearest keyframes by DVMVS pose distance
(:func:`nearest_views`): offline before and after the keyframe (:class:`NeighbourSchedule` holds
fusion back until they have depth, in plan order), live earlier ones only.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from simplerecon.core.geometry import invert_pose, pairwise_pose_measures, pixel_grid
from simplerecon.fusion.config import FusionConfig

__all__ = [
    "DepthView",
    "ConsistencyFilter",
    "NeighbourSchedule",
    "depth_agreement",
    "drop_pixels",
    "nearest_views",
    "neighbour_lists",
    "project_into_view",
]


@dataclass
class DepthView:
    """A posed depth map: float32 [H, W] metres (NaN / <= 0 invalid), K [3, 3] at its resolution,
    ``world_T_cam`` [4, 4]."""

    depth: np.ndarray
    K: np.ndarray
    world_T_cam: np.ndarray


def project_into_view(
    points_n3: torch.Tensor, cam_T_world_44: torch.Tensor, K_33: torch.Tensor, hw: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """World points [n, 3] into a camera: depth z [n], flat nearest-pixel index v * W + u [n] (int64,
    0 where outside) and whether the point lands in the image in front of the camera [n] (bool)."""
    H, W = hw
    cam = points_n3 @ cam_T_world_44[:3, :3].T + cam_T_world_44[:3, 3]
    z = cam[:, 2]
    uv = cam @ K_33.T
    u = torch.floor(uv[:, 0] / z)
    v = torch.floor(uv[:, 1] / z)
    inside = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    idx = torch.where(inside, v * W + u, torch.zeros_like(u)).to(torch.int64)
    return z, idx, inside


def depth_agreement(
    points_n3: torch.Tensor,
    depth_flat: torch.Tensor,
    cam_T_world_44: torch.Tensor,
    K_33: torch.Tensor,
    hw: tuple[int, int],
    abs_tol: float = 0.0,
    rel_tol: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Whether world points [n, 3] agree with one view's depth (flat [H*W], 0 = invalid).

    Returns ``(agree, checked, idx)``: ``checked`` [n] the point lands on a valid depth ``d`` of the
    view, ``agree`` [n] also ``|z - d| < abs_tol + rel_tol * d``, ``idx`` [n] the pixel (flat index).
    """
    z, idx, inside = project_into_view(points_n3, cam_T_world_44, K_33, hw)
    d = depth_flat[idx]
    checked = inside & (d > 0)
    agree = checked & ((z - d).abs() < abs_tol + rel_tol * d)
    return agree, checked, idx


def nearest_views(ref_world_T_cam: np.ndarray, world_T_cams: Sequence[np.ndarray] | np.ndarray, k: int) -> list[int]:
    """Indices of the ``k`` poses of ``world_T_cams`` nearest to ``ref_world_T_cam`` by DVMVS pose
    distance, nearest first (ties: lower index first)."""
    if k <= 0 or len(world_T_cams) == 0:
        return []
    dist = pairwise_pose_measures(np.asarray(ref_world_T_cam)[None], np.asarray(world_T_cams))[0][0]
    return [int(i) for i in np.argsort(dist, kind="stable")[:k]]


def neighbour_lists(world_T_cams, k: int, past_only: bool = False) -> list[list[int]]:
    """Per pose of ``world_T_cams`` [N, 4, 4]: the indices of its ``k`` nearest other poses by DVMVS
    pose distance, nearest first (ties: lower index first); with ``past_only`` only lower indices."""
    T = np.asarray(world_T_cams, np.float64).reshape(-1, 4, 4)
    n = len(T)
    if n == 0 or k <= 0:
        return [[] for _ in range(n)]
    dist = pairwise_pose_measures(T, T)[0]
    np.fill_diagonal(dist, np.inf)
    if past_only:
        dist[np.triu_indices(n)] = np.inf
    order = np.argsort(dist, axis=1, kind="stable")[:, :k]
    return [[int(j) for j in order[i] if np.isfinite(dist[i, j])] for i in range(n)]


def drop_pixels(depth_hw: np.ndarray, keep_hw: np.ndarray) -> tuple[np.ndarray, float]:
    """``depth_hw`` (float32 [H, W] metres, NaN / <= 0 invalid) with the pixels outside ``keep_hw`` (bool
    [H, W]) NaN, and the fraction of its valid pixels kept (1.0 when none is valid): the last step of
    every filter before fusion."""
    d = np.asarray(depth_hw, np.float32)
    keep = np.asarray(keep_hw, bool)
    n_valid = int((np.isfinite(d) & (d > 0)).sum())
    return np.where(keep, d, np.float32(np.nan)).astype(np.float32), (int(keep.sum()) / n_valid if n_valid else 1.0)


def _flat_depth(depth_hw, device) -> torch.Tensor:
    """float32 [H*W] with 0 for invalid (NaN, inf, <= 0)."""
    d = torch.as_tensor(np.asarray(depth_hw, np.float32), device=device).reshape(-1)
    return torch.where(torch.isfinite(d) & (d > 0), d, torch.zeros_like(d))


class ConsistencyFilter:
    """Drop depth pixels that the neighbouring views do not confirm (see the module docstring).

    Args:
        views: neighbours compared per keyframe (0: off, :meth:`apply` returns the depth unchanged).
        tol: relative depth tolerance.
        min_views: agreeing neighbours a pixel needs (fewer when fewer neighbours can check it).
        device: torch device of the computation.
    """

    def __init__(
        self,
        views: int = FusionConfig.consistency_views,
        tol: float = FusionConfig.consistency_tol,
        min_views: int = FusionConfig.consistency_min_views,
        device: str = "cpu",
    ) -> None:
        FusionConfig(consistency_views=views, consistency_tol=tol, consistency_min_views=min_views).validate()
        self.views, self.tol, self.min_views = int(views), float(tol), int(min_views)
        self.device = torch.device(device)

    @classmethod
    def from_config(cls, config: FusionConfig, device: str = "cpu") -> ConsistencyFilter:
        """The filter of ``config``'s ``consistency_*`` settings."""
        return cls(config.consistency_views, config.consistency_tol, config.consistency_min_views, device)

    @property
    def enabled(self) -> bool:
        return self.views > 0

    @torch.no_grad()
    def counts(self, view: DepthView, neighbours: Sequence[DepthView]) -> tuple[np.ndarray, np.ndarray]:
        """Per pixel of ``view`` [H, W] (int32): how many of ``neighbours`` agree, how many check it."""
        dev = self.device
        depth = _flat_depth(view.depth, dev)
        H, W = np.asarray(view.depth).shape
        agree = torch.zeros(H * W, dtype=torch.int32, device=dev)
        checked = torch.zeros_like(agree)
        valid = torch.nonzero(depth > 0).squeeze(1)
        if valid.numel() and neighbours:
            K = torch.as_tensor(np.asarray(view.K, np.float64)[:3, :3], dtype=torch.float32, device=dev)
            T = torch.as_tensor(np.asarray(view.world_T_cam, np.float64), dtype=torch.float32, device=dev)
            rays = torch.linalg.solve(K, pixel_grid(H, W, dev)[0][:, valid])  # [3, n]
            points = (rays * depth[valid]).T @ T[:3, :3].T + T[:3, 3]  # world [n, 3]
            for nb in neighbours:
                hw = np.asarray(nb.depth).shape
                Kj = torch.as_tensor(np.asarray(nb.K, np.float64)[:3, :3], dtype=torch.float32, device=dev)
                cTw = torch.as_tensor(invert_pose(np.asarray(nb.world_T_cam, np.float64)), device=dev)
                ok, chk, _ = depth_agreement(
                    points, _flat_depth(nb.depth, dev), cTw.to(torch.float32), Kj, hw, rel_tol=self.tol
                )
                agree[valid] += ok.to(torch.int32)
                checked[valid] += chk.to(torch.int32)
        return agree.reshape(H, W).cpu().numpy(), checked.reshape(H, W).cpu().numpy()

    def keep_mask(self, view: DepthView, neighbours: Sequence[DepthView]) -> np.ndarray:
        """bool [H, W]: valid pixels that pass (agree with ``min(min_views, checked)`` neighbours)."""
        agree, checked = self.counts(view, neighbours)
        d = np.asarray(view.depth, np.float32)
        return np.isfinite(d) & (d > 0) & (agree >= np.minimum(checked, self.min_views))

    def apply(self, view: DepthView, neighbours: Sequence[DepthView]) -> tuple[np.ndarray, float]:
        """``view``'s depth with the failing pixels NaN, and the fraction of valid pixels kept.

        Off (``views == 0``) or without neighbours: the depth itself, unchanged (fraction 1.0).
        """
        if not self.enabled or not neighbours:
            return view.depth, 1.0
        return drop_pixels(view.depth, self.keep_mask(view, neighbours))


class NeighbourSchedule:
    """Offline order of consistency-filtered fusion over keyframes known in advance.

    Every keyframe's neighbours are its ``k`` nearest keyframes by pose (before and after it, or
    before it only with ``past_only``). Keyframes are added in plan order with their depth
    (:meth:`add`, None for a keyframe without depth); each is released, in plan order, once it and its
    neighbours have been added, and a depth is dropped as soon as no unreleased keyframe needs it.

    Args:
        frame_ids: the keyframes in plan order.
        world_T_cams: their poses [N, 4, 4].
        k: neighbours per keyframe.
    """

    def __init__(self, frame_ids: Sequence[Hashable], world_T_cams, k: int, past_only: bool = False) -> None:
        T = np.asarray(world_T_cams, np.float64).reshape(-1, 4, 4)
        n = len(frame_ids)
        if len(T) != n:
            raise ValueError(f"{n} keyframes but {len(T)} poses")
        self.frame_ids = list(frame_ids)
        self.neighbours = neighbour_lists(T, k, past_only)
        self._users = np.ones(n, np.int64)  # unreleased keyframes needing each depth (itself included)
        for nb in self.neighbours:
            self._users[nb] += 1
        self._views: dict[int, DepthView | None] = {}
        self._payload: dict[int, Any] = {}
        self._added = 0  # keyframes added so far (plan positions < this are resolved)
        self._released = 0

    @property
    def held(self) -> int:
        """Depth maps held in memory now."""
        return sum(v is not None for v in self._views.values())

    def add(self, frame_id: Hashable, view: DepthView | None, payload: Any = None) -> list[tuple]:
        """Add the next keyframe of the plan; returns the keyframes now released, in plan order, as
        ``(frame_id, view, neighbour views, payload)`` (keyframes without depth are not released)."""
        i = self._added
        if i >= len(self.frame_ids) or self.frame_ids[i] != frame_id:
            expected = self.frame_ids[i] if i < len(self.frame_ids) else "none (the plan is complete)"
            raise ValueError(f"keyframe {frame_id!r} added out of plan order; expected {expected!r}")
        self._views[i] = view
        self._payload[i] = payload
        self._added += 1
        return self._release(final=False)

    def flush(self) -> list[tuple]:
        """Release every keyframe still held (at the end of the plan; missing neighbours are left out)."""
        return self._release(final=True)

    def _release(self, final: bool) -> list[tuple]:
        out = []
        while self._released < self._added:
            i = self._released
            nb = self.neighbours[i]
            if not final and any(j >= self._added for j in nb):
                break
            view = self._views[i]
            if view is not None:
                views = [self._views[j] for j in nb if self._views.get(j) is not None]
                out.append((self.frame_ids[i], view, views, self._payload[i]))
            self._payload.pop(i, None)
            for j in (i, *nb):
                self._users[j] -= 1
                if self._users[j] == 0 and j in self._views:
                    self._views[j] = None  # resolved, no longer needed
            self._released += 1
        return out
