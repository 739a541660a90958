"""Sparse voxel-block TSDF in PyTorch (CPU or CUDA), with the official SimpleRecon update rule.

Blocks of ``res``³ voxels (default 8³) are allocated only where depth lands (each valid depth
point ± the truncation distance), so memory follows the observed surface and no scene bounds are
needed. Block coordinates map to slots of preallocated, growable tensors through a sorted int64
key table searched with ``torch.searchsorted`` (vectorised, works on any device).

Per frame, every voxel of every touched block is projected into the camera, the depth map is
sampled at the nearest pixel and the official update (``official_architecture.md`` §15) is applied:

* ``sdf = d - z``, ``tsdf = clamp(sdf / trunc, -1, 1)``, truncation = 3 voxels by default;
* updated where ``z > 0``, ``d > 0``, ``sdf > -trunc``, ``z < max_depth`` and confidence > 0, with
  the InfiniTAM-style confidence ``clamp(1 - (d - 0.5) / (max_depth - 0.5), 0, 1)²``;
* ``rate = 2 if conf < w_old else 5``, ``w_new = conf * rate / 100``, running weighted average of
  tsdf (and colour), ``weight = min(w_old + w_new, 1)``. Unobserved voxels keep tsdf -1, weight 0.
"""

from __future__ import annotations

import numpy as np
import torch

from simplerecon.fusion.blocks import MAX_BLOCK_COORD, BlockDump, decode_keys, encode_keys
from simplerecon.geometry import invert_pose, pixel_grid

__all__ = ["TorchTSDFVolume"]


