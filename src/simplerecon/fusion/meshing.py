"""Meshing of TSDF volumes with scikit-image marching cubes, and binary PLY export.

Single-walled mode (the official scikit-image fork's ``single_mesh``) skips every cube that has a
corner on an unobserved voxel (weight 0, tsdf -1), so the zero crossing between observed free
space and never-seen space (the "back wall") produces no triangles. It is emulated with stock
scikit-image through the ``mask`` argument. The volume is tsdf > 0 in front of surfaces (free
space) and < 0 behind; vertex normals point out of the surface, towards free space.

Sparse volumes are meshed in *chunks* of ``chunk_blocks``³ voxel blocks (each with a one-voxel
overlap into its +x/+y/+z neighbours); chunk meshes are cached and only chunks whose voxels
changed since the last extraction are re-meshed, so an extraction during live fusion costs in
proportion to the region touched since the previous one.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Protocol

import numpy as np
import trimesh
from skimage import measure

from simplerecon.core.io import atomic_write_bytes
from simplerecon.fusion.blocks import decode_keys, encode_keys

__all__ = [
    "marching_cubes_volume",
    "cube_mask_observed",
    "BlockMesher",
    "write_ply",
    "save_mesh_ply",
]

_EMPTY = (
    np.zeros((0, 3), np.float32),
    np.zeros((0, 3), np.int64),
    np.zeros((0, 3), np.float32),
    None,
)


def cube_mask_observed(observed_xyz: np.ndarray) -> np.ndarray:
    """scikit-image ``mask`` that keeps only cubes whose 8 corners are all observed.

    ``observed_xyz`` is bool [X, Y, Z]. scikit-image's Lewiner loop tests ``mask`` at a cube's
    far corner (origin + (1, 1, 1)), so the cube with origin c is kept iff ``mask[c + 1]``.
    """
    o = observed_xyz
    ok = (
        o[:-1, :-1, :-1]
        & o[1:, :-1, :-1]
        & o[:-1, 1:, :-1]
        & o[:-1, :-1, 1:]
        & o[1:, 1:, :-1]
        & o[1:, :-1, 1:]
        & o[:-1, 1:, 1:]
        & o[1:, 1:, 1:]
    )
    mask = np.zeros(o.shape, dtype=bool)
    mask[1:, 1:, 1:] = ok
    return mask


def _interp_color(color_xyz3: np.ndarray, observed_xyz: np.ndarray, verts: np.ndarray) -> np.ndarray:
    """Trilinear colour at vertex positions (voxel units) using observed voxels only -> uint8 [V, 3]."""
    shape = np.array(color_xyz3.shape[:3])
    base = np.clip(np.floor(verts).astype(np.int64), 0, shape - 2)
    frac = verts - base
    acc = np.zeros((len(verts), 3), np.float64)
    wsum = np.zeros(len(verts), np.float64)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                ix, iy, iz = base[:, 0] + dx, base[:, 1] + dy, base[:, 2] + dz
                w = (
                    (frac[:, 0] if dx else 1 - frac[:, 0])
                    * (frac[:, 1] if dy else 1 - frac[:, 1])
                    * (frac[:, 2] if dz else 1 - frac[:, 2])
                )
                w = w * observed_xyz[ix, iy, iz]
                acc += w[:, None] * color_xyz3[ix, iy, iz]
                wsum += w
    out = acc / np.maximum(wsum, 1e-12)[:, None]
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def marching_cubes_volume(
    tsdf_xyz: np.ndarray,
    weight_xyz: np.ndarray,
    voxel_size: float,
    origin: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.0),
    single_walled: bool = True,
    color_xyz3: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Zero level set of a dense TSDF [X, Y, Z] (sample (i, j, k) at ``origin + (i, j, k) * voxel_size``).

    Unobserved voxels (weight <= 0) are treated as tsdf -1 (as the official dense fuser
    initialises them); with ``single_walled`` cubes touching them are skipped.

    Returns:
        vertices float32 [V, 3] (metres, world), faces int64 [F, 3], vertex normals float32
        [V, 3] (unit, towards free space), vertex colours uint8 [V, 3] or None.
    """
    tsdf = np.asarray(tsdf_xyz, dtype=np.float32)
    if tsdf.ndim != 3 or min(tsdf.shape) < 2:
        raise ValueError(f"TSDF volume must be 3-D with every side >= 2, got shape {tsdf.shape}")
    observed = np.asarray(weight_xyz) > 0
    vol = np.where(observed, np.clip(tsdf, -1.0, 1.0), np.float32(-1.0)).astype(np.float32)
    if not (vol.min() < 0.0 < vol.max()):
        return _EMPTY
    mask = cube_mask_observed(observed) if single_walled else None
    if mask is not None and not mask.any():
        return _EMPTY
    try:
        verts, faces, normals, _ = measure.marching_cubes(
            vol, level=0.0, mask=mask, allow_degenerate=False, gradient_direction="ascent"
        )
    except RuntimeError:  # "No surface found"
        return _EMPTY
    if len(faces) == 0:
        return _EMPTY
    colors = None
    if color_xyz3 is not None:
        colors = _interp_color(np.asarray(color_xyz3, np.float32), observed, verts)
    # skimage's normals (and, with "ascent", the winding) point towards tsdf < 0 (inside); flip
    # both so that they point out of the surface, towards free space (tsdf > 0).
    faces = faces[:, ::-1]
    normals = -normals
    verts_w = (verts * voxel_size + np.asarray(origin, np.float64)).astype(np.float32)
    return verts_w, faces.astype(np.int64), normals.astype(np.float32), colors


