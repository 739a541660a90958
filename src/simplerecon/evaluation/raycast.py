"""Render z-depth of a triangle mesh into pinhole cameras with Open3D's ``RaycastingScene``.

One ray per pixel centre (u + 0.5, v + 0.5); poses are ``world_T_cam`` (camera -> world),
OpenCV axes, metres. Pixels whose ray misses the mesh are NaN.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MeshRaycaster"]


class MeshRaycaster:
    """Build the ray-casting acceleration structure of a mesh once, render many cameras.

    Args:
        mesh: ``trimesh.Trimesh`` (or anything with ``vertices`` [N, 3] and ``faces`` [M, 3]).
    """

    def __init__(self, mesh) -> None:
        import open3d as o3d  # lazy: open3d is an optional extra (simplerecon[open3d])

        verts = np.ascontiguousarray(np.asarray(mesh.vertices, dtype=np.float32))
        faces = np.ascontiguousarray(np.asarray(mesh.faces, dtype=np.uint32))
        self._scene = o3d.t.geometry.RaycastingScene()
        self.empty = len(faces) == 0
        if not self.empty:
            self._scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(faces))
        self._o3d = o3d

    def render_depth(self, K_33: np.ndarray, world_T_cam_44: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """Z-depth float32 [H, W] in metres (NaN = no hit) for an image of ``size`` = (width, height).

        ``K_33`` are the intrinsics at that resolution (pixels).
        """
        W, H = int(size[0]), int(size[1])
        if self.empty:
            return np.full((H, W), np.nan, dtype=np.float32)
        K = np.asarray(K_33, dtype=np.float64)[:3, :3]
        T = np.asarray(world_T_cam_44, dtype=np.float64)
        v, u = np.mgrid[0:H, 0:W]
        pix = np.stack([u.ravel() + 0.5, v.ravel() + 0.5, np.ones(H * W)], 0)
        dirs_c = np.linalg.solve(K, pix)  # z component 1 -> t_hit is z-depth
        dirs_w = (T[:3, :3] @ dirs_c).T
        rays = np.empty((H * W, 6), dtype=np.float32)
        rays[:, :3] = T[:3, 3]
        rays[:, 3:] = dirs_w
        ans = self._scene.cast_rays(self._o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy().astype(np.float32)
        t[~np.isfinite(t)] = np.nan
        return t.reshape(H, W)
