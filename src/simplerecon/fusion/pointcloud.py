"""Point-cloud fusion by multi-view depth consistency (as 3DVNet / SimpleRecon ``pc_fusion.py``).

Every valid depth pixel of every frame is backprojected; it is kept when at least
``n_consistent`` *other* views agree with it: projected into view j, its depth differs from view
j's depth at that pixel (nearest) by less than ``z_thresh`` (4 cm). A kept point is the average of
itself and the agreeing views' backprojected points; the cloud is then voxel-downsampled (mean per
``voxel_size`` = 2 cm voxel).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from simplerecon.core.errors import UserError
from simplerecon.core.geometry import invert_pose, pixel_grid
from simplerecon.fusion.config import FusionConfig
from simplerecon.fusion.consistency import depth_agreement, neighbour_lists
from simplerecon.fusion.meshing import write_ply

__all__ = ["fuse_point_cloud", "voxel_downsample", "save_point_cloud_ply"]


def _as_stack(xs, name: str, shape_tail: tuple[int, ...] | None = None) -> np.ndarray:
    try:
        arr = np.stack([x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x) for x in xs])
    except ValueError as e:
        raise UserError(f"{name}: all entries must have the same shape ({e})") from None
    if shape_tail is not None and arr.shape[1:] != shape_tail:
        raise UserError(f"{name}: expected entries of shape {shape_tail}, got {arr.shape[1:]}")
    return arr


def voxel_downsample(
    points_n3: torch.Tensor, voxel_size: float, colors_n3: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Mean of the points (and colours) in each ``voxel_size`` (metres) cubic voxel."""
    if points_n3.shape[0] == 0:
        return points_n3, colors_n3
    q = torch.floor(points_n3 / voxel_size).to(torch.int64)
    _, inv, counts = torch.unique(q, dim=0, return_inverse=True, return_counts=True)
    n = counts.shape[0]
    out = torch.zeros((n, 3), dtype=points_n3.dtype, device=points_n3.device).index_add_(0, inv, points_n3)
    out /= counts[:, None].to(points_n3.dtype)
    col = None
    if colors_n3 is not None:
        col = torch.zeros((n, 3), dtype=torch.float32, device=points_n3.device)
        col.index_add_(0, inv, colors_n3.to(torch.float32))
        col /= counts[:, None].to(torch.float32)
    return out, col


@torch.no_grad()
def fuse_point_cloud(
    depths: Sequence,
    Ks: Sequence,
    world_T_cams: Sequence,
    colors: Sequence | None = None,
    max_depth: float = FusionConfig.max_depth,
    z_thresh: float = 0.04,
    n_consistent: int = 3,
    voxel_size: float = 0.02,
    n_neighbours: int | None = 16,
    device: str = "cpu",
) -> tuple[np.ndarray, np.ndarray | None]:
    """Fuse posed depth maps into one consistent point cloud.

    Args:
        depths: N depth maps [H, W] (metres; NaN / 0 invalid; > ``max_depth`` dropped).
        Ks: N intrinsics [3, 3] at the depth resolution (pixel centres at +0.5).
        world_T_cams: N camera-to-world poses [4, 4].
        colors: optional N uint8 RGB images [H, W, 3] registered to the depth maps.
        z_thresh: depth agreement threshold (metres).
        n_consistent: minimum number of other views that must agree.
        voxel_size: downsampling voxel (metres); 0 disables downsampling.
        n_neighbours: compare each frame with its this many nearest frames by DVMVS pose distance
            (None: all other frames).

    Returns:
        points float32 [M, 3] (world, metres) and colours uint8 [M, 3] or None.
    """
    D, K, T, C = _check_point_cloud_inputs(depths, Ks, world_T_cams, colors)
    N, H, W = D.shape
    dev = torch.device(device)
    depth = torch.as_tensor(np.nan_to_num(D, nan=0.0), device=dev)
    depth = torch.where((depth > 0) & (depth < max_depth), depth, torch.zeros_like(depth)).reshape(N, -1)
    Kt = torch.as_tensor(K, device=dev, dtype=torch.float32)
    pix = pixel_grid(H, W, dev)[0]  # [3, HW]
    rays = torch.linalg.solve(Kt, pix.expand(N, 3, H * W))  # [N, 3, HW] camera rays
    Tt = torch.as_tensor(T, device=dev, dtype=torch.float32)
    cTw = torch.as_tensor(invert_pose(T), device=dev, dtype=torch.float32)
    # world points of every pixel of every frame [N, HW, 3]
    world = (rays * depth[:, None]).transpose(1, 2) @ Tt[:, :3, :3].transpose(1, 2) + Tt[:, None, :3, 3]
    neigh = _neighbours(T, n_neighbours)
    out_pts, out_col = [], []
    colt = torch.as_tensor(C, device=dev).reshape(N, -1, 3) if C is not None else None
    for i in range(N):
        valid = torch.nonzero(depth[i] > 0).squeeze(1)
        if valid.numel() == 0:
            continue
        acc, count = _agreeing_views(world[i, valid], neigh[i], world, depth, Kt, cTw, (H, W), z_thresh)
        keep = count >= n_consistent
        if not bool(keep.any()):
            continue
        out_pts.append(acc[keep] / (1.0 + count[keep, None].to(torch.float32)))
        if colt is not None:
            out_col.append(colt[i, valid[keep]].to(torch.float32))
    if not out_pts:
        return np.zeros((0, 3), np.float32), (np.zeros((0, 3), np.uint8) if C is not None else None)
    pts = torch.cat(out_pts)
    col = torch.cat(out_col) if out_col else None
    if voxel_size and voxel_size > 0:
        pts, col = voxel_downsample(pts, voxel_size, col)
    pts_np = pts.cpu().numpy().astype(np.float32)
    col_np = None if col is None else np.clip(np.round(col.cpu().numpy()), 0, 255).astype(np.uint8)
    return pts_np, col_np


