"""TSDF fusion (sparse voxel blocks in PyTorch, or Open3D VoxelBlockGrid), meshing, point-cloud fusion.

``TSDFFuser(voxel_size=0.04, max_depth=3.0, backend="torch"|"open3d", device="cpu")``;
``.integrate(depth_hw, K_33, world_T_cam_44, color_hw3=None)`` (metres, K at the depth
resolution, camera-to-world pose); ``.extract_mesh(single_walled=True) -> trimesh.Trimesh``;
``.save(path)`` / ``TSDFFuser.load(path)``.
"""

from simplerecon.fusion.fuser import BACKENDS, TSDFFuser
from simplerecon.fusion.meshing import marching_cubes_volume, save_mesh_ply, write_ply
from simplerecon.fusion.pointcloud import fuse_point_cloud, save_point_cloud_ply, voxel_downsample

__all__ = [
    "TSDFFuser",
    "BACKENDS",
    "marching_cubes_volume",
    "save_mesh_ply",
    "write_ply",
    "fuse_point_cloud",
    "save_point_cloud_ply",
    "voxel_downsample",
]
