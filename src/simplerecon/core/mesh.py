"""Mesh utilities shared by the data generator, fusion and evaluation (world metres).

Meshes are ``trimesh.Trimesh``; vertices are kept exactly as stored (no merging or reordering).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import trimesh

from simplerecon.core.errors import ScanError, UserError
from simplerecon.core.geometry import invert_pose

__all__ = ["MeshLike", "load_mesh", "subdivide_mesh", "sample_surface", "observed_vertex_mask", "crop_to_observed"]

MeshLike = str | Path | trimesh.Trimesh


def load_mesh(mesh: MeshLike, what: str = "mesh", missing_ok: bool = False):
    """Read a mesh (PLY/OBJ/...) as a ``trimesh.Trimesh`` without any processing.

    Vertices are kept exactly as stored (``process=False``: no merging or reordering); a file
    holding only points gives a Trimesh with zero faces. ``trimesh.Trimesh`` input is returned as
    is. A missing file returns None if ``missing_ok`` else raises :class:`ScanError`; an
    unreadable one always raises :class:`ScanError` naming the file.
    """
    if isinstance(mesh, trimesh.Trimesh):
        return mesh
    if isinstance(mesh, trimesh.PointCloud):
        return trimesh.Trimesh(vertices=np.asarray(mesh.vertices), faces=np.zeros((0, 3), np.int64), process=False)
    path = Path(mesh)
    if not path.is_file():
        if missing_ok:
            return None
        raise ScanError(f"{path}: {what} not found")
    try:
        obj = trimesh.load(path, process=False)
    except Exception as e:
        raise ScanError(f"{path}: cannot read {what} ({type(e).__name__}: {e})") from None
    if isinstance(obj, trimesh.Scene):
        geoms = [g for g in obj.geometry.values() if isinstance(g, (trimesh.Trimesh, trimesh.PointCloud))]
        if not geoms:
            return trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), np.int64), process=False)
        obj = trimesh.util.concatenate([load_mesh(g) for g in geoms]) if len(geoms) > 1 else geoms[0]
    if isinstance(obj, trimesh.PointCloud):
        return load_mesh(obj)
    if not isinstance(obj, trimesh.Trimesh):
        raise ScanError(f"{path}: {what} is a {type(obj).__name__}, not a mesh or point cloud")
    return obj


def subdivide_mesh(mesh, max_edge: float, max_iter: int = 16):
    """``mesh`` with edges split until none is longer than ``max_edge`` metres (a copy).

    Vertex-based metrics use GT vertices as the GT points, so coarse triangles (a wall of two) must
    be split first. Vertex colours, if any, become per new face the colour of the parent face's
    first vertex.
    """
    v, f = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)
    v2, f2, parent = trimesh.remesh.subdivide_to_size(v, f, max_edge=max_edge, max_iter=max_iter, return_index=True)
    colours = None
    if getattr(mesh.visual, "kind", None) == "vertex":
        src = np.asarray(mesh.visual.vertex_colors)
        colours = np.zeros((len(v2), src.shape[1]), src.dtype)
        colours[f2.ravel()] = np.repeat(src[f[parent, 0]], 3, axis=0)
    return trimesh.Trimesh(v2, f2, vertex_colors=colours, process=False)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n_points: int, seed: int | Sequence[int] = 0) -> np.ndarray:
    """``n_points`` points [N, 3] uniformly distributed over a triangle surface (area-weighted).

    Triangles are drawn with probability proportional to area, barycentric coordinates with the
    square-root rule, all from ``numpy.random.default_rng(seed)`` (``seed``: an int, or a sequence
    of ints for independent streams): identical output for identical input. Degenerate triangles
    are never drawn. Returns [0, 3] if the total area is zero.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0 or n_points <= 0:
        return np.zeros((0, 3))
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    area[~np.isfinite(area)] = 0.0
    cdf = np.cumsum(area)
    total = cdf[-1]
    if not total > 0:
        return np.zeros((0, 3))
    rng = np.random.default_rng(seed)
    tri = np.searchsorted(cdf, rng.random(n_points) * total, side="right")
    tri = np.minimum(tri, len(f) - 1)
    r1 = np.sqrt(rng.random(n_points))
    r2 = rng.random(n_points)
    wa = 1.0 - r1
    wb = r1 * (1.0 - r2)
    wc = r1 * r2
    return wa[:, None] * a[tri] + wb[:, None] * b[tri] + wc[:, None] * c[tri]