class SparseVolume(Protocol):
    """What :class:`BlockMesher` needs from a sparse TSDF backend."""

    voxel_size: float
    res: int

    def all_keys(self) -> np.ndarray: ...

    def pop_dirty(self) -> np.ndarray: ...

    def gather(self, coords_q3: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]: ...


class BlockMesher:
    """Incremental mesher over a sparse block volume with a per-chunk mesh cache.

    Args:
        volume: a sparse backend (``TorchTSDFVolume`` or ``Open3DTSDFVolume``).
        chunk_blocks: blocks per chunk edge (a chunk is meshed with one marching-cubes call).
    """

    def __init__(self, volume: SparseVolume, chunk_blocks: int = 4) -> None:
        self.volume = volume
        self.C = int(chunk_blocks)
        # Per mode (single_walled True/False): chunk key -> mesh parts, and keys of blocks changed
        # since that mode was last extracted.
        self._cache: dict[bool, dict[int, tuple]] = {True: {}, False: {}}
        all_keys = volume.all_keys()
        self._pending: dict[bool, np.ndarray] = {True: all_keys.copy(), False: all_keys.copy()}
        volume.pop_dirty()

    def reset(self) -> None:
        """Forget cached meshes (e.g. after the volume was replaced)."""
        all_keys = self.volume.all_keys()
        self._cache = {True: {}, False: {}}
        self._pending = {True: all_keys.copy(), False: all_keys.copy()}
        self.volume.pop_dirty()

    def _chunks_affected(self, block_keys: np.ndarray) -> np.ndarray:
        """Chunk coords [K, 3] whose meshing region contains any of the given blocks."""
        if len(block_keys) == 0:
            return np.zeros((0, 3), np.int64)
        b = decode_keys(block_keys)
        c = np.floor_divide(b, self.C)
        out = [c]
        at_low = (b - c * self.C) == 0  # first block of its chunk along an axis
        # A chunk's region reaches one voxel into its +x/+y/+z neighbours, so a change in a block
        # at the low side of a chunk also affects the neighbouring chunk(s) below.
        for e in [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, 0, 1), (0, 1, 1), (1, 1, 1)]:
            e = np.array(e)
            sel = np.all(at_low | (e == 0), axis=1)
            if sel.any():
                out.append(c[sel] - e)
        return decode_keys(np.unique(encode_keys(np.concatenate(out))))

    def _mesh_chunk(self, chunk: np.ndarray, single_walled: bool) -> tuple | None:
        C, r = self.C, self.volume.res
        rng = np.arange(C + 1)
        g = np.stack(np.meshgrid(rng, rng, rng, indexing="ij"), -1).reshape(-1, 3)
        coords = chunk[None] * C + g  # [(C+1)^3, 3]
        tsdf, weight, color = self.volume.gather(coords)
        if not (weight > 0).any():
            return None
        n = (C + 1) * r

        # [(C+1), (C+1), (C+1), r, r, r] -> [(C+1) r, ...]; crop to C*r + 1 samples per axis.
        def dense(a, extra=()):
            a = a.reshape((C + 1, C + 1, C + 1, r, r, r) + extra)
            perm = (0, 3, 1, 4, 2, 5) + tuple(range(6, 6 + len(extra)))
            a = a.transpose(perm).reshape((n, n, n) + extra)
            m = C * r + 1
            return a[:m, :m, :m]

        t, w = dense(tsdf), dense(weight)
        col = dense(color, (3,)) if color is not None else None
        origin = chunk * C * r * self.volume.voxel_size
        v, f, nrm, c = marching_cubes_volume(t, w, self.volume.voxel_size, origin, single_walled, col)
        if len(f) == 0:
            return None
        return v, f, nrm, c

    def extract(self, single_walled: bool = True, merge_vertices: bool = True) -> trimesh.Trimesh:
        """Mesh of the whole volume; re-meshes only chunks changed since this mode's last call."""
        dirty = self.volume.pop_dirty()
        for mode in (True, False):
            if len(dirty):
                self._pending[mode] = np.union1d(self._pending[mode], dirty)
        mode = bool(single_walled)
        cache = self._cache[mode]
        chunks = self._chunks_affected(self._pending[mode])
        for ch in chunks:
            key = int(encode_keys(ch[None])[0])
            part = self._mesh_chunk(ch, mode)
            if part is None:
                cache.pop(key, None)
            else:
                cache[key] = part
        self._pending[mode] = np.empty(0, np.int64)
        self.last_remeshed_chunks = len(chunks)
        return _concat_parts(list(cache.values()), merge_vertices)


