"""TSDF fusion (sparse voxel blocks in PyTorch, or Open3D VoxelBlockGrid), meshing, point-cloud fusion.

``TSDFFuser(voxel_size=0.04, max_depth=3.0, backend="torch"|"open3d", device="cpu")`` (defaults from
:class:`FusionConfig`); ``.integrate(depth_hw, K_33, world_T_cam_44, color_hw3=None)`` (metres, K at
the depth resolution, camera-to-world pose); ``.extract_mesh(single_walled=True) -> trimesh.Trimesh``;
``.save(path)`` / ``TSDFFuser.load(path)``.

Names are resolved on first use, so that the command line can read :class:`FusionConfig` defaults
without importing torch.
"""

from __future__ import annotations

import importlib

from simplerecon.fusion.config import BACKENDS, FusionConfig

_LAZY = {
    "TSDFFuser": "simplerecon.fusion.fuser",
    "marching_cubes_volume": "simplerecon.fusion.meshing",
    "save_mesh_ply": "simplerecon.fusion.meshing",
    "write_ply": "simplerecon.fusion.meshing",
    "fuse_point_cloud": "simplerecon.fusion.pointcloud",
    "save_point_cloud_ply": "simplerecon.fusion.pointcloud",
    "voxel_downsample": "simplerecon.fusion.pointcloud",
}

__all__ = ["BACKENDS", "FusionConfig", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'simplerecon.fusion' has no attribute {name!r}")
