"""``TSDFFuser``: the one fusion entry point (depth maps -> TSDF -> mesh), torch or Open3D backend."""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np
import torch
import trimesh

from simplerecon.core.errors import UserError
from simplerecon.core.geometry import invert_pose
from simplerecon.core.image import resize_nearest
from simplerecon.core.io import atomic_write_bytes
from simplerecon.fusion.blocks import BlockDump
from simplerecon.fusion.config import BACKENDS, FusionConfig
from simplerecon.fusion.meshing import BlockMesher, save_mesh_ply
from simplerecon.fusion.tsdf_open3d import Open3DTSDFVolume  # (imports open3d only when used)
from simplerecon.fusion.tsdf_torch import TorchTSDFVolume

__all__ = ["TSDFFuser", "BACKENDS"]

_FORMAT = "simplerecon-tsdf-v1"


_K_ROW = np.array([0.0, 0.0, 1.0])
_T_ROW = np.array([0.0, 0.0, 0.0, 1.0])
_EYE3 = np.eye(3)


def _close(a: np.ndarray, b: np.ndarray, atol: float = 1e-8, rtol: float = 1e-5) -> bool:
    """``np.allclose`` (NaN never close) without its overhead (~35 us a call; per frame)."""
    return bool((np.abs(a - b) <= atol + rtol * np.abs(b)).all())


