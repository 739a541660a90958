"""Analytic test scene for fusion: a box room with boxes inside, ray-cast exactly with Open3D.

A module of its own (not conftest) so that tests import it unambiguously when several test
folders with their own conftest.py are collected in one run.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """world_T_cam (camera->world, OpenCV axes: x right, y down, z forward)."""
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def room_mesh() -> trimesh.Trimesh:
    """3.2 x 2.8 x 2.4 m room (walls, floor, ceiling) with three boxes; normals irrelevant."""
    parts = [trimesh.creation.box(extents=(3.2, 2.8, 2.4))]
    parts[0].apply_translation((0.0, 0.0, 1.2))
    for ext, pos in [
        ((0.6, 0.5, 0.7), (0.9, 0.7, 0.35)),
        ((0.4, 0.8, 1.0), (-1.0, -0.6, 0.5)),
        ((0.5, 0.5, 0.4), (0.3, -0.9, 0.2)),
    ]:
        b = trimesh.creation.box(extents=ext)
        b.apply_translation(pos)
        parts.append(b)
    return trimesh.util.concatenate(parts)


def render_depth(mesh: trimesh.Trimesh, K: np.ndarray, world_T_cam: np.ndarray, W: int, H: int) -> np.ndarray:
    """Exact z-depth [H, W] (metres, NaN where no hit) with pixel centres at +0.5."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)), o3d.core.Tensor(np.asarray(mesh.faces, np.uint32))
    )
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d_cam /= np.linalg.norm(d_cam, axis=-1, keepdims=True)
    d_w = d_cam @ world_T_cam[:3, :3].T
    o = np.broadcast_to(world_T_cam[:3, 3], d_w.shape)
    rays = np.concatenate([o, d_w], -1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    depth = (t * d_cam[..., 2]).astype(np.float32)
    depth[~np.isfinite(depth)] = np.nan
    return depth


def make_scene(n_frames: int = 16, W: int = 128, H: int = 96, arc: float = 2 * np.pi):
    mesh = room_mesh()
    K = np.array([[0.9 * W, 0, W / 2], [0, 0.9 * W, H / 2], [0, 0, 1.0]])
    frames = []
    for i in range(n_frames):
        a = arc * i / n_frames
        eye = (0.35 * np.cos(a), 0.3 * np.sin(a), 1.3 + 0.1 * np.sin(3 * a))
        target = (eye[0] + np.cos(a + 0.6), eye[1] + np.sin(a + 0.6), 0.9)
        T = look_at(eye, target)
        depth = render_depth(mesh, K, T, W, H)
        frames.append((depth, K, T))
    return mesh, frames


def observed_points(frames, max_depth: float = 2.8, stride: int = 2) -> np.ndarray:
    """World points of the GT surface seen by the frames (the 'observed part')."""
    pts = []
    for depth, K, T in frames:
        H, W = depth.shape
        v, u = np.meshgrid(np.arange(0, H, stride) + 0.5, np.arange(0, W, stride) + 0.5, indexing="ij")
        d = depth[::stride, ::stride]
        ok = np.isfinite(d) & (d < max_depth)
        x = (u - K[0, 2]) / K[0, 0] * d
        y = (v - K[1, 2]) / K[1, 1] * d
        p = np.stack([x, y, d], -1)[ok]
        pts.append(p @ T[:3, :3].T + T[:3, 3])
    return np.concatenate(pts)