class TorchTSDFVolume:
    """Sparse block TSDF volume stored in PyTorch tensors on ``device``.

    Args:
        voxel_size: voxel edge in metres.
        trunc_voxels: truncation distance in voxels (official: 3).
        max_depth: depth and voxel z beyond this (metres) are not fused.
        block_resolution: voxels per block edge.
        device: torch device ("cpu", "cuda", ...).
        initial_blocks: initial slot capacity (grows by doubling).
    """

    def __init__(
        self,
        voxel_size: float = 0.04,
        trunc_voxels: float = 3.0,
        max_depth: float = 3.0,
        block_resolution: int = 8,
        device: str | torch.device = "cpu",
        initial_blocks: int = 1024,
    ) -> None:
        self.voxel_size = float(voxel_size)
        self.trunc = float(trunc_voxels) * self.voxel_size
        self.trunc_voxels = float(trunc_voxels)
        self.max_depth = float(max_depth)
        self.res = int(block_resolution)
        self.device = torch.device(device)
        self.block_size = self.res * self.voxel_size
        r = self.res
        n = r**3
        cap = max(int(initial_blocks), 1)
        dev = self.device
        self.n_blocks = 0
        self.keys = torch.empty(0, dtype=torch.int64, device=dev)  # sorted
        self.key_slots = torch.empty(0, dtype=torch.int64, device=dev)
        self.slot_coords = torch.zeros((cap, 3), dtype=torch.int64, device=dev)
        self.tsdf = torch.full((cap, n), -1.0, dtype=torch.float32, device=dev)
        self.weight = torch.zeros((cap, n), dtype=torch.float32, device=dev)
        self.color: torch.Tensor | None = None  # [cap, n, 3], 0..255
        self.dirty = torch.zeros(cap, dtype=torch.bool, device=dev)
        ar = torch.arange(r, device=dev)
        gx, gy, gz = torch.meshgrid(ar, ar, ar, indexing="ij")  # flat index = x*r*r + y*r + z
        self.local_offsets = torch.stack([gx, gy, gz], -1).reshape(n, 3).to(torch.float32)

    # ------------------------------------------------------------------ storage
    @property
    def capacity(self) -> int:
        return self.tsdf.shape[0]

    def memory_bytes(self) -> int:
        """Bytes held by the voxel storage (allocated capacity, not just used blocks)."""
        total = self.tsdf.numel() * 4 + self.weight.numel() * 4 + self.slot_coords.numel() * 8
        if self.color is not None:
            total += self.color.numel() * 4
        return total + self.keys.numel() * 16

    def _grow(self, needed: int) -> None:
        cap = self.capacity
        if needed <= cap:
            return
        new = max(needed, 2 * cap)
        n = self.res**3
        dev = self.device

        def grow(t: torch.Tensor, fill: float) -> torch.Tensor:
            out = torch.full((new,) + tuple(t.shape[1:]), fill, dtype=t.dtype, device=dev)
            out[:cap] = t
            return out

        self.tsdf = grow(self.tsdf, -1.0)
        self.weight = grow(self.weight, 0.0)
        self.slot_coords = grow(self.slot_coords, 0)
        self.dirty = grow(self.dirty, False)
        if self.color is not None:
            self.color = grow(self.color, 0.0)
        assert self.tsdf.shape == (new, n)

    def _ensure_color(self) -> None:
        if self.color is None:
            self.color = torch.zeros((self.capacity, self.res**3, 3), dtype=torch.float32, device=self.device)

    def lookup(self, keys: torch.Tensor) -> torch.Tensor:
        """Slots [N] of block keys [N] (int64 tensor); -1 where the block is not allocated."""
        if self.keys.numel() == 0:
            return torch.full_like(keys, -1)
        pos = torch.searchsorted(self.keys, keys).clamp_(max=self.keys.numel() - 1)
        found = self.keys[pos] == keys
        return torch.where(found, self.key_slots[pos], torch.full_like(keys, -1))

    def _allocate(self, coords: torch.Tensor) -> torch.Tensor:
        """Slots of unique block coords [M, 3], allocating the missing ones."""
        if coords.numel() and int(coords.abs().max()) >= MAX_BLOCK_COORD:
            raise ValueError("TSDF block coordinates out of range: points are too far from the world origin")
        keys = encode_keys(coords)
        slots = self.lookup(keys)
        missing = slots < 0
        n_new = int(missing.sum())
        if n_new:
            new_keys = keys[missing]
            new_slots = torch.arange(self.n_blocks, self.n_blocks + n_new, device=self.device)
            self._grow(self.n_blocks + n_new)
            self.slot_coords[new_slots] = coords[missing]
            self.n_blocks += n_new
            all_keys = torch.cat([self.keys, new_keys])
            all_slots = torch.cat([self.key_slots, new_slots])
            order = torch.argsort(all_keys)
            self.keys = all_keys[order]
            self.key_slots = all_slots[order]
            slots = slots.clone()
            slots[missing] = new_slots
        return slots

    # -------------------------------------------------------------- integration
    def _touched_blocks(self, pts_w: torch.Tensor) -> torch.Tensor:
        """Unique block coords [M, 3] touched by points [N, 3] ± truncation (axis-aligned cube)."""
        inv = 1.0 / self.block_size
        q = pts_w * inv
        tq = self.trunc * inv
        lo = torch.floor(q - tq).to(torch.int64)
        hi = torch.floor(q + tq).to(torch.int64)
        gmin = lo.amin(0)
        lo -= gmin
        hi -= gmin
        nx, ny, nz = (int(d) for d in hi.amax(0) + 1)
        # The cube (side 2 trunc < block side) touches at most 2 blocks per axis: its low block
        # plus a 3-bit "spills into the next block" mask per axis. Dedupe (low block, mask) pairs
        # first (few, neighbouring pixels share them), then expand the survivors to 8 corners.
        ncell = nx * ny * nz
        if ncell * 8 <= 50_000_000:
            spill = hi - lo
            lin = ((lo[:, 0] * ny + lo[:, 1]) * nz + lo[:, 2]) * 8 + spill[:, 0] * 4 + spill[:, 1] * 2 + spill[:, 2]
            u = torch.nonzero(torch.bincount(lin, minlength=ncell * 8)).squeeze(1)
            cell, m = u // 8, u % 8
            lo = torch.stack([cell // (ny * nz), (cell // nz) % ny, cell % nz], 1)
            hi = lo + torch.stack([(m >> 2) & 1, (m >> 1) & 1, m & 1], 1)
            s = torch.tensor([ny * nz, nz, 1], dtype=torch.int64, device=pts_w.device)
            lo *= s
            hi *= s
            lx, ly, lz = lo.unbind(1)
            hx, hy, hz = hi.unbind(1)
            ab = torch.stack([lx + ly, lx + hy, hx + ly, hx + hy], 1)
            lin = torch.cat([ab + lz[:, None], ab + hz[:, None]], 1).reshape(-1)
            idx = torch.nonzero(torch.bincount(lin, minlength=ncell)).squeeze(1)
            x = idx // (ny * nz)
            y = (idx // nz) % ny
            z = idx % nz
            return torch.stack([x, y, z], 1) + gmin
        corners = [
            torch.stack([cx, cy, cz], 1)
            for cx in (lo[:, 0], hi[:, 0])
            for cy in (lo[:, 1], hi[:, 1])
            for cz in (lo[:, 2], hi[:, 2])
        ]
        return decode_keys(torch.unique(encode_keys(torch.cat(corners)))) + gmin

    def _pixel_rays(self, K: np.ndarray, H: int, W: int) -> torch.Tensor:
        """Camera rays K⁻¹ (u + 0.5, v + 0.5, 1) as float32 [H*W, 3] (cached per K and size)."""
        key = (H, W, tuple(np.round(K.reshape(-1), 9)))
        if getattr(self, "_rays_key", None) != key:
            pix = pixel_grid(H, W, self.device, torch.float64)[0]  # [3, H*W]
            Kinv = torch.as_tensor(np.linalg.inv(K), device=self.device)
            self._rays = (Kinv @ pix).T.to(torch.float32).contiguous()
            self._rays_key = key
        return self._rays

    @torch.no_grad()
    def integrate(
        self,
        depth_hw: torch.Tensor,
        K_33: np.ndarray,
        cam_T_world_44: np.ndarray,
        color_hw3: torch.Tensor | None = None,
    ) -> int:
        """Fuse one depth map.

        Args:
            depth_hw: float32 [H, W] z-depth in metres on any device; values <= 0 or non-finite
                are ignored.
            K_33: intrinsics at the depth resolution (pixel centres at +0.5).
            cam_T_world_44: world-to-camera pose (the inverse of ``world_T_cam``).
            color_hw3: optional float32 [H, W, 3] RGB in 0..255, registered to the depth map.

        Returns:
            number of blocks touched by this frame.
        """
        dev = self.device
        depth = torch.as_tensor(depth_hw, dtype=torch.float32, device=dev)
        H, W = depth.shape
        depth = torch.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0)
        depth = torch.where(depth < self.max_depth, depth, torch.zeros_like(depth)).clamp_(min=0.0)
        depth_flat = depth.reshape(-1)
        valid = depth_flat > 0
        if not bool(valid.any()):
            return 0
        K = torch.as_tensor(np.asarray(K_33, dtype=np.float64), device=dev)
        cTw_np = np.asarray(cam_T_world_44, dtype=np.float64)
        cTw = torch.as_tensor(cTw_np, device=dev)
        wTc = torch.as_tensor(invert_pose(cTw_np), device=dev)

        # Backproject valid pixels (pixel centres at +0.5) to find the touched blocks.
        idx = torch.nonzero(valid).squeeze(1)
        rays = self._pixel_rays(np.asarray(K_33, dtype=np.float64), H, W)
        pts_c = rays[idx] * depth_flat[idx, None]
        wTc32 = wTc.to(torch.float32)
        pts_w = pts_c @ wTc32[:3, :3].T + wTc32[:3, 3]
        coords = self._touched_blocks(pts_w)
        slots = self._allocate(coords)

        # Project every voxel of the touched blocks: P = K [R | t], voxel = block origin + offset.
        P = (K @ cTw[:3, :]).to(torch.float32)  # [3, 4]
        Pr, Pt = P[:, :3], P[:, 3]
        base = (coords.to(torch.float32) * self.block_size) @ Pr.T + Pt  # [M, 3]
        off = (self.local_offsets * self.voxel_size) @ Pr.T  # [n, 3]
        # For a pinhole K (last row 0 0 1) the projective third coordinate is the camera z.
        uz = base[:, 0:1] + off[:, 0]
        vz = base[:, 1:2] + off[:, 1]
        z = base[:, 2:3] + off[:, 2]
        inv_z = 1.0 / z
        ui = torch.floor(uz * inv_z)
        vi = torch.floor(vz * inv_z)
        inb = (z > 0) & (z < self.max_depth) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
        pix = torch.where(inb, vi * W + ui, torch.zeros_like(ui)).to(torch.int64)
        dv = depth_flat[pix]
        sdf = dv - z
        upd = inb & (dv > 0) & (sdf > -self.trunc)
        conf = (1.0 - (dv - 0.5) / (self.max_depth - 0.5)).clamp_(0.0, 1.0).square_()
        upd &= conf > 0
        tsdf_new = (sdf / self.trunc).clamp_(-1.0, 1.0)

        w_old = self.weight[slots]
        t_old = self.tsdf[slots]
        rate = torch.where(conf < w_old, 0.02, 0.05)
        w_new = torch.where(upd, conf * rate, torch.zeros_like(conf))
        w_sum = w_old + w_new
        safe = torch.where(upd, w_sum, torch.ones_like(w_sum))
        t = torch.where(upd, (t_old * w_old + tsdf_new * w_new) / safe, t_old)
        self.tsdf[slots] = t
        self.weight[slots] = torch.where(upd, w_sum.clamp(max=1.0), w_old)
        if color_hw3 is not None:
            self._ensure_color()
            col = torch.as_tensor(color_hw3, dtype=torch.float32, device=dev).reshape(-1, 3)
            c_old = self.color[slots]
            c_new = col[pix]
            a = (w_old / safe)[..., None]
            b = (w_new / safe)[..., None]
            self.color[slots] = torch.where(upd[..., None], c_old * a + c_new * b, c_old)
        self.dirty[slots] |= upd.any(1)
        return int(slots.numel())

    # ------------------------------------------------------------------ access
    def all_keys(self) -> np.ndarray:
        """Sorted int64 keys of all allocated blocks."""
        return self.keys.cpu().numpy()

    def pop_dirty(self) -> np.ndarray:
        """Keys (int64, NumPy) of blocks changed since the last call; clears the flags."""
        n = self.n_blocks
        idx = torch.nonzero(self.dirty[:n]).squeeze(1)
        self.dirty[:n] = False
        if idx.numel() == 0:
            return np.empty(0, dtype=np.int64)
        return encode_keys(self.slot_coords[idx]).cpu().numpy()

    def mark_all_dirty(self) -> None:
        self.dirty[: self.n_blocks] = True

    def gather(self, coords_q3: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Values of blocks [Q, 3] (int64): tsdf, weight [Q, r, r, r], colour [Q, r, r, r, 3] or None.

        Missing blocks read as unobserved (tsdf -1, weight 0, colour 0).
        """
        r = self.res
        Q = len(coords_q3)
        keys = encode_keys(torch.as_tensor(np.asarray(coords_q3, dtype=np.int64), device=self.device))
        slots = self.lookup(keys)
        hit = slots >= 0
        s = slots.clamp(min=0)
        tsdf = torch.where(hit[:, None], self.tsdf[s], torch.tensor(-1.0, device=self.device))
        weight = torch.where(hit[:, None], self.weight[s], torch.tensor(0.0, device=self.device))
        color = None
        if self.color is not None:
            color = torch.where(hit[:, None, None], self.color[s], torch.tensor(0.0, device=self.device))
            color = color.reshape(Q, r, r, r, 3).cpu().numpy()
        return tsdf.reshape(Q, r, r, r).cpu().numpy(), weight.reshape(Q, r, r, r).cpu().numpy(), color

    def dump(self) -> BlockDump:
        """Backend-neutral copy of all allocated blocks (in slot order)."""
        n, r = self.n_blocks, self.res
        color = None
        if self.color is not None:
            color = self.color[:n].reshape(n, r, r, r, 3).cpu().numpy()
        return BlockDump(
            block_coords=self.slot_coords[:n].cpu().numpy(),
            tsdf=self.tsdf[:n].reshape(n, r, r, r).cpu().numpy(),
            weight=self.weight[:n].reshape(n, r, r, r).cpu().numpy(),
            color=color,
        )

    def load_dump(self, dump: BlockDump) -> None:
        """Replace the contents with ``dump`` (blocks must use this volume's resolution)."""
        n, r = len(dump.block_coords), self.res
        if dump.tsdf.shape[1:] != (r, r, r):
            raise ValueError(f"block resolution {dump.tsdf.shape[1:]} does not match volume ({r},)*3")
        self.__init__(self.voxel_size, self.trunc_voxels, self.max_depth, r, self.device, max(n, 1))
        coords = torch.as_tensor(np.asarray(dump.block_coords, dtype=np.int64), device=self.device)
        slots = self._allocate(coords)
        self.tsdf[slots] = torch.as_tensor(dump.tsdf.reshape(n, -1), dtype=torch.float32, device=self.device)
        self.weight[slots] = torch.as_tensor(dump.weight.reshape(n, -1), dtype=torch.float32, device=self.device)
        if dump.color is not None:
            self._ensure_color()
            self.color[slots] = torch.as_tensor(
                dump.color.reshape(n, -1, 3), dtype=torch.float32, device=self.device
            )
        self.mark_all_dirty()
