"""Sparse voxel-block TSDF in PyTorch (CPU or CUDA), with the official SimpleRecon update rule.

Blocks of ``res``³ voxels (default 8³) are allocated only where depth lands: along each pixel's
viewing cone within [d - trunc, d + trunc] (a thin box around the ray segment, conservative: every
voxel the update puts in the truncation band lies in an allocated block; pixels are grouped into
tiles sized from the block footprint, tiles across depth edges are redone pixel by pixel), so
memory follows the observed surface and no scene bounds are needed. Each frame updates
only the blocks its band reaches. Block coordinates map to slots of preallocated, growable tensors through a dense int32
index grid over the bounding box of the allocated blocks (grown with padding when new blocks fall
outside; O(1) vectorised lookups). Should that box become huge (very far-apart blocks), the index
switches to a sorted int64 key table searched with ``torch.searchsorted``.

Per frame, every voxel of every touched block is projected into the camera, the depth map is
sampled at the nearest pixel and the official SimpleRecon update rule is applied:

* ``sdf = d - z``, ``tsdf = clamp(sdf / trunc, -1, 1)``, truncation = 3 voxels by default;
* updated where ``z > 0``, ``d > 0``, ``sdf > -trunc``, ``z < max_depth`` and confidence > 0, with
  the InfiniTAM-style confidence ``clamp(1 - (d - 0.5) / (max_depth - 0.5), 0, 1)²``;
* ``rate = 2 if conf < w_old else 5``, ``w_new = conf * rate / 100``, running weighted average of
  tsdf (and colour), ``weight = min(w_old + w_new, 1)``. Unobserved voxels keep tsdf -1, weight 0.

Speed (CPU): the update is written without boolean masks, ``torch.where`` or compaction, which are
slow on CPU: the depth map is a square buffer whose border holds "no depth" (a huge negative value,
which fails ``sdf > -trunc``; confidence is computed per voxel from the sampled depth), projected
pixel coordinates are clamped onto that border instead of being bounds-checked, masks
are 0/1 floats (comparisons written into float ``out=`` buffers), selections are ``lerp`` with a
0/1 weight (exactly ``a`` or ``b``), and all per-voxel temporaries live in reused work buffers
(fresh large tensors page-fault on every allocation). The arithmetic of every updated voxel is the
same as in the plain masked formulation (boolean masks, ``torch.where``), so on the same blocks the
values are bit-identical to it (``tests/fusion/test_tsdf.py``); the dense reference ``tsdf_dense``
agrees up to float rounding of the voxel projection. On CPU with a C compiler, block allocation and
the voxel update run as C loops instead (``use_kernel``; bit-identical volumes, 2-3x faster frames).
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F

from simplerecon.core.errors import UserError
from simplerecon.core.native import load_kernel_file, run_parallel
from simplerecon.fusion.blocks import MAX_BLOCK_COORD, BlockDump, decode_keys, encode_keys
from simplerecon.fusion.config import FusionConfig

__all__ = ["TorchTSDFVolume"]

_TINY = float(torch.finfo(torch.float32).tiny)
_F32_EXACT = 1 << 24  # integers below this are exact in float32
_MAX_BINS = 1 << 22  # largest bincount used for block deduplication (else: torch.unique)
_NO_DEPTH = -1e9  # depth-map value for "no measurement" (fails sdf > -trunc for every voxel)
GRID_MAX_CELLS = 1 << 25  # dense index grid limit (128 MiB of int32); beyond it: sorted keys

# CPU kernels (simplerecon.core.native, source simplerecon/core/kernels/tsdf.c), used when a C
# compiler is available: the per-voxel update as one vectorised loop with the same float32 arithmetic
# as ``_update_blocks`` (official rule, nearest pixel; without its ~40 tensor passes), and block
# allocation with the boxes of ``_touched_blocks``. Both give bit-identical volumes to the tensor ops
# (tests/fusion/test_tsdf.py).
_KERNEL_FLAGS = ["-ffp-contract=off", "-fno-trapping-math", "-mprefer-vector-width=512"]


def _update_kernel() -> Callable | None:
    """ctypes function of the C voxel update, or None (no compiler, disabled)."""
    vp, i, f = ctypes.c_void_p, ctypes.c_int, ctypes.c_float
    return load_kernel_file(
        "tsdf.c",
        "sr_tsdf_update",
        [vp, vp, vp, vp, vp, vp, vp, i, i, i, f, f, f, i, i, vp],
        extra_flags=_KERNEL_FLAGS,
    )


def _alloc_kernel() -> Callable | None:
    """ctypes function of the C block allocation (touched blocks of a frame), or None."""
    vp, i, i64 = ctypes.c_void_p, ctypes.c_int, ctypes.c_int64
    return load_kernel_file(
        "tsdf.c",
        "sr_tsdf_touched_blocks",
        [vp, i, i, i, vp, vp, vp, vp, i64, vp],
        extra_flags=_KERNEL_FLAGS,
        restype=i64,
    )


class TorchTSDFVolume:
    """Sparse block TSDF volume stored in PyTorch tensors on ``device``.

    Args:
        voxel_size: voxel edge in metres.
        trunc_voxels: truncation distance in voxels (official: 3).
        max_depth: depth and voxel z beyond this (metres) are not fused.
        block_resolution: voxels per block edge.
        device: torch device ("cpu", "cuda", ...).
        initial_blocks: initial slot capacity (grows by doubling).
        serial_bookkeeping: opt-in (CPU): ``integrate`` runs the per-frame bookkeeping (many small
            tensor ops) with torch set to one thread and the voxel update with the caller's thread
            count, restoring it on return. That changes a process-wide setting during the call;
            it pays off with busy-waiting OpenMP threads on a loaded CPU or for the tensor-op
            update (no C compiler). Default False: torch's thread settings are never touched.
    """

    def __init__(
        self,
        voxel_size: float = FusionConfig.voxel_size,
        trunc_voxels: float = FusionConfig.trunc_voxels,
        max_depth: float = FusionConfig.max_depth,
        block_resolution: int = FusionConfig.block_resolution,
        device: str | torch.device = "cpu",
        initial_blocks: int = 1024,
        serial_bookkeeping: bool = False,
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
        # tsdf and weight of a block side by side ([cap, 2, n]: one gather / scatter per update);
        # ``tsdf`` / ``weight`` are views [cap, n] of it.
        self._set_tw(
            torch.cat(
                [
                    torch.full((cap, 1, n), -1.0, dtype=torch.float32, device=dev),
                    torch.zeros((cap, 1, n), dtype=torch.float32, device=dev),
                ],
                1,
            )
        )
        self.color: torch.Tensor | None = None  # [cap, n, 3], 0..255
        self.dirty = torch.zeros(cap, dtype=torch.bool, device=dev)
        ar = torch.arange(r, device=dev)
        gx, gy, gz = torch.meshgrid(ar, ar, ar, indexing="ij")  # flat index = x*r*r + y*r + z
        self.local_offsets = torch.stack([gx, gy, gz], -1).reshape(n, 3).to(torch.float32)
        self._offsets_m: torch.Tensor | None = None  # local_offsets * voxel_size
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
        # With several CPU threads: the update is multi-threaded from this many voxels per frame on,
        # in chunks of at least parallel_chunk_blocks blocks (large enough to split).
        self.parallel_voxels = 1 << 18  # (measured under load: splitting smaller updates loses)
        self.parallel_chunk_blocks = 512
        # CPU: block allocation and the voxel update run as C loops when a C compiler is available
        # (bit-identical; False: always the tensor ops). The update splits over threads from
        # kernel_parallel_voxels voxels per frame.
        self.use_kernel = True
        self.kernel_parallel_voxels = 1 << 16
        self.serial_bookkeeping = bool(serial_bookkeeping)

    # ------------------------------------------------------------------ storage
    @property
    def capacity(self) -> int:
        """Allocated block slots (used and free)."""
        return self.tw.shape[0]

    def _set_tw(self, tw: torch.Tensor) -> None:
        self.tw = tw
        self.tsdf = tw[:, 0]
        self.weight = tw[:, 1]

    def memory_bytes(self) -> int:
        """Bytes held: voxel storage (allocated capacity, not just used blocks), block index, work buffers."""
        total = self.tw.numel() * 4 + self.slot_coords.numel() * 8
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

        tw = torch.zeros((new, 2, n), dtype=torch.float32, device=dev)
        tw[:, 0] = -1.0
        tw[:cap] = self.tw
        self._set_tw(tw)
        self.slot_coords = grow(self.slot_coords, 0)
        self.dirty = grow(self.dirty, False)
        if self.color is not None:
            self.color = grow(self.color, 0.0)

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
            raise UserError("TSDF block coordinates out of range: points are too far from the world origin")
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
            # Per tile, its st x st pixels: flat index into the _depth_pad map (S = max(H, W) + st
            # + 1; pixels past the image edge hit its no-depth margin) and their rays (clamped).
            th, tw = -(-H // st), -(-W // st)
            ar = torch.arange(st, device=self.device)
            y = (torch.arange(th, device=self.device) * st)[:, None, None, None] + ar[None, None, :, None]
            x = (torch.arange(tw, device=self.device) * st)[None, :, None, None] + ar[None, None, None, :]
            y, x = torch.broadcast_tensors(y, x)  # [th, tw, st, st]
            S = max(H, W) + st + 1
            self._tile_pmap = ((y + 1) * S + (x + 1)).reshape(th * tw, st * st).to(torch.int32)
            ray_idx = (y.clamp(max=H - 1) * W + x.clamp(max=W - 1)).reshape(-1)
            self._tile_prays = self._rays.index_select(1, ray_idx).view(3, th * tw, st * st)
            self._tile_rays_key = key
        return self._trays

    def _padded(self, name: str, S: int, fill: float, hw: tuple[int, int], channels: int = 0) -> torch.Tensor:
        """A reusable [S, S(, C)] buffer: the image (``hw`` = H, W) goes to [1:H+1, 1:W+1], the rest
        keeps ``fill``. Keyed on the image size too: another H x W with the same S would otherwise
        read the previous frame's values outside its own image."""
        key = (name, S, channels, fill, tuple(hw))
        buf = self._pads.get(key)
        if buf is None:
            shape = (S, S) + ((channels,) if channels else ())
            buf = torch.full(shape, fill, dtype=torch.float32, device=self.device)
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

    def _alloc_stride(self) -> int:
        """Pixel tile edge for block allocation (``alloc_tile``, or chosen from the block footprint).

        Needs the intrinsics of the last ``_pixel_rays`` call.
        """
        if self.alloc_tile is not None:
            return max(1, int(self.alloc_tile))
        # Pixels a block covers at max depth; tiles of about a fifth of that keep most tile boxes
        # within 2 blocks per axis (fewer, slightly wider boxes; tiles that are not are redone
        # pixel by pixel). Measured on CPU: 256x192 at 4 cm: 4 x 4, 640x480 at 2 cm: 4 x 4 .. 8 x 8.
        f = 1.0 / max(abs(self._Kinv[0, 0]), abs(self._Kinv[1, 1]))
        px_per_block = f * self.block_size / self.max_depth
        st = 1
        while st < 8 and 2 * st * 5 <= px_per_block:
            st *= 2
        return st

    def _depth_pad(self, depth: torch.Tensor, st: int) -> torch.Tensor:
        """Depth [H, W] -> square map [S, S], S = max(H, W) + st + 1, image at [1:H+1, 1:W+1].

        Depth that is NaN, +-inf or <= 0, and everything outside the image, hold ``_NO_DEPTH`` (a
        large negative number): voxels projecting there fail ``sdf > -trunc``. Depth >= max_depth
        is kept: its confidence is exactly 0, so it updates no voxel either, and block allocation
        skips it (``|d| < max_depth`` is the validity test there).
        """
        H, W = depth.shape
        S = max(H, W) + st + 1
        dpad = self._padded("depth", S, _NO_DEPTH, (H, W))
        d = dpad[1 : H + 1, 1 : W + 1]
        torch.nan_to_num(depth, nan=_NO_DEPTH, posinf=_NO_DEPTH, neginf=_NO_DEPTH, out=d)
        F.threshold_(d, 0.0, _NO_DEPTH)  # d > 0 ? d : no depth
        return dpad

    def _boxes(self, A, c, rays, depth, half, dfar, kap, kconst, tag: str):
        """Floored block-coordinate boxes ``lo``, ``hi`` [3, N] (float) around ray segments.

        Segment: ``rays * z`` for z in [depth - half, depth + half] (``half`` None: trunc), widened
        per world axis by the pixel (tile) footprint at ``dfar`` + trunc: ``kap * dfar + kconst``.
        """
        N = rays.shape[1]
        ws = self._ws
        # g = R ray / block_size; centre q = g d + c; half extent e = half |g| + kappa (dfar + trunc)
        g = torch.mm(A, rays, out=ws("g" + tag, (3, N)))
        q = torch.mul(g, depth, out=ws("q" + tag, (3, N))).add_(c)
        e = g.abs_()
        if half is None:
            e.mul_(self.trunc)
        else:
            e.mul_(half)
        e.addcmul_(kap, dfar[None]).add_(kconst)
        lo = torch.sub(q, e, out=ws("lo" + tag, (3, N))).floor_()
        hi = q.add_(e).floor_()
        return lo, hi

    def _touched_blocks(self, dpad: torch.Tensor, H: int, W: int, st: int, rays: torch.Tensor, wTc: np.ndarray):
        """Unique block coords [M, 3] that the truncation band of the valid depth points can reach,
        with their per-axis bounds (python lists; None when no depth is valid).

        A voxel is in the band of pixel p (depth d) when it projects into p and its camera z lies in
        (d - trunc, d + trunc): it lies in the piece of p's viewing cone between those depths. That
        piece is covered by the world-axis box around the pixel-centre ray segment
        ``z ray, z in [d - trunc, d + trunc]``, widened per axis by the largest offset of the pixel
        footprint at depth d + trunc (half a pixel each way). Much tighter than the cube
        ``point ± trunc`` (the segment is thin across the ray), yet conservative: every voxel the
        official rule updates with |sdf| < trunc lies in a returned block.

        With ``st`` > 1, pixels are grouped into st x st tiles: one box per tile around its cone
        between (min valid depth) - trunc and (max depth) + trunc. Tiles whose box spans more than
        2 blocks on some axis (depth edges, grazing surfaces) are redone pixel by pixel.

        ``dpad``: ``_depth_pad`` map (valid depth at [1:H+1, 1:W+1], <= 0 elsewhere); ``rays``:
        ``_pixel_rays`` [3, H*W] (its intrinsics give the pixel footprint).
        """
        dev = self.device
        inv = 1.0 / self.block_size
        R = wTc[:3, :3]
        # Footprint: camera offsets Kinv[:, :2] (du, dv) z with |du|, |dv| <= st / 2; per world axis
        # at most kappa_i z (block units). A small slack covers float rounding of the projection.
        kunit = 0.5 * np.abs(R @ self._Kinv[:, :2]).sum(1) * inv
        slack = 1e-4 + 1e-6 * float(np.abs(wTc[:3, 3]).max()) * inv
        fn = _alloc_kernel() if dev.type == "cpu" and self.use_kernel else None
        if fn is not None:
            res = self._touched_blocks_native(fn, dpad, H, W, st, R * inv, wTc[:3, 3] * inv, kunit, slack)
            if res is not None:
                return res
        # Per-frame constants in one transfer: A = R / bs, c = t / bs, then kap = kappa and
        # kconst = kappa trunc + slack for one pixel and for an st x st tile.
        cst = np.empty((3, 8))
        cst[:, :3], cst[:, 3] = R * inv, wTc[:3, 3] * inv
        cst[:, 4], cst[:, 5] = kunit, kunit * self.trunc + slack
        cst[:, 6], cst[:, 7] = kunit * st, kunit * st * self.trunc + slack
        cst = torch.as_tensor(cst, dtype=torch.float32, device=dev)
        boxes = self._tile_boxes(dpad, H, W, st, cst) if st > 1 else self._pixel_boxes(dpad, H, W, rays, cst)
        if boxes is None:
            return torch.empty((0, 3), dtype=torch.int64, device=dev), None, None
        return self._blocks_in_boxes(*boxes)

    def _pixel_boxes(self, dpad: torch.Tensor, H: int, W: int, rays: torch.Tensor, cst: torch.Tensor):
        """Block boxes ``lo``, ``hi`` [3, H*W] of every pixel's band and its validity (0/1 float [H*W]),
        or None when no depth is valid. ``cst``: the per-frame constants of ``_touched_blocks``."""
        depth = dpad[1 : H + 1, 1 : W + 1].reshape(-1)  # (a copy)
        valid = torch.lt(depth.abs(), self.max_depth, out=self._ws("vp", depth.shape))
        if not bool(valid.amax() > 0):
            return None
        depth.clamp_(0.0, self.max_depth)  # (invalid pixels: dumped later)
        lo, hi = self._boxes(cst[:, :3], cst[:, 3:4], rays, depth, None, depth, cst[:, 4:5], cst[:, 5:6], "p")
        return lo, hi, valid

    def _tile_boxes(self, dpad: torch.Tensor, H: int, W: int, st: int, cst: torch.Tensor):
        """Block boxes ``lo``, ``hi`` [3, N] of the st x st pixel tiles (tiles whose box spans more
        than 2 blocks on an axis replaced by boxes of their pixels) and their validity (0/1 float
        [N]), or None when no depth is valid. ``cst``: the per-frame constants of ``_touched_blocks``."""
        A, c = cst[:, :3], cst[:, 3:4]
        th, tw = -(-H // st), -(-W // st)
        reg = dpad[1 : 1 + th * st, 1 : 1 + tw * st]  # outside the image: no depth
        # (rows first: contiguous reductions, much faster than one over both tile axes)
        dmax = reg.view(th, st, tw * st).amax(1).view(th * tw, st).amax(1)
        dabs = torch.abs(reg, out=self._ws("dabs", (th * st, tw * st)))  # no depth -> huge
        dmin = dabs.view(th, st, tw * st).amin(1).view(th * tw, st).amin(1)  # min valid depth
        # valid tile: holds a depth in (0, max_depth) (no depth: 1e9, far: >= max_depth)
        valid = torch.lt(dmin, self.max_depth, out=self._ws("valid_t", (th * tw,)))
        if not bool(valid.amax() > 0):
            return None
        dmax.clamp_(0.0, self.max_depth).mul_(valid)  # >= the largest valid depth
        dmin.clamp_(max=self.max_depth).mul_(valid)  # (no inf * 0)
        half = torch.sub(dmax, dmin).mul_(0.5)  # half depth range (0 for invalid tiles)
        dc = dmin.add_(half)  # tile centre depth (0 for invalid tiles)
        half.add_(self.trunc)
        lo, hi = self._boxes(A, c, self._tile_rays(st, H, W), dc, half, dmax, cst[:, 6:7], cst[:, 7:8], "t")
        coarse = torch.nonzero(torch.sub(hi, lo).amax(0).mul_(valid) > 1).squeeze(1)
        if coarse.numel():
            # Redo those tiles pixel by pixel (pixels past the image edge have no depth).
            dp = dpad.view(-1).index_select(0, self._tile_pmap.index_select(0, coarse).view(-1))
            vp = torch.lt(dp.abs(), self.max_depth, out=self._ws("vp", dp.shape))
            dp.clamp_(0.0, self.max_depth)  # (invalid pixels: dumped later)
            rp = self._tile_prays.index_select(1, coarse).view(3, -1)
            lo_p, hi_p = self._boxes(A, c, rp, dp, None, dp, cst[:, 4:5], cst[:, 5:6], "p")
            valid.index_fill_(0, coarse, 0.0)
            lo, hi = torch.cat([lo, lo_p], 1), torch.cat([hi, hi_p], 1)
            valid = torch.cat([valid, vp])
        return lo, hi, valid

    def _blocks_in_boxes(self, lo: torch.Tensor, hi: torch.Tensor, valid: torch.Tensor):
        """Unique block coords [M, 3] (int64) of the boxes ``[lo, hi]`` [3, N] (floored block coords,
        float) whose ``valid`` (0/1 float [N]; modified) is 1, with the boxes' per-axis bounds (lists)."""
        dev = self.device
        N = lo.shape[1]
        # Invalid pixels sit at the camera centre (depth 0): they enlarge the box a little and are
        # sent to a dump bin below.
        gmin = [int(v) for v in lo.amin(1).tolist()]
        gmax = [int(v) for v in hi.amax(1).tolist()]
        nx, ny, nz = (gmax[i] - gmin[i] + 1 for i in range(3))
        ncell = nx * ny * nz
        g0 = torch.as_tensor(gmin, dtype=torch.int64, device=dev)
        # aux row 0: code coefficients (low block linear index times 8, plus 3 spill bits);
        # rows 1..3, column 0: gmin
        aux = np.zeros((4, 6))
        aux[0] = (8 * ny * nz, 8 * nz, 8, 4, 2, 1)
        aux[1:, 0] = gmin
        aux = torch.as_tensor(aux, dtype=torch.float32, device=dev)
        ls = self._ws("ls", (6, N))
        lo_rel = torch.sub(lo, aux[1:, 0:1], out=ls[:3])  # low block - gmin
        span = torch.sub(hi, lo, out=ls[3:])  # blocks spanned - 1, per axis
        # Boxes spanning more than 2 blocks on some axis (grazing rays, depth edges at st = 1) are
        # few: expanded one by one. The rest: (low block, spill bits) codes, deduplicated by a
        # bincount, then expanded to the corner blocks the spill bits select.
        wide = torch.nonzero(span.amax(0).mul_(valid) > 1).squeeze(1)
        extra = None
        if wide.numel():
            extra = self._wide_box_cells(lo_rel, span, wide, ny, nz)
            valid.index_fill_(0, wide, 0.0)
        span.clamp_(max=1.0)  # spill bits (wide boxes are masked)
        u = self._box_codes(aux[0], ls, valid, 8 * ncell)
        lin = ((u >> 3)[:, None] + self._corner_table(ny, nz).index_select(0, u & 7)).view(-1)
        if extra is not None:
            lin = torch.cat([lin, extra])
        if ncell < _MAX_BINS:
            idx = torch.nonzero(torch.bincount(lin, minlength=ncell)).squeeze(1)
        else:
            idx = torch.unique(lin)
        x = idx // (ny * nz)
        y = (idx // nz) % ny
        z = idx % nz
        return torch.stack([x, y, z], 1) + g0, gmin, gmax

    def _wide_box_cells(self, lo_rel: torch.Tensor, span: torch.Tensor, wide: torch.Tensor, ny: int, nz: int):
        """Linear cells (int64, grid of the frame's block bounds) of every block of the boxes ``wide``
        (indices into ``lo_rel`` / ``span`` [3, N]: low block relative to the bounds, blocks spanned - 1)."""
        lo_w = lo_rel.index_select(1, wide).T.to(torch.int64)  # [Nw, 3]
        sp_w = span.index_select(1, wide).T.to(torch.int64)
        kw = int(sp_w.max()) + 1
        ar = torch.arange(kw, device=self.device)
        offs = torch.stack(torch.meshgrid(ar, ar, ar, indexing="ij"), -1).reshape(-1, 3)
        bw = (lo_w[:, None, :] + torch.minimum(offs[None], sp_w[:, None, :])).reshape(-1, 3)
        return (bw[:, 0] * ny + bw[:, 1]) * nz + bw[:, 2]

    def _box_codes(self, coef: torch.Tensor, ls: torch.Tensor, valid: torch.Tensor, D: int) -> torch.Tensor:
        """Sorted unique codes (low block cell times 8 plus spill bits, int64) of the valid boxes.

        ``coef`` [6]: code coefficients; ``ls`` [6, N]: low block and spill bits per box; ``D``: the
        number of codes (invalid boxes go to a dump bin D).
        """
        N = ls.shape[1]
        if D + 1 < min(_F32_EXACT, _MAX_BINS):
            code = torch.mm(coef[None], ls, out=self._ws("code", (1, N)))[0]
            code.sub_(float(D)).mul_(valid).add_(float(D))  # (code - D) valid + D
            code_i = self._ws("code_i", (N,), torch.int64)
            code_i.copy_(code)
            return torch.nonzero(torch.bincount(code_i, minlength=D + 1)[:D]).squeeze(1)
        # huge bounding box (tiny voxels): the same with int64 and sorting
        code = (ls.to(torch.int64) * coef.to(torch.int64)[:, None]).sum(0)
        return torch.unique(code[valid > 0])

    def _touched_blocks_native(self, fn, dpad, H: int, W: int, st: int, A, c, kunit, slack):
        """``_touched_blocks`` with the C kernel (the same boxes, in float64, marked in a byte grid
        over the frame's frustum), or None when that grid would be too large (the tensor path runs)."""
        S = dpad.shape[0]
        P = np.empty(28)
        P[0:9], P[9:12], P[12:21], P[21:24] = A.reshape(-1), c, self._Kinv.reshape(-1), kunit
        P[24:28] = slack, self.trunc, self.max_depth, st
        # Every box lies in the frustum between z = -trunc and max_depth + trunc over the tile grid's
        # extent (a convex hull of 8 corner rays), widened by the largest footprint term.
        th, tw = -(-H // st), -(-W // st)
        uv = np.array([[0, 0, 1], [tw * st, 0, 1], [0, th * st, 1], [tw * st, th * st, 1]], float)
        rays = uv @ self._Kinv.T  # [4, 3]
        z = np.array([-self.trunc, self.max_depth + self.trunc])
        pts = (rays[None] * z[:, None, None]).reshape(-1, 3) @ A.T + c  # block units
        margin = kunit * st * (self.max_depth + self.trunc) + slack + 2.0
        grid = np.concatenate([np.floor(pts.min(0) - margin), np.floor(pts.max(0) + margin)]).astype(np.int64)
        dims = grid[3:] - grid[:3] + 1
        ncell = int(dims[0]) * int(dims[1]) * int(dims[2])
        if ncell > GRID_MAX_CELLS:
            return None
        mark = self._ws("mark", (ncell,), torch.uint8)
        bounds = np.empty(6, np.int64)
        while True:
            cap = max(4096, int(getattr(self, "_coords_cap", 0)))
            out = self._ws("coords_k", (cap, 3), torch.int64)
            m = fn(
                dpad.data_ptr(),
                S,
                H,
                W,
                P.ctypes.data,
                grid.ctypes.data,
                mark.data_ptr(),
                out.data_ptr(),
                cap,
                bounds.ctypes.data,
            )
            if m <= cap:
                break
            self._coords_cap = 2 * m
        if m == 0:
            return torch.empty((0, 3), dtype=torch.int64), None, None
        return out[:m].clone(), [int(v) for v in bounds[:3]], [int(v) for v in bounds[3:]]

    def _corner_table(self, ny: int, nz: int) -> torch.Tensor:
        """[8, 8] int64: linear offset of corner block k (bits x 4, y 2, z 1) of a box whose spill
        bits are b, or 0 (the low block again) where k is not within b."""
        key = ("corner_table", ny, nz)
        t = self._work.get(key)
        if t is None:
            tab = np.zeros((8, 8), np.int64)
            for b in range(8):
                for k in range(8):
                    if k & ~b == 0:
                        tab[b, k] = (k >> 2) * ny * nz + ((k >> 1) & 1) * nz + (k & 1)
            t = torch.as_tensor(tab, device=self.device)
            self._work = {k: v for k, v in self._work.items() if not (isinstance(k, tuple) and k[0] == "corner_table")}
            self._work[key] = t
        return t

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

        Leaves torch's thread settings alone unless the volume was made with ``serial_bookkeeping=True``.
        """
        nt = torch.get_num_threads() if self.device.type == "cpu" else 1
        if not (self.serial_bookkeeping and nt > 1):
            return self._integrate(depth_hw, K_33, cam_T_world_44, color_hw3, nt)
        # opt-in: the per-frame bookkeeping (many small ops) on one torch thread, the voxel update
        # on nt (torch's thread count is process-wide: changed for the call, then restored)
        torch.set_num_threads(1)
        try:
            return self._integrate(depth_hw, K_33, cam_T_world_44, color_hw3, nt)
        finally:
            torch.set_num_threads(nt)

    def _integrate(self, depth_hw, K_33, cam_T_world_44, color_hw3, nt: int) -> int:
        dev = self.device
        depth = torch.as_tensor(depth_hw, dtype=torch.float32, device=dev)
        H, W = depth.shape
        K64 = np.asarray(K_33, dtype=np.float64)
        cTw_np = np.asarray(cam_T_world_44, dtype=np.float64)
        R, t = cTw_np[:3, :3], cTw_np[:3, 3]
        wTc = np.eye(4)
        wTc[:3, :3], wTc[:3, 3] = R.T, -R.T @ t

        # Touched blocks from all valid depth points.
        rays = self._pixel_rays(K64, H, W)
        st = self._alloc_stride()
        # Depth map with a border of "no depth": a voxel projecting outside the image is clamped
        # onto the border instead of being masked.
        dpad = self._depth_pad(depth, st)
        S = dpad.shape[0]
        coords, gmin, gmax = self._touched_blocks(dpad, H, W, st, rays, wTc)
        if coords.shape[0] == 0:
            return 0
        slots = self._allocate(coords, gmin, gmax)
        colpad = None
        if color_hw3 is not None:
            self._ensure_color()
            colpad = self._padded("color", S, 0.0, (H, W), 3)
            colpad[1 : H + 1, 1 : W + 1] = torch.as_tensor(color_hw3, dtype=torch.float32, device=dev).reshape(H, W, 3)

        # Project every voxel of the touched blocks: P = K [R | t], voxel = block origin + offset.
        P64 = K64 @ cTw_np[:3, :]
        P = torch.as_tensor(P64.astype(np.float32), device=dev)  # [3, 4]
        Pr, Pt = P[:, :3], P[:, 3]
        base = (coords.to(torch.float32) * self.block_size) @ Pr.T + Pt  # [M, 3]
        if self._offsets_m is None:
            self._offsets_m = self.local_offsets * self.voxel_size
        off = (self._offsets_m @ Pr.T).T.contiguous()  # [3, n]
        # (the kernel indexes the depth map with int32)
        fn = _update_kernel() if dev.type == "cpu" and self.use_kernel and S * S < 2**31 else None
        if fn is not None:
            self._update_native(fn, slots, base, off, dpad, colpad, nt)
            return int(coords.shape[0])
        # Whether 0 < z < max_depth holds for all voxels (the usual case for z > 0; blocks often
        # straddle the max-depth cut) or needs a per-voxel mask: block z range plus the offsets'
        # z range (analytic, with a margin for float32 rounding; when in doubt: the mask).
        zr = base[:, 2].aminmax()
        zmin, zmax = float(zr.min), float(zr.max)
        oz = P64[2, :3] * (self.voxel_size * (self.res - 1))
        z_pos = zmin + float(np.minimum(oz, 0.0).sum()) > 1e-3  # usual: nothing behind the camera
        z_near = zmax + float(np.maximum(oz, 0.0).sum()) < self.max_depth - 1e-3
        M = coords.shape[0]
        step = self.chunk_blocks
        if nt > 1 and M * off.shape[1] >= self.parallel_voxels:
            if self.serial_bookkeeping:
                torch.set_num_threads(nt)  # (restored by integrate)
            step = max(step, self.parallel_chunk_blocks)
        dflat = dpad.view(-1)
        for i in range(0, M, step):
            j = min(i + step, M)
            touched = self._update_blocks(slots[i:j], base[i:j], off, dflat, colpad, z_pos, z_near, S)
            self.dirty.index_put_((slots[i:j],), touched, accumulate=True)
        return int(M)

    def _update_native(self, fn, slots, base, off, dpad, colpad, nt: int) -> None:
        """The official update of all voxels of blocks ``slots`` [M] with the C kernel (CPU)."""
        M, n = base.shape[0], off.shape[1]
        S = dpad.shape[0]
        slots, base = slots.contiguous(), base.contiguous()
        touched = torch.empty(M, dtype=torch.uint8)
        color = self.color if colpad is not None else None
        # the jobs hold raw pointers: keep every tensor alive with them
        keep = (self.tw, color, slots, base, off, dpad, colpad, touched)
        args = [
            self.tw.data_ptr(),
            None if color is None else color.data_ptr(),
            slots.data_ptr(),
            base.data_ptr(),
            off.data_ptr(),
            dpad.data_ptr(),
            None if colpad is None else colpad.data_ptr(),
            M,
            n,
            S,
            self.trunc,
            self.max_depth,
            float(np.float32(self.max_depth - 0.5)),
        ]
        k = max(1, min(nt, M)) if M * n >= self.kernel_parallel_voxels else 1
        run_parallel([lambda i=i, keep=keep: fn(*args, i, k, keep[-1].data_ptr()) for i in range(k)])
        self.dirty.index_put_((slots,), touched.bool(), accumulate=True)

    def _update_blocks(self, slots, base, off, dflat, colpad, z_pos: bool, z_near: bool, S: int) -> torch.Tensor:
        """Official update of all voxels of blocks ``slots`` [m]; returns which blocks changed [m].

        ``dflat``: the flattened [S, S] ``_depth_pad`` map; ``z_pos`` / ``z_near``: all voxels are
        known to have z > 0 / z < max_depth.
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
        # -1 and anything past the image land on the no-depth border of the square map
        uv.floor_().clamp_(-1.0, float(S - 2))
        # index into the padded map: (v + 1) S + (u + 1)
        if S * S >= _F32_EXACT:
            pixf = torch.add(uv[:, 0].double(), uv[:, 1].double(), alpha=S).add_(S + 1)
        else:
            pixf = torch.add(uv[:, 0], uv[:, 1], alpha=S, out=ws("b2", (m, n))).add_(S + 1)
        if not z_pos:
            pixf.mul_(zmask)  # z <= 0: pixel 0 (border) instead of a wild index
        pix = ws("pix", (m * n,), torch.int32)
        pix.copy_(pixf.view(-1))
        dv = torch.index_select(dflat, 0, pix, out=ws("b3", (m * n,))).view(m, n)
        # InfiniTAM-style confidence 1 - (d - 0.5) / (max_depth - 0.5), clamped to [0, 1], squared
        # (no depth: a huge negative d, conf 1, but sdf > -trunc fails; d >= max_depth: conf 0)
        cf = torch.sub(dv, 0.5, out=ws("b4", (m, n)))
        torch.addcdiv(self._scalar(1.0), cf, self._scalar(maxd - 0.5), value=-1.0, out=cf)
        cf.clamp_(0.0, 1.0).square_()
        sdf = dv.sub_(z)
        tsdf_new = torch.div(sdf, self.trunc, out=ws("b5", (m, n))).clamp_(-1.0, 1.0)
        msdf = torch.gt(sdf, -self.trunc, out=ws("b6", (m, n)))  # 0/1
        old = torch.index_select(self.tw, 0, slots, out=ws("old", (m, 2, n)))
        t_old, w_old = old[:, 0], old[:, 1]
        # rate 2 % where conf < w_old, else 5 %; lerp with a 0/1 weight picks one of them exactly.
        h = torch.lt(cf, w_old, out=b1)
        w_new = torch.lerp(self._const(0.05, m * n), self._const(0.02, m * n), h.view(-1), out=ws("b2", (m * n,)))
        w_new = w_new.view(m, n).mul_(cf).mul_(msdf)
        if zmask is not None:
            w_new.mul_(zmask)
        upd = torch.gt(w_new, 0.0, out=msdf)  # 0/1: updated voxels (w_new > 0 <=> all conditions hold)
        new = ws("new", (m, 2, n))
        w_sum = torch.add(w_old, w_new, out=new[:, 1])
        safe = torch.clamp(w_sum, min=_TINY, out=b1)
        val = torch.mul(t_old, w_old, out=sdf)
        val.add_(tsdf_new.mul_(w_new)).div_(safe)
        if colpad is not None:
            c_new = colpad.view(-1, 3).index_select(0, pix).view(m, n, 3)
            c_old = self.color.index_select(0, slots)
            a = (w_old / safe)[..., None]
            b = (w_new / safe)[..., None]
            self.color.index_copy_(0, slots, torch.lerp(c_old, c_old * a + c_new * b, upd[..., None]))
        torch.lerp(t_old, val, upd, out=new[:, 0])
        w_sum.clamp_(max=1.0)
        self.tw.index_copy_(0, slots, new)
        return w_new.amax(1) > 0

    def _scalar(self, value: float) -> torch.Tensor:
        """A cached 0-d float32 tensor (broadcast operand)."""
        key = ("scalar", value)
        t = self._work.get(key)
        if t is None:
            t = torch.tensor(value, dtype=torch.float32, device=self.device)
            self._work[key] = t
        return t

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
        """Flag every allocated block as changed (the next :meth:`pop_dirty` returns them all)."""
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
            raise UserError(f"block resolution {dump.tsdf.shape[1:]} does not match volume ({r},)*3")
        use_kernel = self.use_kernel
        self.__init__(
            self.voxel_size, self.trunc_voxels, self.max_depth, r, self.device, max(n, 1), self.serial_bookkeeping
        )
        self.use_kernel = use_kernel
        coords = torch.as_tensor(np.asarray(dump.block_coords, dtype=np.int64), device=self.device)
        slots = self._allocate(coords)
        self.tsdf[slots] = torch.as_tensor(dump.tsdf.reshape(n, -1), dtype=torch.float32, device=self.device)
        self.weight[slots] = torch.as_tensor(dump.weight.reshape(n, -1), dtype=torch.float32, device=self.device)
        if dump.color is not None:
            self._ensure_color()
            self.color[slots] = torch.as_tensor(dump.color.reshape(n, -1, 3), dtype=torch.float32, device=self.device)
        self.mark_all_dirty()
