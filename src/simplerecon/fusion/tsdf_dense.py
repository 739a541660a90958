"""Dense-grid TSDF reference (like the official ``tools/tsdf.py``, in float32): needs scene bounds.

Used as the baseline in ``benchmarks/fusion_speed.py`` and as an oracle in the tests: the sparse
torch backend must give the same values inside its allocated blocks.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from simplerecon.core.errors import UserError
from simplerecon.fusion.config import FusionConfig
from simplerecon.fusion.meshing import marching_cubes_volume

__all__ = ["DenseTSDFVolume"]


class DenseTSDFVolume:
    """Dense TSDF over an axis-aligned box; sample (i, j, k) at ``origin + (i, j, k) * voxel_size``.

    Args:
        bounds_min, bounds_max: box corners (metres, world); dims are rounded up to multiples of 8.
        voxel_size, trunc_voxels, max_depth, device: as ``TorchTSDFVolume``.
    """

    def __init__(
        self,
        bounds_min: Sequence[float] | np.ndarray,
        bounds_max: Sequence[float] | np.ndarray,
        voxel_size: float = FusionConfig.voxel_size,
        trunc_voxels: float = FusionConfig.trunc_voxels,
        max_depth: float = FusionConfig.max_depth,
        device: str | torch.device = "cpu",
    ) -> None:
        self.voxel_size = float(voxel_size)
        self.trunc = float(trunc_voxels) * self.voxel_size
        self.max_depth = float(max_depth)
        self.device = torch.device(device)
        lo = np.floor(np.asarray(bounds_min, np.float64) / voxel_size)
        hi = np.ceil(np.asarray(bounds_max, np.float64) / voxel_size)
        dims = [int(math.ceil((h - l + 1) / 8.0) * 8) for l, h in zip(lo, hi)]
        self.origin_index = lo.astype(np.int64)
        self.origin = lo * voxel_size
        self.dims = tuple(dims)
        n = dims[0] * dims[1] * dims[2]
        self.tsdf = torch.full((n,), -1.0, dtype=torch.float32, device=self.device)
        self.weight = torch.zeros((n,), dtype=torch.float32, device=self.device)
        ix, iy, iz = torch.meshgrid(*[torch.arange(d, device=self.device) for d in dims], indexing="ij")
        idx = torch.stack([ix, iy, iz], -1).reshape(-1, 3).to(torch.float64)
        self.points = (idx * self.voxel_size + torch.as_tensor(self.origin, device=self.device)).to(torch.float32)

    def memory_bytes(self) -> int:
        """Bytes held by the voxel values and voxel centres."""
        return (self.tsdf.numel() + self.weight.numel() + self.points.numel()) * 4

    @torch.no_grad()
    def integrate(
        self,
        depth_hw: np.ndarray | torch.Tensor,
        K_33: np.ndarray,
        cam_T_world_44: np.ndarray,
        color_hw3: np.ndarray | torch.Tensor | None = None,
    ) -> None:
        """Fuse one depth map (float32 [H, W] metres, <= 0 / NaN ignored) with the official rule.

        ``K_33``: intrinsics at the depth resolution (pixels, centres at +0.5); ``cam_T_world_44``:
        world-to-camera pose (metres). ``color_hw3`` is accepted for interface parity and ignored.
        """
        depth = torch.as_tensor(depth_hw, dtype=torch.float32, device=self.device)
        H, W = depth.shape
        depth = torch.nan_to_num(depth, nan=0.0).clamp(min=0.0)
        depth = torch.where(depth < self.max_depth, depth, torch.zeros_like(depth)).reshape(-1)
        P = torch.as_tensor(
            np.asarray(K_33, np.float64) @ np.asarray(cam_T_world_44, np.float64)[:3], device=self.device
        )
        P = P.to(torch.float32)
        cam = self.points @ P[:, :3].T + P[:, 3]
        z = cam[:, 2]
        ui = torch.floor(cam[:, 0] / z)
        vi = torch.floor(cam[:, 1] / z)
        inb = (z > 0) & (z < self.max_depth) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
        pix = torch.where(inb, vi * W + ui, torch.zeros_like(ui)).to(torch.int64)
        d = depth[pix]
        sdf = d - z
        conf = (1.0 - (d - 0.5) / (self.max_depth - 0.5)).clamp(0.0, 1.0) ** 2
        upd = inb & (d > 0) & (sdf > -self.trunc) & (conf > 0)
        t_new = (sdf / self.trunc).clamp(-1.0, 1.0)
        w_old, t_old = self.weight, self.tsdf
        w_new = torch.where(upd, conf * torch.where(conf < w_old, 0.02, 0.05), torch.zeros_like(conf))
        w_sum = w_old + w_new
        safe = torch.where(upd, w_sum, torch.ones_like(w_sum))
        self.tsdf = torch.where(upd, (t_old * w_old + t_new * w_new) / safe, t_old)
        self.weight = torch.where(upd, w_sum.clamp(max=1.0), w_old)

    def values_at(self, voxel_index_n3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """tsdf, weight [N] at integer world voxel indices [N, 3] (must lie inside the grid)."""
        rel = np.asarray(voxel_index_n3, np.int64) - self.origin_index
        X, Y, Z = self.dims
        if (rel < 0).any() or (rel >= np.array(self.dims)).any():
            raise UserError("voxel index outside the dense grid")
        flat = torch.as_tensor((rel[:, 0] * Y + rel[:, 1]) * Z + rel[:, 2], device=self.device)
        return self.tsdf[flat].cpu().numpy(), self.weight[flat].cpu().numpy()

    def extract(self, single_walled: bool = True) -> tuple:
        """Marching-cubes mesh parts (vertices, faces, normals, colours=None); see ``marching_cubes_volume``."""
        t = self.tsdf.reshape(self.dims).cpu().numpy()
        w = self.weight.reshape(self.dims).cpu().numpy()
        return marching_cubes_volume(t, w, self.voxel_size, self.origin, single_walled)
