"""Offscreen mesh renders, headless: Open3D ``RaycastingScene`` ray casting + NumPy shading.

No GL context is needed, so this works on servers and in CI. Shading is Lambertian with a
head light plus a little ambient term; vertex colours are used when the mesh has them,
otherwise a neutral grey. Cameras follow the project conventions: ``world_T_cam`` is
camera-to-world, OpenCV axes (x right, y down, z forward), intrinsics in pixels with pixel
centres at +0.5.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import trimesh

from simplerecon.core.errors import UserError

__all__ = ["look_at", "orbit_cameras", "render_mesh", "render_mesh_views"]


def look_at(eye: Sequence[float], target: Sequence[float], up: Sequence[float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world pose [4, 4] of a camera at ``eye`` looking at ``target`` (metres, world frame).

    OpenCV axes: camera z points from eye to target, camera y points "down" i.e. against ``up``.
    """
    eye = np.asarray(eye, np.float64)
    z = np.asarray(target, np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:  # looking along up: pick any perpendicular
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def orbit_cameras(
    vertices_n3: np.ndarray,
    n_views: int = 4,
    size: tuple[int, int] = (320, 240),
    fov_deg: float = 60.0,
    elevation_deg: float = 35.0,
    up: Sequence[float] = (0.0, 0.0, 1.0),
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n_views`` cameras (K [3, 3], world_T_cam [4, 4]) orbiting the points' bounding box.

    Cameras sit at ``elevation_deg`` above the box centre (``up`` is the world's up axis; the
    synthetic and ScanNet scans use z up), at azimuths spread evenly over 360°, far enough that
    the bounding sphere fills the horizontal field of view ``fov_deg``. ``size`` = (width, height).
    """
    v = np.asarray(vertices_n3, np.float64)
    if len(v) == 0:
        raise UserError("cannot place cameras around an empty mesh")
    lo, hi = v.min(0), v.max(0)
    centre = (lo + hi) / 2
    radius = max(np.linalg.norm(hi - lo) / 2, 1e-3)
    w, h = size
    f = (w / 2) / np.tan(np.radians(fov_deg) / 2)
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    dist = radius / np.sin(np.radians(min(fov_deg, fov_deg * h / w)) / 2) * 1.05
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    # Horizontal basis perpendicular to up.
    a = np.cross(up, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 1e-6:
        a = np.cross(up, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    el = np.radians(elevation_deg)
    cams = []
    for i in range(n_views):
        az = 2 * np.pi * i / n_views + np.pi / 4
        d = np.cos(el) * (np.cos(az) * a + np.sin(az) * b) + np.sin(el) * up
        cams.append((K.copy(), look_at(centre + dist * d, centre, up)))
    return cams


def _cast(scene, rays_n6: np.ndarray, cull_back_faces: bool, max_layers: int = 8):
    """Cast rays; with ``cull_back_faces`` pass through triangles seen from behind (winding).

    Returns t (ray-length units, inf = miss) [N], primitive ids [N], barycentric uvs [N, 2]
    and unit face normals [N, 3].
    """
    import open3d as o3d  # lazy: the optional `open3d` extra, needed only for rendering

    n = len(rays_n6)
    t = np.full(n, np.inf, np.float64)
    prim = np.zeros(n, np.int64)
    bary = np.zeros((n, 2), np.float64)
    nrm = np.zeros((n, 3), np.float64)
    todo = np.arange(n)
    offset = np.zeros(n, np.float64)  # distance already travelled (ray units)
    rays = rays_n6.copy()
    for _ in range(max_layers if cull_back_faces else 1):
        ans = scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays[todo], np.float32)))
        th = ans["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(th)
        nh = ans["primitive_normals"].numpy().astype(np.float64)
        front = hit
        if cull_back_faces:
            front = hit & (np.sum(nh * rays[todo, 3:], axis=1) < 0)
        idx = todo[front]
        t[idx] = th[front] + offset[idx]
        prim[idx] = ans["primitive_ids"].numpy()[front]
        bary[idx] = ans["primitive_uvs"].numpy()[front]
        nrm[idx] = nh[front]
        back = hit & ~front
        if not back.any():
            break
        nxt = todo[back]
        step = th[back] + 1e-4 / np.linalg.norm(rays[nxt, 3:], axis=1)
        rays[nxt, :3] += rays[nxt, 3:] * step[:, None]
        offset[nxt] += step
        todo = nxt
    return t, prim, bary, nrm


def render_mesh(
    vertices_n3: np.ndarray,
    faces_f3: np.ndarray,
    K_33: np.ndarray,
    world_T_cam_44: np.ndarray,
    size: tuple[int, int],
    vertex_colors_n3: np.ndarray | None = None,
    background: tuple[int, int, int] = (255, 255, 255),
    return_depth: bool = False,
    cull_back_faces: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Render a triangle mesh from one pinhole camera.

    Args:
        vertices_n3: vertex positions [N, 3] (metres, world frame).
        faces_f3: triangle vertex indices [F, 3].
        K_33: intrinsics [3, 3] (pixels) for an image of ``size`` = (width, height).
        world_T_cam_44: camera-to-world pose [4, 4] (OpenCV axes).
        vertex_colors_n3: optional per-vertex colours [N, 3] (uint8 or float in [0, 1]).
        background: colour of pixels that hit nothing.
        return_depth: also return the rendered z-depth [H, W] (metres, NaN where empty).
        cull_back_faces: make triangles invisible from the side their winding faces away
            from (normal = (v1 − v0) × (v2 − v0)); used for "dollhouse" views of rooms.

    Returns:
        uint8 RGB image [H, W, 3], or (image, depth) with ``return_depth``.
    """
    import open3d as o3d  # lazy: the optional `open3d` extra, needed only for rendering

    w, h = int(size[0]), int(size[1])
    V = np.ascontiguousarray(vertices_n3, np.float32)
    Fc = np.ascontiguousarray(faces_f3, np.uint32)
    img = np.empty((h, w, 3), np.uint8)
    img[:] = background
    depth = np.full((h, w), np.nan, np.float32)
    if len(V) == 0 or len(Fc) == 0:
        return (img, depth) if return_depth else img

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V), o3d.core.Tensor(Fc))

    # Rays through pixel centres (u + 0.5, v + 0.5), in world coordinates.
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    pix = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3)
    dirs_cam = pix @ np.linalg.inv(np.asarray(K_33, np.float64)).T  # z = 1
    R = np.asarray(world_T_cam_44, np.float64)[:3, :3]
    origin = np.asarray(world_T_cam_44, np.float64)[:3, 3]
    dirs_w = dirs_cam @ R.T
    rays = np.concatenate([np.broadcast_to(origin, dirs_w.shape), dirs_w], 1)
    t, prim, bary, nrm = _cast(scene, rays, cull_back_faces)
    hit = np.isfinite(t)
    if not hit.any():
        return (img, depth) if return_depth else img
    t, prim, bary, nrm = t.reshape(h, w), prim[hit.reshape(-1)], bary[hit.reshape(-1)], nrm[hit.reshape(-1)]
    hit = hit.reshape(h, w)
    ray_dir = dirs_w[hit.reshape(-1)]
    ray_dir = ray_dir / np.linalg.norm(ray_dir, axis=1, keepdims=True)
    # Two-sided head-light Lambert: |n · view|.
    lambert = np.abs(np.sum(nrm * ray_dir, axis=1))
    shade = 0.25 + 0.75 * lambert
    if vertex_colors_n3 is not None and len(vertex_colors_n3) == len(V):
        vc = np.asarray(vertex_colors_n3)[:, :3].astype(np.float64)
        if vc.max() > 1.0:
            vc = vc / 255.0
        tri = Fc[prim].astype(np.int64)
        b1, b2 = bary[:, 0:1], bary[:, 1:2]
        base = vc[tri[:, 0]] * (1 - b1 - b2) + vc[tri[:, 1]] * b1 + vc[tri[:, 2]] * b2
    else:
        base = np.full((len(prim), 3), 0.8)
    col = np.clip(base * shade[:, None], 0, 1)
    img.reshape(-1, 3)[hit.reshape(-1)] = np.round(col * 255).astype(np.uint8)
    depth.reshape(-1)[hit.reshape(-1)] = t[hit]
    return (img, depth) if return_depth else img