def observed_vertex_mask(
    vertices_n3: np.ndarray,
    depths: Sequence[np.ndarray],
    Ks: Sequence[np.ndarray],
    world_T_cams: Sequence[np.ndarray],
    abs_tol: float = 0.03,
    rel_tol: float = 0.01,
) -> np.ndarray:
    """Which surface points some depth map saw: [N] bool.

    A point X (world metres) is observed by a camera if z > 0, its pixel floor(K X / z) is in the
    image, the depth d there is valid and |z - d| <= abs_tol + rel_tol * d (the point is *on* the
    observed surface, not behind or in front of it).

    Args:
        vertices_n3: world points [N, 3] (m).
        depths: per camera z-depth [H, W] (m; NaN / <= 0 invalid).
        Ks: per camera 3x3 (or 4x4) intrinsics at the depth resolution (pixel centres at +0.5).
        world_T_cams: per camera 4x4 camera -> world poses.
        abs_tol, rel_tol: depth agreement tolerance, metres and fraction of the depth.
    """
    if not (len(depths) == len(Ks) == len(world_T_cams)):
        raise UserError("depths, Ks and world_T_cams must have the same length")
    X = np.asarray(vertices_n3, dtype=np.float64).reshape(-1, 3)
    seen = np.zeros(len(X), dtype=bool)
    Xh = np.concatenate([X, np.ones((len(X), 1))], 1).astype(np.float32)
    for depth, K, T in zip(depths, Ks, world_T_cams):
        todo = np.flatnonzero(~seen)
        if len(todo) == 0:
            break
        T = np.asarray(T, dtype=np.float64)
        if not np.isfinite(T).all():  # a lost-tracking pose observes nothing
            continue
        d = np.asarray(depth, dtype=np.float32)
        H, W = d.shape
        P = (np.asarray(K, dtype=np.float64)[:3, :3] @ invert_pose(T)[:3]).astype(np.float32)
        cam = Xh[todo] @ P.T
        z = cam[:, 2]
        front = z > 1e-6
        zs = np.where(front, z, 1.0)
        u = np.floor(cam[:, 0] / zs)
        v = np.floor(cam[:, 1] / zs)
        inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        pix = (np.clip(v, 0, H - 1) * W + np.clip(u, 0, W - 1)).astype(np.int64)
        dp = d.reshape(-1)[pix]
        ok = inside & np.isfinite(dp) & (dp > 0)
        ok &= np.abs(z - np.where(ok, dp, 0)) <= abs_tol + rel_tol * np.where(ok, dp, 0)
        seen[todo[ok]] = True
    return seen


def crop_to_observed(
    mesh,
    depths: Sequence[np.ndarray],
    Ks: Sequence[np.ndarray],
    world_T_cams: Sequence[np.ndarray],
    max_edge: float | None = 0.05,
    abs_tol: float = 0.03,
    rel_tol: float = 0.01,
):
    """The part of a complete GT mesh that the depth maps observed (a ScanNet-like GT mesh).

    The mesh is first subdivided to edges of at most ``max_edge`` metres (None: as it is), then a
    face is kept when at least two of its vertices pass :func:`observed_vertex_mask`; unused
    vertices are dropped. Vertex colours are kept.

    Args:
        mesh: ``trimesh.Trimesh`` (world metres).
        depths, Ks, world_T_cams: the capture's GT depth maps, intrinsics and camera -> world poses.

    Returns:
        ``trimesh.Trimesh`` (possibly empty if nothing was observed).
    """
    if max_edge:
        mesh = subdivide_mesh(mesh, max_edge)
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    colours = np.asarray(mesh.visual.vertex_colors) if getattr(mesh.visual, "kind", None) == "vertex" else None
    seen = observed_vertex_mask(v, depths, Ks, world_T_cams, abs_tol=abs_tol, rel_tol=rel_tol)
    keep_f = seen[f].sum(1) >= 2
    f = f[keep_f]
    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    out = trimesh.Trimesh(v[used], remap[f], process=False, vertex_colors=None if colours is None else colours[used])
    return out