def _to_numpy(x, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    try:
        return np.asarray(x)
    except Exception as e:
        raise ValueError(f"{name}: cannot be read as an array ({e})") from None


class TSDFFuser:
    """Fuse posed depth maps into a sparse TSDF and extract meshes; no scene bounds needed.

    Semantics (official SimpleRecon fusion): ``voxel_size`` (default
    4 cm), truncation ``trunc_voxels`` voxels (default 3 = 12 cm), depth beyond ``max_depth``
    (default 3 m) not fused, nearest depth sampling, InfiniTAM-style confidence weights (torch
    backend; Open3D uses its own unit weights).

    Args:
        voxel_size, max_depth, backend, trunc_voxels, block_resolution: see
            :class:`~simplerecon.fusion.config.FusionConfig` (the defaults come from there).
        device: "cpu", "cuda", "cuda:1", ...

    Raises :class:`~simplerecon.core.errors.UserError` (a ``ValueError``) for a bad setting.
    """

    @classmethod
    def from_config(cls, config: FusionConfig, device: str = "cpu") -> TSDFFuser:
        """A fuser with the settings of ``config``."""
        return cls(
            config.voxel_size, config.max_depth, config.backend, device, config.trunc_voxels, config.block_resolution
        )

    def __init__(
        self,
        voxel_size: float = FusionConfig.voxel_size,
        max_depth: float = FusionConfig.max_depth,
        backend: str = FusionConfig.backend,
        device: str = "cpu",
        trunc_voxels: float = FusionConfig.trunc_voxels,
        block_resolution: int = FusionConfig.block_resolution,
    ) -> None:
        cfg = FusionConfig(voxel_size, max_depth, trunc_voxels, backend, block_resolution).validate()
        self.config = cfg
        self.voxel_size = float(cfg.voxel_size)
        self.max_depth = float(cfg.max_depth)
        self.trunc_voxels = float(cfg.trunc_voxels)
        self.block_resolution = int(cfg.block_resolution)
        self.backend = cfg.backend
        self.device = str(device)
        self.n_frames = 0
        self._has_color = False
        if cfg.backend == "torch":
            try:
                dev = torch.device(device)
                if dev.type == "cuda" and not torch.cuda.is_available():
                    raise UserError("device 'cuda' requested but torch sees no CUDA GPU")
            except RuntimeError as e:
                raise UserError(f"invalid device {device!r}: {e}") from None
            self.volume = TorchTSDFVolume(
                self.voxel_size, self.trunc_voxels, self.max_depth, self.block_resolution, dev
            )
        else:
            self.volume = Open3DTSDFVolume(
                self.voxel_size, self.trunc_voxels, self.max_depth, self.block_resolution, device
            )
        self.mesher = BlockMesher(self.volume)

    # -------------------------------------------------------------- integration
    def _check_inputs(self, depth_hw, K_33, world_T_cam_44, color_hw3):
        if isinstance(depth_hw, torch.Tensor) and self.backend == "torch":
            depth = depth_hw.detach()
            if depth.dim() == 4 and depth.shape[:2] == (1, 1) or depth.dim() == 3 and depth.shape[0] == 1:
                depth = depth.reshape(depth.shape[-2:])
            if depth.dim() != 2:
                raise ValueError(f"depth must be a [H, W] map in metres, got shape {tuple(depth_hw.shape)}")
            depth = depth.to(torch.float32)
        else:
            depth = _to_numpy(depth_hw, "depth")
            if depth.ndim in (3, 4) and all(s == 1 for s in depth.shape[:-2]):
                depth = depth.reshape(depth.shape[-2:])
            if depth.ndim != 2:
                raise ValueError(f"depth must be a [H, W] map in metres, got shape {depth.shape}")
            if not np.issubdtype(depth.dtype, np.number):
                raise ValueError(f"depth must be numeric, got dtype {depth.dtype}")
            depth = depth.astype(np.float32, copy=False)
        H, W = depth.shape
        if H < 1 or W < 1:
            raise ValueError(f"depth map is empty, shape {tuple(depth.shape)}")
        K = _to_numpy(K_33, "K").astype(np.float64)
        if K.shape == (4, 4):
            K = K[:3, :3]
        if K.shape != (3, 3):
            raise ValueError(f"K must be 3x3 (or 4x4) intrinsics at the depth resolution, got shape {K.shape}")
        if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or not _close(K[2], _K_ROW):
            raise ValueError(
                f"K must be a finite pinhole matrix with fx, fy > 0 and last row (0, 0, 1), got {K.tolist()}"
            )
        T = _to_numpy(world_T_cam_44, "world_T_cam").astype(np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"world_T_cam must be a 4x4 camera-to-world pose, got shape {T.shape}")
        if not np.isfinite(T).all():
            raise ValueError("world_T_cam contains non-finite values (NaN/inf); the frame cannot be fused")
        R = T[:3, :3]
        if not _close(T[3], _T_ROW, atol=1e-6) or not _close(R @ R.T, _EYE3, atol=1e-3):
            raise ValueError("world_T_cam must be a rigid transform (orthonormal rotation, last row 0 0 0 1)")
        color = None
        if color_hw3 is not None:
            color = _to_numpy(color_hw3, "color")
            if color.ndim != 3 or color.shape[2] != 3:
                raise ValueError(f"color must be an RGB image [H, W, 3], got shape {color.shape}")
            if color.dtype == np.uint8:
                color = color.astype(np.float32)
            else:
                color = np.clip(color.astype(np.float32), 0.0, 1.0) * 255.0  # float colour in [0, 1]
            if color.shape[:2] != (H, W):
                color = resize_nearest(color, (W, H))
        return depth, K, T, color

    def integrate(self, depth_hw, K_33, world_T_cam_44, color_hw3=None) -> None:
        """Fuse one posed depth map.

        Args:
            depth_hw: [H, W] z-depth in metres (NumPy or torch; [1, H, W] / [1, 1, H, W] accepted);
                NaN, inf, 0 and negative values mean "no measurement".
            K_33: 3x3 (or 4x4) pinhole intrinsics at the depth map's resolution, pixel centres at
                (u + 0.5, v + 0.5) as in :mod:`simplerecon.core.geometry`.
            world_T_cam_44: 4x4 camera-to-world pose (X_w = world_T_cam @ X_c), OpenCV axes.
            color_hw3: optional RGB image, uint8 0..255 or float 0..1, [H', W', 3]; resized
                (nearest) to the depth resolution if needed.

        Raises:
            ValueError: wrong shapes, non-finite pose or intrinsics.
        """
        depth, K, T, color = self._check_inputs(depth_hw, K_33, world_T_cam_44, color_hw3)
        cam_T_world = invert_pose(T)
        if color is not None:
            self._has_color = True
        self.volume.integrate(depth, K, cam_T_world, color)
        self.n_frames += 1

    # ------------------------------------------------------------------ meshing
    def extract_mesh(self, single_walled: bool = True, merge_vertices: bool = True) -> trimesh.Trimesh:
        """Triangle mesh of the zero level set (metres, world frame) as ``trimesh.Trimesh``.

        ``single_walled`` skips cubes touching unobserved voxels (no back walls). Vertex normals
        point towards free space; vertex colours are set when colour was fused. Only the chunks
        changed since the previous extraction are re-meshed.
        """
        return self.mesher.extract(single_walled=single_walled, merge_vertices=merge_vertices)

    def save_mesh(self, path: str | os.PathLike, single_walled: bool = True) -> Path:
        """Extract and write the mesh as binary PLY (atomically)."""
        return save_mesh_ply(self.extract_mesh(single_walled), path)

    @property
    def n_blocks(self) -> int:
        """Allocated voxel blocks."""
        return int(self.volume.n_blocks)

    def memory_bytes(self) -> int:
        """Bytes held by the backend's voxel storage."""
        return int(self.volume.memory_bytes())

    # --------------------------------------------------------------- save/load
    def save(self, path: str | os.PathLike) -> Path:
        """Write the TSDF (all blocks, weights, colour) to a ``.npz`` file, atomically.

        The file is backend-neutral: it can be loaded into either backend.
        """
        dump = self.volume.dump()
        meta = {
            "format": _FORMAT,
            "voxel_size": self.voxel_size,
            "max_depth": self.max_depth,
            "trunc_voxels": self.trunc_voxels,
            "block_resolution": self.block_resolution,
            "backend": self.backend,
            "n_frames": self.n_frames,
        }
        arrays = {
            "meta": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
            "block_coords": dump.block_coords.astype(np.int64),
            "tsdf": dump.tsdf.astype(np.float32),
            "weight": dump.weight.astype(np.float32),
        }
        if dump.color is not None:
            arrays["color"] = dump.color.astype(np.float32)
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        path = Path(path)
        atomic_write_bytes(path, buf.getvalue())
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, backend: str | None = None, device: str = "cpu") -> TSDFFuser:
        """Read a TSDF written by :meth:`save` (``backend`` None: the one it was saved from)."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(bytes(z["meta"]).decode())
                if meta.get("format") != _FORMAT:
                    raise ValueError(f"unknown format {meta.get('format')!r}")
                dump = BlockDump(
                    block_coords=z["block_coords"],
                    tsdf=z["tsdf"],
                    weight=z["weight"],
                    color=z["color"] if "color" in z.files else None,
                )
        except FileNotFoundError:
            raise ValueError(f"{path}: TSDF file not found") from None
        except Exception as e:
            raise ValueError(f"{path}: not a simplerecon TSDF file ({type(e).__name__}: {e})") from None
        r = int(meta["block_resolution"])
        n = len(dump.block_coords)
        if dump.block_coords.shape != (n, 3) or dump.tsdf.shape != (n, r, r, r) or dump.weight.shape != (n, r, r, r):
            raise ValueError(f"{path}: TSDF arrays have inconsistent shapes")
        fuser = cls(
            voxel_size=meta["voxel_size"],
            max_depth=meta["max_depth"],
            backend=backend or meta["backend"],
            device=device,
            trunc_voxels=meta["trunc_voxels"],
            block_resolution=r,
        )
        fuser.volume.load_dump(dump)
        fuser.mesher.reset()
        fuser.n_frames = int(meta.get("n_frames", 0))
        fuser._has_color = dump.color is not None
        return fuser
