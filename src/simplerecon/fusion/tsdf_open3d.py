"""Open3D ``VoxelBlockGrid`` TSDF backend (CPU, or CUDA where the Open3D wheel has it).

Integration is Open3D's own (weights grow by 1 per observation, plain running average, no weight
cap; truncation and maximum depth as configured); meshing uses the same scikit-image mesher as the
torch backend (:mod:`simplerecon.fusion.meshing`) on the block values read back from the grid,
so single-walled mode and the output format are identical. Open3D samples the depth map at
``round(u)`` with pixel centres at integers; intrinsics are shifted by -0.5 px so that its
nearest pixel is the same as ours (centres at +0.5).
"""

from __future__ import annotations

import numpy as np

from simplerecon.core.errors import UserError
from simplerecon.fusion.blocks import BlockDump, encode_keys
from simplerecon.fusion.config import FusionConfig

__all__ = ["Open3DTSDFVolume", "open3d_cuda_available"]


def _o3d():
    try:
        import open3d as o3d  # lazy: optional extra [open3d]
        import open3d.core as o3c  # lazy: optional extra [open3d]
    except ImportError as e:  # pragma: no cover - installed with the [open3d] extra
        raise ImportError("the open3d backend needs the 'open3d' package (pip install 'simplerecon[open3d]')") from e
    return o3d, o3c


def open3d_cuda_available() -> bool:
    """Whether the installed Open3D wheel can use a CUDA device."""
    o3d, _ = _o3d()
    return bool(o3d.core.cuda.is_available())