def _concat_parts(parts: list[tuple], merge_vertices: bool) -> trimesh.Trimesh:
    if not parts:
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), process=False)
    verts, faces, normals, colors = [], [], [], []
    offset = 0
    has_color = all(p[3] is not None for p in parts)
    for v, f, n, c in parts:
        verts.append(v)
        faces.append(f + offset)
        normals.append(n)
        if has_color:
            colors.append(c)
        offset += len(v)
    V = np.concatenate(verts)
    F = np.concatenate(faces)
    N = np.concatenate(normals)
    if merge_vertices:
        # Chunks share vertices on their common faces; weld exactly-equal positions.
        uniq, inv = np.unique(V, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        F = inv[F]
        Nm = np.zeros((len(uniq), 3), np.float64)
        np.add.at(Nm, inv, N)
        Nm /= np.maximum(np.linalg.norm(Nm, axis=1, keepdims=True), 1e-12)
        C = None
        if has_color:
            C = np.zeros((len(uniq), 3), np.uint8)
            C[inv] = np.concatenate(colors)
        V, N = uniq, Nm.astype(np.float32)
    else:
        C = np.concatenate(colors) if has_color else None
    kwargs = {}
    if C is not None:
        kwargs["vertex_colors"] = np.concatenate([C, np.full((len(C), 1), 255, np.uint8)], 1)
    mesh = trimesh.Trimesh(V, F, vertex_normals=N, process=False, **kwargs)
    return mesh


def write_ply(
    path: str | os.PathLike,
    vertices: np.ndarray,
    faces: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    colors: np.ndarray | None = None,
) -> Path:
    """Write a binary little-endian PLY atomically (temp file in the same folder, then rename).

    Args:
        vertices: [V, 3] positions (metres), written as float32.
        faces: optional [F, 3] vertex indices (triangles); omitted for point clouds.
        normals: optional [V, 3] float normals.
        colors: optional [V, 3] (or [V, 4], alpha dropped) uint8 RGB.
    """
    V = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
        if len(normals) != len(V):
            raise ValueError(f"{len(normals)} normals for {len(V)} vertices")
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        colors = np.asarray(colors)
        if colors.ndim != 2 or colors.shape[1] not in (3, 4) or len(colors) != len(V):
            raise ValueError(f"colours must be [{len(V)}, 3] uint8, got {colors.shape}")
        colors = colors[:, :3].astype(np.uint8)
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vert = np.empty(len(V), dtype=fields)
    vert["x"], vert["y"], vert["z"] = V[:, 0], V[:, 1], V[:, 2]
    if normals is not None:
        vert["nx"], vert["ny"], vert["nz"] = normals[:, 0], normals[:, 1], normals[:, 2]
    if colors is not None:
        vert["red"], vert["green"], vert["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    type_names = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(V)}"]
    header += [f"property {type_names[t]} {n}" for n, t in fields]
    body = [vert.tobytes()]
    if faces is not None:
        Fa = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        if len(Fa) and (Fa.min() < 0 or Fa.max() >= len(V)):
            raise ValueError("face indices out of range")
        header += [f"element face {len(Fa)}", "property list uchar int vertex_indices"]
        face = np.empty(len(Fa), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        face["n"] = 3
        face["i"] = Fa
        body.append(face.tobytes())
    header.append("end_header")
    atomic_write_bytes(path, [("\n".join(header) + "\n").encode("ascii")] + body)
    return Path(path)


def save_mesh_ply(mesh: trimesh.Trimesh, path: str | os.PathLike) -> Path:
    """Write a trimesh mesh (with vertex normals and, if present, vertex colours) as binary PLY."""
    colors = None
    if mesh.visual.kind == "vertex":
        colors = np.asarray(mesh.visual.vertex_colors)[:, :3]
    normals = np.asarray(mesh.vertex_normals) if len(mesh.vertices) else None
    return write_ply(path, mesh.vertices, mesh.faces, normals, colors)


#: Mesh file formats written through trimesh next to ``mesh.ply``.
EXPORT_FORMATS = ("glb", "obj")


def up_to_y_transform(up: np.ndarray | None) -> np.ndarray:
    """4x4 rotation taking the world's ``up`` direction to +y (glTF's up); identity for None."""
    if up is None:
        return np.eye(4)
    u = np.asarray(up, np.float64)
    if not np.all(np.isfinite(u)) or np.linalg.norm(u) < 1e-9:
        return np.eye(4)
    return trimesh.geometry.align_vectors(u / np.linalg.norm(u), [0.0, 1.0, 0.0])


def mesh_bytes(mesh: trimesh.Trimesh, file_type: str, up: np.ndarray | None = None) -> bytes:
    """``mesh`` encoded as ``file_type`` ("glb" or "obj") by trimesh, with its vertex colours.

    GLB: the vertices stay in the scan's world frame (metres); the node carries the rotation that
    takes ``up`` to glTF's +y, so viewers (Blender, phones) show the room upright. OBJ: vertex
    colours as ``v x y z r g b``."""
    if file_type not in EXPORT_FORMATS:
        raise ValueError(f"unknown mesh format {file_type!r}; use one of {', '.join(EXPORT_FORMATS)}")
    if file_type == "glb":
        if not len(mesh.faces):
            return _empty_glb()
        scene = trimesh.Scene()
        scene.add_geometry(mesh, node_name="mesh", geom_name="mesh", transform=up_to_y_transform(up))
        return scene.export(file_type="glb")
    out = mesh.export(file_type="obj", include_color=True, include_normals=True)
    return out.encode("utf-8") if isinstance(out, str) else out


def _empty_glb() -> bytes:
    """A valid glTF 2.0 binary holding an empty scene (trimesh refuses to export one)."""
    doc = b'{"asset":{"version":"2.0","generator":"simplerecon"},"scene":0,"scenes":[{"nodes":[]}]}'
    doc += b" " * (-len(doc) % 4)
    header = np.array([0x46546C67, 2, 12 + 8 + len(doc)], "<u4").tobytes()
    return header + np.array([len(doc), 0x4E4F534A], "<u4").tobytes() + doc


def save_mesh(mesh: trimesh.Trimesh, path: str | os.PathLike, up: np.ndarray | None = None) -> Path:
    """Write ``mesh`` atomically in the format of ``path``'s suffix (.ply, .glb or .obj)."""
    kind = Path(path).suffix.lower().lstrip(".")
    if kind == "ply":
        return save_mesh_ply(mesh, path)
    return atomic_write_bytes(path, mesh_bytes(mesh, kind, up))
