"""Sparse voxel-block TSDF in PyTorch (CPU or CUDA), with the official SimpleRecon update rule.

Blocks of ``res``³ voxels (default 8³) are allocated only where depth lands: along each pixel's
viewing cone within [d - trunc, d + trunc] (a thin box around the ray segment, conservative: every
voxel the update puts in the truncation band lies in an allocated block; wide depth maps use pixel
tiles), so memory follows the observed surface and no scene bounds are needed. Each frame updates
only the blocks its band reaches. Block coordinates map to slots of preallocated, growable tensors through a dense int32
index grid over the bounding box of the allocated blocks (grown with padding when new blocks fall
outside; O(1) vectorised lookups). Should that box become huge (very far-apart blocks), the index
switches to a sorted int64 key table searched with ``torch.searchsorted``.

Per frame, every voxel of every touched block is projected into the camera, the depth map is
sampled at the nearest pixel and the official update (``official_architecture.md`` §15) is applied:

* ``sdf = d - z``, ``tsdf = clamp(sdf / trunc, -1, 1)``, truncation = 3 voxels by default;
* updated where ``z > 0``, ``d > 0``, ``sdf > -trunc``, ``z < max_depth`` and confidence > 0, with
  the InfiniTAM-style confidence ``clamp(1 - (d - 0.5) / (max_depth - 0.5), 0, 1)²``;
* ``rate = 2 if conf < w_old else 5``, ``w_new = conf * rate / 100``, running weighted average of
  tsdf (and colour), ``weight = min(w_old + w_new, 1)``. Unobserved voxels keep tsdf -1, weight 0.

Speed (CPU): the update is written without boolean masks, ``torch.where`` or compaction, which are
slow on CPU: the depth and confidence maps get a one-pixel border of "no depth" (confidence 0),
projected pixel coordinates are clamped onto that border instead of being bounds-checked, masks
are 0/1 floats (comparisons written into float ``out=`` buffers), selections are ``lerp`` with a
0/1 weight (exactly ``a`` or ``b``), and all per-voxel temporaries live in reused work buffers
(fresh large tensors page-fault on every allocation). The arithmetic of every updated voxel is the
same as in the plain masked formulation (boolean masks, ``torch.where``), so on the same blocks the
values are bit-identical to it (``tests/fusion/test_tsdf.py``); the dense reference ``tsdf_dense``
agrees up to float rounding of the voxel projection.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from simplerecon.fusion.blocks import MAX_BLOCK_COORD, BlockDump, decode_keys, encode_keys

__all__ = ["TorchTSDFVolume"]

_TINY = float(torch.finfo(torch.float32).tiny)
_F32_EXACT = 1 << 24  # integers below this are exact in float32
GRID_MAX_CELLS = 1 << 25  # dense index grid limit (128 MiB of int32); beyond it: sorted keys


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
        self.slot_coords = torch.zeros((cap, 3), dtype=torch.int64, device=dev)
        self.tsdf = torch.full((cap, n), -1.0, dtype=torch.float32, device=dev)
        self.weight = torch.zeros((cap, n), dtype=torch.float32, device=dev)
        self.color: torch.Tensor | None = None  # [cap, n, 3], 0..255
        self.dirty = torch.zeros(cap, dtype=torch.bool, device=dev)
        ar = torch.arange(r, device=dev)
        gx, gy, gz = torch.meshgrid(ar, ar, ar, indexing="ij")  # flat index = x*r*r + y*r + z
        self.local_offsets = torch.stack([gx, gy, gz], -1).reshape(n, 3).to(torch.float32)
        # Block index: dense grid (slot or -1) over block coords [grid_lo, grid_lo + grid_dims),
        # or, past GRID_MAX_CELLS, a sorted key table (keys, key_slots).
        self.grid: torch.Tensor | None = torch.empty(0, dtype=torch.int32, device=dev)
        self.grid_lo = (0, 0, 0)
        self.grid_dims = (0, 0, 0)
        self.keys = torch.empty(0, dtype=torch.int64, device=dev)  # sorted (key-table mode only)
        self.key_slots = torch.empty(0, dtype=torch.int64, device=dev)
        self._pads: dict = {}
        self._work: dict = {}
        # Block allocation works on tiles of this many pixels squared (None: chosen from the pixels
        # a block covers at max depth; fewer, slightly wider boxes, cheaper for large depth maps).
        self.alloc_tile: int | None = None
        self.chunk_blocks = 128  # voxels are updated this many blocks at a time (cache-sized)

    # ------------------------------------------------------------------ storage
    @property
    def capacity(self) -> int:
        return self.tsdf.shape[0]

    def memory_bytes(self) -> int:
        """Bytes held: voxel storage (allocated capacity, not just used blocks), block index, work buffers."""
        total = self.tsdf.numel() * 4 + self.weight.numel() * 4 + self.slot_coords.numel() * 8
        if self.color is not None:
            total += self.color.numel() * 4
        if self.grid is not None:
            total += self.grid.numel() * 4
        total += sum(t.numel() * t.element_size() for t in self._work.values())
        total += sum(t.numel() * t.element_size() for t in self._pads.values())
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

    # --------------------------------------------------------------- block index
    def _grid_index(self, coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat grid cell [N] of block coords [N, 3] and whether each lies inside the grid."""
        lo = torch.as_tensor(self.grid_lo, dtype=torch.int64, device=coords.device)
        dims = torch.as_tensor(self.grid_dims, dtype=torch.int64, device=coords.device)
        rel = coords - lo
        inside = ((rel >= 0) & (rel < dims)).all(1)
        rel = rel.clamp(min=0)
        rel = torch.minimum(rel, (dims - 1).clamp(min=0))
        flat = (rel[:, 0] * self.grid_dims[1] + rel[:, 1]) * self.grid_dims[2] + rel[:, 2]
        return flat, inside

    def _lookup_coords(self, coords: torch.Tensor, in_grid: bool = False) -> torch.Tensor:
        """Slots [N] (int64) of block coords [N, 3]; -1 where the block is not allocated.

        ``in_grid``: the coords are known to lie inside the dense grid (skips the bounds test).
        """
        if coords.shape[0] == 0 or self.n_blocks == 0:
            return torch.full((coords.shape[0],), -1, dtype=torch.int64, device=self.device)
        if self.grid is None:
            return self._lookup_keys(encode_keys(coords))
        if in_grid:
            rel = coords - torch.as_tensor(self.grid_lo, dtype=torch.int64, device=coords.device)
            flat = (rel[:, 0] * self.grid_dims[1] + rel[:, 1]) * self.grid_dims[2] + rel[:, 2]
            return self.grid.index_select(0, flat).to(torch.int64)
        flat, inside = self._grid_index(coords)
        s = self.grid.index_select(0, flat).to(torch.int64)
        return torch.where(inside, s, torch.full_like(s, -1))

    def _lookup_keys(self, keys: torch.Tensor) -> torch.Tensor:
        pos = torch.searchsorted(self.keys, keys).clamp_(max=self.keys.numel() - 1)
        found = self.keys[pos] == keys
        return torch.where(found, self.key_slots[pos], torch.full_like(keys, -1))

    def lookup(self, keys: torch.Tensor) -> torch.Tensor:
        """Slots [N] of block keys [N] (int64 tensor); -1 where the block is not allocated."""
        return self._lookup_coords(decode_keys(keys))

    def _fit_grid(self, lo: list[int], hi: list[int]) -> None:
        """Make the dense grid cover block coords [lo, hi] (inclusive), or switch to sorted keys."""
        if self.grid is None:
            return
        glo, gd = self.grid_lo, self.grid_dims
        if gd[0] and all(lo[i] >= glo[i] and hi[i] < glo[i] + gd[i] for i in range(3)):
            return
        if gd[0]:
            lo = [min(lo[i], glo[i]) for i in range(3)]
            hi = [max(hi[i], glo[i] + gd[i] - 1) for i in range(3)]
        # Pad by half the extent (at least 4 blocks) on each side so growth is rare.
        pad = [max(4, (hi[i] - lo[i] + 1) // 2) for i in range(3)]
        new_lo = tuple(lo[i] - pad[i] for i in range(3))
        new_dims = tuple(hi[i] - lo[i] + 1 + 2 * pad[i] for i in range(3))
        cells = new_dims[0] * new_dims[1] * new_dims[2]
        n = self.n_blocks
        if cells > GRID_MAX_CELLS:
            # Too sparse for a dense index: sorted key table from here on.
            keys = encode_keys(self.slot_coords[:n])
            order = torch.argsort(keys)
            self.keys, self.key_slots = keys[order], order
            self.grid = None
            return
        self.grid = torch.full((cells,), -1, dtype=torch.int32, device=self.device)
        self.grid_lo, self.grid_dims = new_lo, new_dims
        if n:
            flat, _ = self._grid_index(self.slot_coords[:n])
            self.grid[flat] = torch.arange(n, dtype=torch.int32, device=self.device)

    def _allocate(self, coords: torch.Tensor, lo: list[int] | None = None, hi: list[int] | None = None) -> torch.Tensor:
        """Slots (int64) of unique block coords [M, 3], allocating the missing ones.

        ``lo`` / ``hi``: known per-axis bounds of ``coords`` (avoids a device sync).
        """
        if coords.shape[0] == 0:
            return torch.empty(0, dtype=torch.int64, device=self.device)
        if lo is None:
            lo, hi = coords.amin(0).tolist(), coords.amax(0).tolist()
        if max(max(abs(v) for v in lo), max(abs(v) for v in hi)) >= MAX_BLOCK_COORD:
            raise ValueError("TSDF block coordinates out of range: points are too far from the world origin")
        self._fit_grid(lo, hi)
        slots = self._lookup_coords(coords, in_grid=True)
        missing = torch.nonzero(slots < 0).squeeze(1)
        n_new = int(missing.numel())
        if n_new:
            new_slots = torch.arange(self.n_blocks, self.n_blocks + n_new, device=self.device)
            self._grow(self.n_blocks + n_new)
            new_coords = coords[missing]
            self.slot_coords[new_slots] = new_coords
            self.n_blocks += n_new
            if self.grid is not None:
                flat, _ = self._grid_index(new_coords)
                self.grid[flat] = new_slots.to(torch.int32)
            else:
                all_keys = torch.cat([self.keys, encode_keys(new_coords)])
                all_slots = torch.cat([self.key_slots, new_slots])
                order = torch.argsort(all_keys)
                self.keys = all_keys[order]
                self.key_slots = all_slots[order]
            slots = slots.clone()
            slots[missing] = new_slots
        return slots

    # -------------------------------------------------------------- integration
    def _pixel_rays(self, K: np.ndarray, H: int, W: int) -> torch.Tensor:
        """Camera rays K⁻¹ (u + 0.5, v + 0.5, 1) as float32 [3, H*W] (cached per K and size)."""
        key = (H, W, tuple(np.round(K.reshape(-1), 9)))
        if getattr(self, "_rays_key", None) != key:
            v, u = torch.meshgrid(
                torch.arange(H, dtype=torch.float64, device=self.device) + 0.5,
                torch.arange(W, dtype=torch.float64, device=self.device) + 0.5,
                indexing="ij",
            )
            pix = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)])  # [3, H*W]
            self._Kinv = np.linalg.inv(K)
            Kinv = torch.as_tensor(self._Kinv, device=self.device)
            self._rays = (Kinv @ pix).to(torch.float32).contiguous()
            self._rays_key = key
        return self._rays

    def _tile_rays(self, st: int, H: int, W: int) -> torch.Tensor:
        """Rays through the centres of full st x st pixel tiles, float32 [3, ceil(H/st) ceil(W/st)]."""
        key = (self._rays_key, st)
        if getattr(self, "_tile_rays_key", None) != key:
            v, u = torch.meshgrid(
                torch.arange(0, H, st, dtype=torch.float64, device=self.device) + 0.5 * st,
                torch.arange(0, W, st, dtype=torch.float64, device=self.device) + 0.5 * st,
                indexing="ij",
            )
            pix = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)])
            self._trays = (torch.as_tensor(self._Kinv, device=self.device) @ pix).to(torch.float32).contiguous()
            self._tile_rays_key = key
        return self._trays

    def _padded(self, name: str, H: int, W: int, channels: int = 0) -> torch.Tensor:
        """A reusable zero-bordered [(H + 2), (W + 2)(, C)] buffer (border stays 0)."""
        key = (name, H, W, channels)
        buf = self._pads.get(key)
        if buf is None:
            shape = (H + 2, W + 2) + ((channels,) if channels else ())
            buf = torch.zeros(shape, dtype=torch.float32, device=self.device)
            self._pads[key] = buf
        return buf

    def _ws(self, name: str, shape: tuple[int, ...], dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """Reusable work buffer of ``shape`` (grown on demand, never shrunk).

        Fresh large temporaries are slow on CPU (every allocation above the allocator's mmap
        threshold page-faults anew), so the per-frame pipeline writes into these with ``out=``.
        """
        numel = 1
        for d in shape:
            numel *= int(d)
        buf = self._work.get(name)
        if buf is None or buf.numel() < numel or buf.dtype != dtype:
            buf = torch.empty(max(numel, 1), dtype=dtype, device=self.device)
            self._work[name] = buf
        return buf[:numel].view(shape)

    def _const(self, value: float, numel: int) -> torch.Tensor:
        """A flat float32 buffer of ``numel`` copies of ``value`` (cached)."""
        buf = self._work.get(("const", value))
        if buf is None or buf.numel() < numel:
            buf = torch.full((max(numel, 1),), value, dtype=torch.float32, device=self.device)
            self._work[("const", value)] = buf
        return buf[:numel]

    def _touched_blocks(self, depth: torch.Tensor, valid: torch.Tensor, rays: torch.Tensor, wTc: np.ndarray):
        """Unique block coords [M, 3] that the truncation band of the valid depth points can reach,
        with their per-axis bounds (python lists).

        A voxel is in the band of pixel p (depth d) when it projects into p and its camera z lies in
        (d - trunc, d + trunc): it lies in the piece of p's viewing cone between those depths. That
        piece is covered by the world-axis box around the pixel-centre ray segment
        ``z ray, z in [d - trunc, d + trunc]``, widened per axis by the largest offset of the pixel
        footprint at depth d + trunc (half a pixel each way). Much tighter than the cube
        ``point ± trunc`` (the segment is thin across the ray), yet conservative: every voxel the
        official rule updates with |sdf| < trunc lies in a returned block.

        ``depth``: [H*W] metres, 0 where invalid; ``valid``: [H*W] 0/1 float. Needs the pixel
        footprint of the last ``_pixel_rays`` call (``self._Kinv``).
        """
        dev = self.device
        inv = 1.0 / self.block_size
        R = wTc[:3, :3]
        A = torch.as_tensor(R * inv, dtype=torch.float32, device=dev)
        c = torch.as_tensor(wTc[:3, 3] * inv, dtype=torch.float32, device=dev)
        H, W = self._rays_key[:2]
        if self.alloc_tile is None:
            # Tiles pay off only where a block covers many pixels even at max depth (measured on
            # CPU: 640x480 at 4 cm, ~60 px per block: 4 x 4 tiles; 2 cm or 256x192: single pixels,
            # wider tile boxes would span > 2 blocks per axis and cost more than they save).
            f = 1.0 / max(abs(self._Kinv[0, 0]), abs(self._Kinv[1, 1]))
            px_per_block = f * self.block_size / self.max_depth
            st = int(px_per_block // 13) if px_per_block >= 40 else 1
        else:
            st = max(1, int(self.alloc_tile))
        if st > 1:
            # Tiles of st x st pixels: the band pieces of a tile's pixels all lie in the tile's
            # cone between (min valid depth) - trunc and (max depth) + trunc.
            dmax = F.max_pool2d(depth.view(1, 1, H, W), st, st, ceil_mode=True).reshape(-1)
            neg = torch.add(valid, -1.0, out=self._ws("hw", (depth.shape[0],))).mul_(1e9).sub_(depth)
            dmin = F.max_pool2d(neg.view(1, 1, H, W), st, st, ceil_mode=True).reshape(-1).neg_()
            valid = (dmax > 0).to(torch.float32)
            dmin.mul_(valid)
            half = torch.sub(dmax, dmin).mul_(0.5)  # half depth range (0 for invalid tiles)
            depth = dmin.add_(half)  # tile centre depth (0 for invalid tiles)
            half.add_(self.trunc)
            rays = self._tile_rays(st, H, W)
        else:
            dmax, half = depth, None
        HW = depth.shape[0]
        # Footprint: camera offsets Kinv[:, :2] (du, dv) z with |du|, |dv| <= st / 2; per world axis
        # at most kappa_i z (block units). A small slack covers float rounding of the projection.
        M = R @ self._Kinv[:, :2]
        kappa = 0.5 * st * np.abs(M).sum(1) * inv
        slack = 1e-4 + 1e-6 * float(np.abs(wTc[:3, 3]).max()) * inv
        kap = torch.as_tensor(kappa, dtype=torch.float32, device=dev)[:, None]
        kconst = torch.as_tensor(kappa * self.trunc + slack, dtype=torch.float32, device=dev)[:, None]
        # g = R ray / block_size; centre q = g d + c; half extent e = half |g| + kappa (dmax + trunc)
        # with half = trunc (+ half the tile's depth range).
        g = torch.mm(A, rays, out=self._ws("g", (3, HW)))
        q = torch.mul(g, depth, out=self._ws("q", (3, HW))).add_(c[:, None])
        e = g.abs_()
        if half is None:
            e.mul_(self.trunc)
        else:
            e.mul_(half)
        e.addcmul_(kap, dmax[None]).add_(kconst)
        lo = torch.sub(q, e, out=self._ws("lo", (3, HW))).floor_()
        hi = q.add_(e).floor_()
        # Invalid pixels sit at the camera centre (depth 0): they enlarge the box a little and are
        # sent to a dump bin below.
        gmin = [int(v) for v in lo.amin(1).tolist()]
        gmax = [int(v) for v in hi.amax(1).tolist()]
        nx, ny, nz = (gmax[i] - gmin[i] + 1 for i in range(3))
        ncell = nx * ny * nz
        g0 = torch.as_tensor(gmin, dtype=torch.int64, device=dev)
        span = torch.sub(hi, lo, out=e)  # blocks spanned - 1, per axis
        # Boxes spanning more than 2 blocks on some axis (tiles across a depth edge, wide rays) are
        # few: expanded one by one below. The rest: the compact code.
        wide = torch.nonzero(span.amax(0).mul_(valid) > 1).squeeze(1)
        extra = None
        if wide.numel():
            lo_w = lo.index_select(1, wide).T.to(torch.int64) - g0  # [Nw, 3]
            sp_w = span.index_select(1, wide).T.to(torch.int64)
            kw = int(sp_w.max()) + 1
            ar = torch.arange(kw, device=dev)
            offs = torch.stack(torch.meshgrid(ar, ar, ar, indexing="ij"), -1).reshape(-1, 3)
            bw = (lo_w[:, None, :] + torch.minimum(offs[None], sp_w[:, None, :])).reshape(-1, 3)
            extra = (bw[:, 0] * ny + bw[:, 1]) * nz + bw[:, 2]
            valid = valid.clone()
            valid[wide] = 0.0
        # Each remaining box: its low block and a "spills into the next block" bit per axis.
        # a = 2 (lo - gmin) + spill = lo + hi - 2 gmin packs both; dedupe the (low block, spill)
        # codes with one bincount, then expand the few survivors to their corner blocks.
        g2 = torch.as_tensor([2.0 * v for v in gmin], dtype=torch.float32, device=dev)
        a = lo.add_(hi).sub_(g2[:, None])  # [3, H*W] integers in [0, 2 n) (valid boxes)
        dump = 8 * ncell
        if dump + 1 < _F32_EXACT:
            s = torch.tensor([[4.0 * ny * nz, 2.0 * nz, 1.0]], device=dev)
            code = torch.mm(s, a, out=self._ws("code", (1, HW)))[0]
            # invalid -> dump bin: code * valid + dump * (1 - valid)
            code.mul_(valid).add_(torch.mul(valid, -float(dump), out=self._ws("hw", (HW,))).add_(float(dump)))
        else:
            s = torch.tensor([[4.0 * ny * nz, 2.0 * nz, 1.0]], dtype=torch.float64, device=dev)
            code = torch.mm(s, a.double())[0]
            code.mul_(valid).add_(valid.double().mul(-float(dump)).add_(float(dump)))
        code_i = self._ws("code_i", (HW,), torch.int64)
        code_i.copy_(code)
        cnt = torch.bincount(code_i, minlength=dump + 1)[:dump]
        u = torch.nonzero(cnt).squeeze(1)
        ax = u // (4 * ny * nz)
        ay = (u // (2 * nz)) % (2 * ny)
        az = u % (2 * nz)
        cell = torch.stack([ax >> 1, ay >> 1, az >> 1], 1)  # [U, 3]
        spill = torch.stack([ax & 1, ay & 1, az & 1], 1)
        corners = self._work.get("corners")
        if corners is None:
            corners = torch.tensor(
                [[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=torch.int64, device=dev
            )
            self._work["corners"] = corners
        b = (cell[:, None, :] + corners[None] * spill[:, None, :]).reshape(-1, 3)  # [8U, 3]
        lin = (b[:, 0] * ny + b[:, 1]) * nz + b[:, 2]
        if extra is not None:
            lin = torch.cat([lin, extra])
        idx = torch.nonzero(torch.bincount(lin, minlength=ncell)).squeeze(1)
        x = idx // (ny * nz)
        y = (idx // nz) % ny
        z = idx % nz
        return torch.stack([x, y, z], 1) + g0, gmin, gmax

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
        maxd = self.max_depth
        depth = torch.as_tensor(depth_hw, dtype=torch.float32, device=dev)
        H, W = depth.shape
        HW = H * W
        depth = torch.nan_to_num(depth.reshape(-1), nan=0.0, posinf=0.0, neginf=0.0, out=self._ws("depth", (HW,)))
        valid = torch.gt(depth, 0.0, out=self._ws("valid", (HW,)))  # 0 < d < max_depth, as 0/1
        valid.mul_(torch.lt(depth, maxd, out=self._ws("hw", (HW,))))
        depth.mul_(valid)
        if not bool(valid.amax() > 0):
            return 0
        K64 = np.asarray(K_33, dtype=np.float64)
        cTw_np = np.asarray(cam_T_world_44, dtype=np.float64)
        R, t = cTw_np[:3, :3], cTw_np[:3, 3]
        wTc = np.eye(4)
        wTc[:3, :3], wTc[:3, 3] = R.T, -R.T @ t

        # Touched blocks from all valid depth points.
        rays = self._pixel_rays(K64, H, W)
        coords, gmin, gmax = self._touched_blocks(depth, valid, rays, wTc)
        slots = self._allocate(coords, gmin, gmax)

        # Depth and confidence maps with a 1-pixel border of "no depth" (confidence 0): a voxel
        # projecting outside the image is clamped onto the border instead of being masked.
        dpad = self._padded("depth", H, W)
        cpad = self._padded("conf", H, W)
        dpad[1:-1, 1:-1] = depth.view(H, W)
        conf = cpad[1:-1, 1:-1]
        torch.sub(depth.view(H, W), 0.5, out=conf)
        conf.div_(maxd - 0.5)
        torch.sub(1.0, conf, out=conf)
        conf.clamp_(0.0, 1.0).square_().mul_(valid.view(H, W))
        colpad = None
        if color_hw3 is not None:
            self._ensure_color()
            colpad = self._padded("color", H, W, 3)
            colpad[1:-1, 1:-1] = torch.as_tensor(color_hw3, dtype=torch.float32, device=dev).reshape(H, W, 3)

        # Project every voxel of the touched blocks: P = K [R | t], voxel = block origin + offset.
        P = torch.as_tensor(K64 @ cTw_np[:3, :], device=dev).to(torch.float32)  # [3, 4]
        Pr, Pt = P[:, :3], P[:, 3]
        base = (coords.to(torch.float32) * self.block_size) @ Pr.T + Pt  # [M, 3]
        off = ((self.local_offsets * self.voxel_size) @ Pr.T).T.contiguous()  # [3, n]
        # z is monotone in the offset: block-wise extremes decide whether 0 < z < max_depth holds
        # for all voxels of a block (the usual case) or needs a per-voxel mask.
        zlo = base[:, 2] + off[2].min()
        zhi = base[:, 2] + off[2].max()
        z_pos = bool((zlo > 0).all())  # usual: no block reaches behind the camera
        z_near = bool((zhi < maxd).all())  # often false: blocks straddle the max-depth cut
        M = coords.shape[0]
        touched = torch.empty(M, dtype=torch.bool, device=dev)
        step = self.chunk_blocks
        for i in range(0, M, step):
            j = min(i + step, M)
            touched[i:j] = self._update_blocks(
                slots[i:j], base[i:j], off, dpad, cpad, colpad, z_pos, z_near, H, W
            )
        self.dirty.index_copy_(0, slots, self.dirty.index_select(0, slots) | touched)
        return int(M)

    def _update_blocks(
        self, slots, base, off, dpad, cpad, colpad, z_pos: bool, z_near: bool, H: int, W: int
    ) -> torch.Tensor:
        """Official update of all voxels of blocks ``slots`` [m]; returns which blocks changed [m].

        ``z_pos`` / ``z_near``: all voxels are known to have z > 0 / z < max_depth.
        """
        maxd = self.max_depth
        m, n = base.shape[0], off.shape[1]
        ws = self._ws
        # For a pinhole K (last row 0 0 1) the projective third coordinate is the camera z.
        zuv = torch.add(base[:, :, None], off[None], out=ws("zuv", (m, 3, n)))  # u z, v z, z
        z = zuv[:, 2]
        b1 = ws("b1", (m, n))
        zmask = None  # 0/1: 0 < z < max_depth, where not known for all voxels
        if not z_pos:
            zmask = torch.gt(z, 0.0, out=ws("zmask", (m, n)))
            torch.reciprocal(torch.clamp(z, min=_TINY, out=b1), out=b1)
        else:
            torch.reciprocal(z, out=b1)
        if not z_near:
            # (voxels beyond max_depth can only pass the other tests within trunc of it)
            far = torch.lt(z, maxd, out=ws("zfar", (m, n)))
            zmask = far if zmask is None else zmask.mul_(far)
        uv = torch.mul(zuv[:, :2], b1[:, None], out=ws("uv", (m, 2, n)))
        uv.floor_()
        uv[:, 0].clamp_(-1.0, float(W))  # -1 and W (H): the border
        uv[:, 1].clamp_(-1.0, float(H))
        # index into the padded maps: (v + 1) (W + 2) + (u + 1)
        if (H + 2) * (W + 2) >= _F32_EXACT:
            pixf = torch.add(uv[:, 0].double(), uv[:, 1].double(), alpha=W + 2).add_(W + 3)
        else:
            pixf = torch.add(uv[:, 0], uv[:, 1], alpha=W + 2, out=ws("b2", (m, n))).add_(W + 3)
        if not z_pos:
            pixf.mul_(zmask)  # z <= 0: pixel 0 (border, confidence 0) instead of a wild index
        pix = ws("pix", (m * n,), torch.int32)
        pix.copy_(pixf.view(-1))
        dv = torch.index_select(dpad.view(-1), 0, pix, out=ws("b3", (m * n,))).view(m, n)
        cf = torch.index_select(cpad.view(-1), 0, pix, out=ws("b4", (m * n,))).view(m, n)
        sdf = dv.sub_(z)
        tsdf_new = torch.div(sdf, self.trunc, out=ws("b5", (m, n))).clamp_(-1.0, 1.0)
        msdf = torch.gt(sdf, -self.trunc, out=ws("b6", (m, n)))  # 0/1
        w_old = torch.index_select(self.weight, 0, slots, out=ws("w_old", (m, n)))
        t_old = torch.index_select(self.tsdf, 0, slots, out=ws("t_old", (m, n)))
        # rate 2 % where conf < w_old, else 5 %; lerp with a 0/1 weight picks one of them exactly.
        h = torch.lt(cf, w_old, out=b1)
        w_new = torch.lerp(self._const(0.05, m * n), self._const(0.02, m * n), h.view(-1), out=ws("b2", (m * n,)))
        w_new = w_new.view(m, n).mul_(cf).mul_(msdf)
        if zmask is not None:
            w_new.mul_(zmask)
        upd = torch.gt(w_new, 0.0, out=msdf)  # 0/1: updated voxels (w_new > 0 <=> all conditions hold)
        w_sum = torch.add(w_old, w_new, out=cf)
        safe = torch.clamp(w_sum, min=_TINY, out=b1)
        val = torch.mul(t_old, w_old, out=sdf)
        val.add_(tsdf_new.mul_(w_new)).div_(safe)
        if colpad is not None:
            c_new = colpad.view(-1, 3).index_select(0, pix).view(m, n, 3)
            c_old = self.color.index_select(0, slots)
            a = (w_old / safe)[..., None]
            b = (w_new / safe)[..., None]
            self.color.index_copy_(0, slots, torch.lerp(c_old, c_old * a + c_new * b, upd[..., None]))
        self.tsdf.index_copy_(0, slots, torch.lerp(t_old, val, upd, out=val))
        self.weight.index_copy_(0, slots, w_sum.clamp_(max=1.0))
        return w_new.amax(1) > 0

    # ------------------------------------------------------------------ access
    def all_keys(self) -> np.ndarray:
        """Sorted int64 keys of all allocated blocks."""
        return np.sort(encode_keys(self.slot_coords[: self.n_blocks]).cpu().numpy())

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
        slots = self._lookup_coords(torch.as_tensor(np.asarray(coords_q3, dtype=np.int64), device=self.device))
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