def _check_point_cloud_inputs(depths, Ks, world_T_cams, colors):
    """Stacked depth [N, H, W] float32, K [N, 3, 3], poses [N, 4, 4] and colours (or None); ValueError if not."""
    if len(depths) == 0:
        raise UserError("fuse_point_cloud needs at least one depth map")
    D = _as_stack(depths, "depths").astype(np.float32)
    if D.ndim != 3:
        raise UserError(f"depths must be [H, W] maps, got stacked shape {D.shape}")
    N, H, W = D.shape
    K = _as_stack(Ks, "Ks").astype(np.float64)
    if K.shape[1:] == (4, 4):
        K = K[:, :3, :3]
    if K.shape != (N, 3, 3):
        raise UserError(f"Ks must be {N} 3x3 matrices, got shape {K.shape}")
    T = _as_stack(world_T_cams, "world_T_cams", (4, 4)).astype(np.float64)
    if len(T) != N:
        raise UserError(f"{N} depth maps but {len(T)} poses")
    if not np.isfinite(T).all() or not np.isfinite(K).all():
        raise UserError("poses and intrinsics must be finite")
    C = None
    if colors is not None:
        C = _as_stack(colors, "colors")
        if C.shape != (N, H, W, 3):
            raise UserError(f"colors must be {N} images [H, W, 3] = [{H}, {W}, 3], got {C.shape}")
    return D, K, T, C


def _neighbours(T: np.ndarray, n_neighbours: int | None) -> list[list[int]]:
    """Per frame, the frames it is compared with: its ``n_neighbours`` nearest by DVMVS pose distance."""
    N = len(T)
    if n_neighbours is None or n_neighbours >= N - 1:
        return [[j for j in range(N) if j != i] for i in range(N)]
    return neighbour_lists(T, n_neighbours)


def _agreeing_views(P, neigh, world, depth, Kt, cTw, hw, z_thresh):
    """For points ``P`` [n, 3] of one frame: the sum of themselves and the agreeing points of the
    other views [n, 3], and how many views agree [n] (depth within ``z_thresh`` metres,
    :func:`~simplerecon.fusion.consistency.depth_agreement`)."""
    acc = P.clone()
    count = torch.zeros(P.shape[0], dtype=torch.int32, device=P.device)
    for j in neigh:
        ok, _, idx = depth_agreement(P, depth[j], cTw[j], Kt[j], hw, abs_tol=z_thresh)
        count += ok.to(torch.int32)
        acc += torch.where(ok[:, None], world[j, idx], torch.zeros_like(P))
    return acc, count


def save_point_cloud_ply(path: str | os.PathLike, points_n3: np.ndarray, colors_n3: np.ndarray | None = None) -> Path:
    """Write a point cloud as binary PLY, atomically."""
    return write_ply(path, points_n3, None, None, colors_n3)