def render_mesh_views(
    mesh: trimesh.Trimesh,
    n_views: int = 4,
    size: tuple[int, int] = (320, 240),
    up: Sequence[float] = (0.0, 0.0, 1.0),
    cameras: list[tuple[np.ndarray, np.ndarray]] | None = None,
    inside_point: Sequence[float] | None = None,
    elevation_deg: float = 35.0,
) -> list[np.ndarray]:
    """Render a ``trimesh.Trimesh`` from ``n_views`` :func:`orbit_cameras` (or the given cameras).

    Vertex colours are used when present. With ``inside_point`` (a point in free space seen by
    the capture, e.g. the mean camera centre, metres) the mesh is treated as a room seen from
    inside: faces are oriented towards that point by majority and back faces are culled, so
    outside views look into the room through its walls and ceiling ("dollhouse" view).
    Returns uint8 RGB images [H, W, 3] of ``size`` = (width, height).
    """
    V = np.asarray(mesh.vertices, np.float64)
    F = np.asarray(mesh.faces, np.int64)
    colors = None
    vis = getattr(mesh, "visual", None)
    if vis is not None and getattr(vis, "kind", None) == "vertex":
        colors = np.asarray(vis.vertex_colors)[:, :3]
    if len(V) == 0 or len(F) == 0:
        return [np.full((size[1], size[0], 3), 255, np.uint8) for _ in range(len(cameras or range(n_views)))]
    cull = inside_point is not None
    if cull:
        tri = V[F]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        towards = np.sum(fn * (np.asarray(inside_point, np.float64) - tri.mean(1)), axis=1)
        if np.sum(np.sign(towards) * np.linalg.norm(fn, axis=1)) < 0:
            F = F[:, ::-1]
    if cameras is None:
        cameras = orbit_cameras(V, n_views, size, up=up, elevation_deg=elevation_deg)
    return [render_mesh(V, F, K, T, size, colors, cull_back_faces=cull) for K, T in cameras]