class Open3DTSDFVolume:
    """Sparse TSDF on Open3D's tensor ``VoxelBlockGrid``; same methods as ``TorchTSDFVolume``.

    Args:
        voxel_size: voxel edge in metres.
        trunc_voxels: truncation in voxels.
        max_depth: depth beyond this (metres) is ignored.
        block_resolution: voxels per block edge.
        device: "cpu" or "cuda[:N]" (CUDA needs a CUDA build of Open3D).
        initial_blocks: initial hash-map capacity (Open3D grows it as needed).
    """

    def __init__(
        self,
        voxel_size: float = FusionConfig.voxel_size,
        trunc_voxels: float = FusionConfig.trunc_voxels,
        max_depth: float = FusionConfig.max_depth,
        block_resolution: int = FusionConfig.block_resolution,
        device: str = "cpu",
        initial_blocks: int = 10_000,
    ) -> None:
        o3d, o3c = _o3d()
        self._o3d, self._o3c = o3d, o3c
        self.voxel_size = float(voxel_size)
        self.trunc_voxels = float(trunc_voxels)
        self.max_depth = float(max_depth)
        self.res = int(block_resolution)
        dev = str(device).lower()
        if dev.startswith("cuda"):
            if not o3d.core.cuda.is_available():
                raise UserError("device 'cuda' requested for the open3d backend, but this Open3D build has no CUDA")
            idx = dev.split(":")[1] if ":" in dev else "0"
            self.o3d_device = o3c.Device(f"CUDA:{idx}")
        elif dev == "cpu":
            self.o3d_device = o3c.Device("CPU:0")
        else:
            raise UserError(f"unknown device {device!r} for the open3d backend (use 'cpu' or 'cuda')")
        self.device = dev
        self._initial_blocks = int(initial_blocks)
        self._has_color = False
        self._dirty: list[np.ndarray] = []
        self._make_grid()

    def _make_grid(self) -> None:
        o3d, o3c = self._o3d, self._o3c
        self.vbg = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=((1), (1), (3)),
            voxel_size=self.voxel_size,
            block_resolution=self.res,
            block_count=self._initial_blocks,
            device=self.o3d_device,
        )

    @property
    def n_blocks(self) -> int:
        """Allocated voxel blocks."""
        return int(self.vbg.hashmap().size())

    def memory_bytes(self) -> int:
        """Bytes of the voxel buffers (hash-map capacity × block size)."""
        cap = int(self.vbg.hashmap().capacity())
        return cap * self.res**3 * (1 + 1 + 3) * 4

    def integrate(
        self,
        depth_hw: np.ndarray,
        K_33: np.ndarray,
        cam_T_world_44: np.ndarray,
        color_hw3: np.ndarray | None = None,
    ) -> int:
        """Fuse one depth map (float32 [H, W] metres, <= 0 / non-finite ignored); see ``TorchTSDFVolume``."""
        o3d, o3c = self._o3d, self._o3c
        depth = np.nan_to_num(np.asarray(depth_hw, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        depth = np.ascontiguousarray(np.maximum(depth, 0.0))
        if not (depth > 0).any():
            return 0
        K = np.asarray(K_33, dtype=np.float64).copy()
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        Kt = o3c.Tensor(K, o3c.float64)
        Et = o3c.Tensor(np.ascontiguousarray(cam_T_world_44, dtype=np.float64), o3c.float64)
        dimg = o3d.t.geometry.Image(o3c.Tensor(depth, device=self.o3d_device))
        bc = self.vbg.compute_unique_block_coordinates(dimg, Kt, Et, 1.0, self.max_depth, self.trunc_voxels)
        if color_hw3 is not None:
            col = np.ascontiguousarray(np.asarray(color_hw3, dtype=np.float32) / 255.0)
            cimg = o3d.t.geometry.Image(o3c.Tensor(col, device=self.o3d_device))
            self.vbg.integrate(bc, dimg, cimg, Kt, Kt, Et, 1.0, self.max_depth, self.trunc_voxels)
            self._has_color = True
        else:
            self.vbg.integrate(bc, dimg, Kt, Et, 1.0, self.max_depth, self.trunc_voxels)
        coords = bc.cpu().numpy().astype(np.int64)
        if len(coords):
            self._dirty.append(encode_keys(coords))
        return len(coords)

    # ------------------------------------------------------------------ access
    def _keys_and_buf(self) -> tuple[np.ndarray, np.ndarray]:
        hm = self.vbg.hashmap()
        buf = hm.active_buf_indices().to(self._o3c.int64)
        coords = hm.key_tensor()[buf].cpu().numpy().astype(np.int64)
        return coords, buf.cpu().numpy()

    def all_keys(self) -> np.ndarray:
        """Sorted int64 keys of all allocated blocks."""
        coords, _ = self._keys_and_buf()
        return np.sort(encode_keys(coords)) if len(coords) else np.empty(0, np.int64)

    def pop_dirty(self) -> np.ndarray:
        """Keys (int64) of blocks changed since the last call; clears the flags."""
        if not self._dirty:
            return np.empty(0, np.int64)
        out = np.unique(np.concatenate(self._dirty))
        self._dirty = []
        return out

    def mark_all_dirty(self) -> None:
        """Flag every allocated block as changed."""
        self._dirty = [self.all_keys()]

    def _attr(self, name: str) -> np.ndarray:
        return self.vbg.attribute(name).cpu().numpy()

    def gather(self, coords_q3: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Values of blocks [Q, 3]: tsdf, weight [Q, r, r, r] ([x, y, z]), colour or None; missing = unobserved."""
        o3c = self._o3c
        r = self.res
        coords = np.ascontiguousarray(coords_q3, dtype=np.int32)
        Q = len(coords)
        buf, found = self.vbg.hashmap().find(o3c.Tensor(coords, device=self.o3d_device))
        buf = buf.cpu().numpy().astype(np.int64).reshape(-1)
        found = found.cpu().numpy().astype(bool).reshape(-1)
        tsdf = np.full((Q, r, r, r), -1.0, np.float32)
        weight = np.zeros((Q, r, r, r), np.float32)
        color = np.zeros((Q, r, r, r, 3), np.float32) if self._has_color else None
        if found.any():
            b = buf[found]
            # Open3D stores a block as [z, y, x, C]; ours is [x, y, z].
            t = self.vbg.attribute("tsdf")[self._o3c.Tensor(b)].cpu().numpy()[..., 0].transpose(0, 3, 2, 1)
            w = self.vbg.attribute("weight")[self._o3c.Tensor(b)].cpu().numpy()[..., 0].transpose(0, 3, 2, 1)
            tsdf[found] = np.where(w > 0, t, -1.0)
            weight[found] = w
            if color is not None:
                c = self.vbg.attribute("color")[self._o3c.Tensor(b)].cpu().numpy().transpose(0, 3, 2, 1, 4)
                color[found] = c
        return tsdf, weight, color

    def dump(self) -> BlockDump:
        """Backend-neutral copy of all allocated blocks."""
        coords, _ = self._keys_and_buf()
        t, w, c = self.gather(coords)
        return BlockDump(block_coords=coords, tsdf=t, weight=w, color=c)

    def load_dump(self, dump: BlockDump) -> None:
        """Replace the contents with ``dump`` (blocks must use this volume's resolution)."""
        o3c = self._o3c
        r = self.res
        if dump.tsdf.shape[1:] != (r, r, r):
            raise UserError(f"block resolution {dump.tsdf.shape[1:]} does not match volume ({r},)*3")
        self._initial_blocks = max(self._initial_blocks, 2 * len(dump.block_coords))
        self._make_grid()
        self._has_color = dump.color is not None
        n = len(dump.block_coords)
        if n:
            hm = self.vbg.hashmap()
            keys = o3c.Tensor(np.ascontiguousarray(dump.block_coords, dtype=np.int32), device=self.o3d_device)
            hm.activate(keys)
            buf, _ = hm.find(keys)
            buf = buf.to(o3c.int64)
            t = np.ascontiguousarray(np.asarray(dump.tsdf, np.float32).transpose(0, 3, 2, 1)[..., None])
            w = np.ascontiguousarray(np.asarray(dump.weight, np.float32).transpose(0, 3, 2, 1)[..., None])
            # Open3D keeps tsdf 0 in unobserved voxels; weight 0 marks them either way.
            t = np.where(w > 0, t, 0.0).astype(np.float32)
            self.vbg.attribute("tsdf")[buf] = o3c.Tensor(t, device=self.o3d_device)
            self.vbg.attribute("weight")[buf] = o3c.Tensor(w, device=self.o3d_device)
            if dump.color is not None:
                c = np.ascontiguousarray(np.asarray(dump.color, np.float32).transpose(0, 3, 2, 1, 4))
                self.vbg.attribute("color")[buf] = o3c.Tensor(c, device=self.o3d_device)
        self.mark_all_dirty()
