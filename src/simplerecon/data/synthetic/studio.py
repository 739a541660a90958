"""A second, independent synthetic scene generator ("studio" style), for validation only.

It shares nothing with the main generator (``room``/``render``/``textures``/``trajectory``) except
the ScanNetv2 file writers of :mod:`simplerecon.data.synthetic.writer`, so a depth model trained on
the main generator can be checked for generalisation to another scene style and renderer.

Scene: an L-shaped open-plan studio (4-10 m per side) with a ceiling sloping 2.5-4 m along x,
ceiling beams, columns, pedestals carrying spheres / tori / cones, shelving, step blocks, thin lamp
poles, a cloth-like draped heightfield and scattered small objects, placed without overlap. Look:
procedural tiles (value-noise fBm, Voronoi cells, stripes, jittered checker tiles, marble, concrete
speckle) and ``skimage.data`` photographs, looked up triplanar in world space at physical scale;
Blinn-Phong shading with per-material gloss, a directional sun (shadowed by the objects only), 1-3
point lights with soft ray-cast shadows and an ambient term; then auto exposure, vignetting, a
filmic tone curve, gamma, shot/read noise and JPEG. Rendering is by Open3D ray casting, so depth is
exact z-depth at pixel centres.

Axes: world z-up, metres; cameras are OpenCV (x right, y down, z forward); poses are
``world_T_cam`` (camera -> world).
"""

from __future__ import annotations

import argparse
import colorsys
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh
from PIL import Image
from scipy.interpolate import CubicSpline

from simplerecon.core.errors import UserError
from simplerecon.core.io import atomic_write_bytes
from simplerecon.core.mesh import crop_to_observed
from simplerecon.data.synthetic.writer import write_frame, write_intrinsics, write_mesh, write_metadata

__all__ = ["generate_studio_scan", "studio_name", "main"]

TILE = 256  # texture tile side (texels)
PHOTOS = (  # skimage.data images used as textures (never stereo_motorcycle: a validation image)
    "astronaut", "brick", "camera", "chelsea", "coffee", "coins", "grass", "gravel",
    "rocket", "moon", "page", "text", "clock", "hubble_deep_field", "immunohistochemistry",
    "colorwheel", "cell",
)  # fmt: skip
INVALID = np.uint32(0xFFFFFFFF)


def studio_name(seed: int) -> str:
    """Folder name of the studio scene generated from ``seed``: ``studio_XXXXX``."""
    return f"studio_{int(seed):05d}"


# ----------------------------------------------------------------------------- textures


def _periodic_noise(rng: np.random.Generator, octaves: int = 5, base: int = 4) -> np.ndarray:
    """Periodic value-noise fBm tile [TILE, TILE] in about [0, 1] (smoothstep-interpolated grids)."""
    out = np.zeros((TILE, TILE), np.float64)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        g = base * 2**o
        grid = rng.random((g, g))
        x = np.arange(TILE) * g / TILE
        i0 = np.floor(x).astype(int)
        f = x - i0
        f = f * f * (3 - 2 * f)
        i1 = (i0 + 1) % g
        rows = grid[i0] * (1 - f)[:, None] + grid[i1] * f[:, None]  # [TILE, g]
        layer = rows[:, i0] * (1 - f)[None, :] + rows[:, i1] * f[None, :]
        out += amp * layer
        total += amp
        amp *= 0.5
    return out / total


def _voronoi(rng: np.random.Generator, n_cells: int) -> tuple[np.ndarray, np.ndarray]:
    """Periodic Voronoi: (cell index [TILE, TILE], edge distance F2 - F1 [TILE, TILE] in tile units)."""
    pts = rng.random((n_cells, 2))
    yy, xx = np.mgrid[0:TILE, 0:TILE] / TILE
    d = []
    for p in pts:
        dx = np.abs(xx - p[0])
        dy = np.abs(yy - p[1])
        dx = np.minimum(dx, 1 - dx)
        dy = np.minimum(dy, 1 - dy)
        d.append(np.hypot(dx, dy))
    d = np.stack(d)  # [n, TILE, TILE]
    order = np.argsort(d, axis=0)
    f1 = np.take_along_axis(d, order[:1], 0)[0]
    f2 = np.take_along_axis(d, order[1:2], 0)[0]
    return order[0], f2 - f1


def _colour(rng: np.random.Generator, sat: tuple[float, float] = (0.1, 0.6), val=(0.3, 0.9)) -> np.ndarray:
    """A random linear-ish RGB colour [3] from HSV ranges."""
    h, s, v = float(rng.uniform()), float(rng.uniform(*sat)), float(rng.uniform(*val))
    return np.asarray(colorsys.hsv_to_rgb(h, s, v), np.float64)


def _procedural_tile(rng: np.random.Generator, kind: str) -> np.ndarray:
    """One periodic procedural texture tile [TILE, TILE, 3], linear RGB in [0, 1]."""
    c0, c1 = _colour(rng), _colour(rng)
    u = np.arange(TILE) / TILE
    if kind == "noise":
        t = _periodic_noise(rng, 6, int(rng.integers(2, 6)))
    elif kind == "voronoi":
        cell, edge = _voronoi(rng, int(rng.integers(8, 24)))
        shade = rng.uniform(0.4, 1.0, cell.max() + 1)[cell]
        t = shade * np.clip(edge * rng.uniform(25, 60), 0, 1)
    elif kind == "stripes":
        k = int(rng.integers(3, 16))
        t = 0.5 + 0.5 * np.sign(np.sin(2 * np.pi * k * u))[None, :] * np.ones((TILE, 1))
        t = 0.8 * t + 0.2 * _periodic_noise(rng, 4, 8)
    elif kind == "checker":
        k = int(rng.integers(2, 9))
        ij = (np.floor(u * k).astype(int)[:, None] + np.floor(u * k).astype(int)[None, :]) % 2
        jitter = rng.uniform(0.75, 1.0, (k, k))[np.floor(u * k).astype(int)][:, np.floor(u * k).astype(int)]
        grout = np.minimum((u * k) % 1, 1 - (u * k) % 1) < 0.03
        t = np.where(grout[:, None] | grout[None, :], 0.05, (0.25 + 0.75 * ij) * jitter)
    elif kind == "marble":
        turb = _periodic_noise(rng, 6, 4)
        k = int(rng.integers(1, 4))
        t = np.abs(np.sin(2 * np.pi * (k * (u[None, :] + u[:, None]) + 3.0 * turb))) ** 0.4
    else:  # concrete speckle
        t = 0.6 + 0.25 * _periodic_noise(rng, 6, 8)
        specks = rng.random((TILE, TILE))
        t = np.where(specks < 0.02, 0.2, np.where(specks > 0.985, 1.0, t))
    t = (t - t.min()) / max(t.max() - t.min(), 1e-6)
    return (c0[None, None] * (1 - t[..., None]) + c1[None, None] * t[..., None]).astype(np.float32)


def _photo_tile(name: str, rng: np.random.Generator) -> np.ndarray:
    """A ``skimage.data`` photograph as a tile [TILE, TILE, 3], linear RGB (grey ones are tinted)."""
    import skimage.data  # lazy: skimage is slow to import and only needed when generating

    if name == "stereo_motorcycle":
        raise UserError("stereo_motorcycle is reserved for validation elsewhere")
    img = np.asarray(getattr(skimage.data, name)())
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    if img.ndim == 2:
        img = (img[..., None] * (0.5 + 0.5 * _colour(rng, (0.0, 0.4), (0.8, 1.0)))).astype(np.uint8)
    img = np.asarray(Image.fromarray(np.ascontiguousarray(img[..., :3])).resize((TILE, TILE), Image.BOX))
    return ((img.astype(np.float32) / 255.0) ** 2.2).astype(np.float32)


@dataclass
class _Materials:
    """Per material m: texture tile, world-space triplanar mapping and Blinn-Phong gloss."""

    tiles: list = field(default_factory=list)  # [TILE, TILE, 3] linear RGB
    origin: list = field(default_factory=list)  # [3] metres
    scale: list = field(default_factory=list)  # [3] metres per tile along world x, y, z
    ks: list = field(default_factory=list)  # specular strength
    shininess: list = field(default_factory=list)  # Blinn exponent

    def add(self, tile, scale, ks=0.04, shininess=8.0, origin=(0.0, 0.0, 0.0)) -> int:
        """Append a material; returns its id."""
        self.tiles.append(tile)
        self.scale.append(np.broadcast_to(np.asarray(scale, np.float64), (3,)).copy())
        self.origin.append(np.asarray(origin, np.float64))
        self.ks.append(float(ks))
        self.shininess.append(float(shininess))
        return len(self.tiles) - 1


def _material_pool(rng: np.random.Generator, mats: _Materials) -> dict[str, list[int]]:
    """Shell and object materials of a scene; returns material ids by role."""
    kinds = ["noise", "voronoi", "stripes", "checker", "marble", "concrete"]
    pool: dict[str, list[int]] = {"floor": [], "wall": [], "ceiling": [], "object": [], "glossy": []}
    pool["floor"].append(mats.add(_procedural_tile(rng, str(rng.choice(["checker", "concrete", "voronoi"]))),
                                  rng.uniform(0.8, 2.0), ks=rng.uniform(0.05, 0.3), shininess=rng.uniform(10, 60)))  # fmt: skip
    pool["wall"].append(mats.add(_procedural_tile(rng, str(rng.choice(["noise", "concrete", "stripes"]))),
                                 rng.uniform(0.8, 2.5)))  # fmt: skip
    pool["ceiling"].append(mats.add(_procedural_tile(rng, "noise"), rng.uniform(1.0, 3.0)))
    for _ in range(6):
        pool["object"].append(mats.add(_procedural_tile(rng, str(rng.choice(kinds))), rng.uniform(0.15, 0.8),
                                       ks=rng.uniform(0.0, 0.1), shininess=rng.uniform(4, 20)))  # fmt: skip
    for _ in range(4):
        pool["glossy"].append(mats.add(_procedural_tile(rng, str(rng.choice(["marble", "noise", "stripes"]))),
                                       rng.uniform(0.2, 0.7), ks=rng.uniform(0.3, 0.8), shininess=rng.uniform(40, 200)))  # fmt: skip
    for name in rng.choice(PHOTOS, size=3, replace=False):
        pool["object"].append(mats.add(_photo_tile(str(name), rng), rng.uniform(0.3, 1.0), ks=0.05, shininess=16))
    return pool


# ----------------------------------------------------------------------------- geometry


@dataclass
class _Layout:
    """L-shaped floor plan: rect A = [0, wx] × [0, da], rect B = [0, wb] × [da, dy]; ceiling z = h0 + slope·x."""

    wx: float
    dy: float
    wb: float
    da: float
    h0: float
    h1: float

    def ceiling(self, x):
        """Ceiling height (metres) at world x."""
        return self.h0 + (self.h1 - self.h0) * np.asarray(x) / self.wx

    def inside(self, x, y, margin: float = 0.0) -> bool:
        """True if (x, y) is at least ``margin`` metres inside the floor plan's outer walls."""
        in_a = margin <= x <= self.wx - margin and margin <= y <= self.da - margin
        in_b = margin <= x <= self.wb - margin and margin <= y <= self.dy - margin
        return bool(in_a or in_b)


@dataclass
class _Parts:
    """Collected meshes with per-mesh material id, smooth-normal flag and object/shell flag."""

    meshes: list = field(default_factory=list)
    mats: list = field(default_factory=list)
    smooth: list = field(default_factory=list)
    is_object: list = field(default_factory=list)

    def add(self, mesh: trimesh.Trimesh, mat: int, smooth: bool = False, is_object: bool = True) -> None:
        """Append one mesh."""
        self.meshes.append(mesh)
        self.mats.append(mat)
        self.smooth.append(smooth)
        self.is_object.append(is_object)


def _at(x: float, y: float, z: float, yaw: float = 0.0) -> np.ndarray:
    """4×4 transform: rotation ``yaw`` (radians) about z, then translation (metres)."""
    T = trimesh.transformations.rotation_matrix(yaw, (0, 0, 1))
    T[:3, 3] = (x, y, z)
    return T


def _box(ext, x, y, z, yaw=0.0) -> trimesh.Trimesh:
    """Box of extents ``ext`` (metres) whose bottom centre is at (x, y, z)."""
    return trimesh.creation.box(extents=ext, transform=_at(x, y, z + ext[2] / 2, yaw))


def _shell(lay: _Layout, parts: _Parts, pool: dict, rng: np.random.Generator) -> None:
    """Floor, walls, sloped ceiling and ceiling beams of the L-shaped space."""
    poly = [(0, 0), (lay.wx, 0), (lay.wx, lay.da), (lay.wb, lay.da), (lay.wb, lay.dy), (0, lay.dy)]
    rects = [(0, 0, lay.wx, lay.da), (0, lay.da, lay.wb, lay.dy)]
    for z_of, mat in ((lambda x: 0.0 * x, pool["floor"][0]), (lay.ceiling, pool["ceiling"][0])):
        for x0, y0, x1, y1 in rects:
            v = np.array([[x0, y0, z_of(x0)], [x1, y0, z_of(x1)], [x1, y1, z_of(x1)], [x0, y1, z_of(x0)]])
            parts.add(trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False), mat, is_object=False)
    for (ax, ay), (bx, by) in zip(poly, poly[1:] + poly[:1], strict=True):
        v = np.array([[ax, ay, 0], [bx, by, 0], [bx, by, lay.ceiling(bx)], [ax, ay, lay.ceiling(ax)]], float)
        parts.add(trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False), pool["wall"][0], is_object=False)
    beam_mat = int(rng.choice(pool["object"][:6]))
    for x in np.arange(rng.uniform(0.8, 1.5), lay.wx - 0.3, rng.uniform(1.2, 2.2)):
        y1 = lay.dy if x < lay.wb else lay.da
        depth = rng.uniform(0.15, 0.3)
        top = float(lay.ceiling(x + 0.1)) + 0.05
        parts.add(_box((0.18, y1, depth + 0.05), x, y1 / 2, top - depth - 0.05), beam_mat, is_object=False)


def _pedestal(parts, pool, rng, x, y, r):
    """A box pedestal carrying a sphere, torus, cone or cylinder."""
    h = rng.uniform(0.6, 1.1)
    w = 1.2 * r
    parts.add(_box((w, w, h), x, y, 0, rng.uniform(0, np.pi)), int(rng.choice(pool["object"])))
    kind, g = rng.integers(0, 4), int(rng.choice(pool["glossy"]))
    s = rng.uniform(0.12, 0.3)
    if kind == 0:
        m = trimesh.creation.icosphere(subdivisions=3, radius=s)
        m.apply_translation((x, y, h + s))
    elif kind == 1:
        m = trimesh.creation.torus(major_radius=s, minor_radius=s * 0.35, major_sections=40, minor_sections=16)
        m.apply_transform(_at(x, y, h + s + 0.02) @ trimesh.transformations.rotation_matrix(np.pi / 2, (1, 0, 0)))
    elif kind == 2:
        m = trimesh.creation.cone(radius=s, height=2 * s, sections=32, transform=_at(x, y, h))
    else:
        m = trimesh.creation.cylinder(radius=s * 0.6, height=2 * s, sections=32, transform=_at(x, y, h + s))
    parts.add(m, g, smooth=kind in (0, 1))


def _shelving(parts, pool, rng, x, y, r, lay):
    """An open shelf (two sides, back, 3-5 boards) with small objects on the boards."""
    w, d, h = 1.6 * r, rng.uniform(0.3, 0.45), rng.uniform(1.2, min(2.2, float(lay.ceiling(x)) - 0.3))
    yaw, mat = rng.uniform(0, np.pi), int(rng.choice(pool["object"]))
    R = _at(x, y, 0, yaw)
    pieces = [_box((0.03, d, h), -w / 2, 0, 0), _box((0.03, d, h), w / 2, 0, 0), _box((w, 0.02, h), 0, d / 2, 0)]
    n = int(rng.integers(3, 6))
    for k in range(n):
        z = 0.1 + k * (h - 0.15) / (n - 1)
        pieces.append(_box((w, d, 0.025), 0, 0, z))
        for _ in range(int(rng.integers(0, 3))):
            s = rng.uniform(0.04, 0.1)
            px = rng.uniform(-w / 2 + 0.1, w / 2 - 0.1)
            obj = trimesh.creation.icosphere(2, s) if rng.random() < 0.5 else _box((s, s, 2 * s), 0, 0, -s)
            obj.apply_translation((px, rng.uniform(-0.05, 0.05), z + 0.025 + s))
            parts.add(obj.apply_transform(R), int(rng.choice(pool["glossy"] + pool["object"])))
    for p in pieces:
        parts.add(p.apply_transform(R), mat)


def _steps(parts, pool, rng, x, y, r):
    """A free-standing block of 3-5 steps."""
    n, mat, yaw = int(rng.integers(3, 6)), int(rng.choice(pool["object"])), rng.uniform(0, np.pi)
    w, run, rise = 1.2 * r, 1.4 * r / n, rng.uniform(0.12, 0.2)
    for k in range(n):
        parts.add(_box((w, run * (n - k), rise), 0, run * k / 2, k * rise).apply_transform(_at(x, y, 0, yaw)), mat)


def _cloth(parts, pool, rng, x, y, r):
    """A cloth-like heightfield draped over an invisible block: flat top, wrinkled falling sides."""
    top, half = rng.uniform(0.5, 0.9), 0.55 * r
    n = 40
    g = np.linspace(-r, r, n)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    out = np.maximum(np.maximum(np.abs(gx), np.abs(gy)) - half, 0) / (r - half)
    wr = 0.02 * np.sin(gx * rng.uniform(15, 30) + rng.uniform(0, 6)) * np.cos(gy * rng.uniform(15, 30))
    z = top - (top - 0.03) * np.clip(out, 0, 1) ** 0.7 + wr * (0.3 + out)
    v = np.stack([gx.ravel() + x, gy.ravel() + y, z.ravel()], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    parts.add(trimesh.Trimesh(v, f, process=False), int(rng.choice(pool["object"])), smooth=True)


def _place_objects(lay: _Layout, parts: _Parts, pool: dict, rng: np.random.Generator) -> list:
    """Random non-overlapping objects on the floor; returns their (x, y, z) centres (look-at targets)."""
    taken: list[tuple[float, float, float]] = []
    centres = []
    n_big = int(rng.integers(8, 14))
    kinds = ["column", "pedestal", "pedestal", "shelf", "steps", "pole", "cloth", "pedestal"]
    for i in range(n_big + int(rng.integers(6, 14))):
        big = i < n_big
        kind = kinds[int(rng.integers(0, len(kinds)))] if big else "small"
        r = {"column": 0.2, "pole": 0.12, "small": 0.15}.get(kind, rng.uniform(0.35, 0.6))
        for _ in range(60):
            x, y = rng.uniform(0, lay.wx), rng.uniform(0, lay.dy)
            gap = 0.05 if kind == "small" else 0.9  # big objects leave room for the camera
            if lay.inside(x, y, r + (0.15 if kind in ("shelf", "column") else 0.5)) and all(
                math.hypot(x - a, y - b) > r + c + (0.05 if kind == "small" else gap) for a, b, c in taken
            ):
                break
        else:
            continue
        taken.append((x, y, r))
        _one_object(kind, parts, pool, rng, x, y, r, lay)
        centres.append((x, y, {"column": 1.2, "pole": 1.2, "small": 0.1, "shelf": 1.0}.get(kind, 0.8)))
    return centres


def _one_object(kind, parts, pool, rng, x, y, r, lay) -> None:
    """Build one object of ``kind`` at floor position (x, y) with footprint radius r (metres)."""
    if kind == "column":
        h = float(lay.ceiling(x)) + 0.3
        c = trimesh.creation.cylinder(
            radius=r * rng.uniform(0.6, 1.0), height=h, sections=32, transform=_at(x, y, h / 2)
        )
        parts.add(c, int(rng.choice(pool["object"] + pool["glossy"])))
    elif kind == "pole":
        h = rng.uniform(1.4, 2.1)
        parts.add(trimesh.creation.cylinder(rng.uniform(0.012, 0.03), h, sections=12, transform=_at(x, y, h / 2)),
                  int(rng.choice(pool["glossy"])))  # fmt: skip
        ball = trimesh.creation.icosphere(2, rng.uniform(0.06, 0.12))
        parts.add(ball.apply_translation((x, y, h)), int(rng.choice(pool["object"])), smooth=True)
        parts.add(_box((0.25, 0.25, 0.02), x, y, 0), int(rng.choice(pool["object"])))
    elif kind == "pedestal":
        _pedestal(parts, pool, rng, x, y, r)
    elif kind == "shelf":
        _shelving(parts, pool, rng, x, y, r, lay)
    elif kind == "steps":
        _steps(parts, pool, rng, x, y, r)
    elif kind == "cloth":
        _cloth(parts, pool, rng, x, y, r)
    else:
        s, m = rng.uniform(0.04, 0.12), int(rng.choice(pool["object"] + pool["glossy"]))
        shape = int(rng.integers(0, 3))
        if shape == 0:
            parts.add(trimesh.creation.icosphere(2, s).apply_translation((x, y, s)), m, smooth=True)
        elif shape == 1:
            parts.add(trimesh.creation.cone(s, 2.5 * s, sections=20, transform=_at(x, y, 0)), m)
        else:
            parts.add(_box((2 * s, 1.5 * s, s), x, y, 0, rng.uniform(0, np.pi)), m)


def _paintings(lay: _Layout, parts: _Parts, mats: _Materials, rng: np.random.Generator) -> None:
    """2-4 photographs hung flat on the walls x = 0 and y = 0 (one tile spans each frame)."""
    for name in rng.choice(PHOTOS, size=int(rng.integers(2, 5)), replace=False):
        w, h = rng.uniform(0.5, 1.2), rng.uniform(0.4, 0.9)
        z0 = rng.uniform(1.0, 1.5)
        tile = _photo_tile(str(name), rng)
        if rng.random() < 0.5:
            y0 = rng.uniform(0.3, lay.dy - w - 0.3)
            m = mats.add(tile, (1.0, w, -h), ks=0.25, shininess=60, origin=(0, y0, z0 + h))
            parts.add(_box((0.04, w, h), 0.0, y0 + w / 2, z0), m)
        else:
            x0 = rng.uniform(0.3, lay.wx - w - 0.3)
            m = mats.add(tile, (w, 1.0, -h), ks=0.25, shininess=60, origin=(x0, 0, z0 + h))
            parts.add(_box((w, 0.04, h), x0 + w / 2, 0.0, z0), m)


# ----------------------------------------------------------------------------- scene


@dataclass
class _Scene:
    """Everything the renderer needs (world metres)."""

    lay: _Layout
    mesh: trimesh.Trimesh  # whole scene, vertex colours = mean material colour
    face_mat: np.ndarray  # [F] material id
    face_smooth: np.ndarray  # [F] bool: interpolate vertex normals
    vnormals: np.ndarray  # [V, 3]
    fnormals: np.ndarray  # [F, 3]
    tiles: np.ndarray  # [M, TILE, TILE, 3] linear RGB
    origin: np.ndarray  # [M, 3]
    scale: np.ndarray  # [M, 3]
    ks: np.ndarray  # [M]
    shininess: np.ndarray  # [M]
    rc_full: o3d.t.geometry.RaycastingScene
    rc_objects: o3d.t.geometry.RaycastingScene  # objects only: casts the sun's shadows
    targets: np.ndarray  # [N, 3] look-at points on objects
    sun_dir: np.ndarray = field(default_factory=lambda: np.zeros(3))  # [3] towards the sun
    sun_rgb: np.ndarray = field(default_factory=lambda: np.zeros(3))
    lights_xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # [L, 3]
    lights_rgb: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # [L, 3] intensity
    ambient_rgb: np.ndarray = field(default_factory=lambda: np.zeros(3))


def _raycaster(vertices: np.ndarray, faces: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    return rc


def _assemble(parts: _Parts, mats: _Materials) -> dict:
    """Concatenate the parts (no vertex merging): mesh, per-face material / smooth flags, normals."""
    vs, fs, vn, fm, sm, obj_faces, cols = [], [], [], [], [], [], []
    n_v = 0
    mean_rgb = [np.clip(t.mean((0, 1)) ** (1 / 2.2) * 255, 0, 255) for t in mats.tiles]
    for m, mat, smooth, is_obj in zip(parts.meshes, parts.mats, parts.smooth, parts.is_object, strict=True):
        v, f = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
        vs.append(v)
        fs.append(f + n_v)
        vn.append(np.asarray(m.vertex_normals) if smooth else np.zeros_like(v))
        fm.append(np.full(len(f), mat))
        sm.append(np.full(len(f), smooth))
        if is_obj:
            obj_faces.append(f + n_v)
        cols.append(np.tile(np.append(mean_rgb[mat], 255), (len(v), 1)))
        n_v += len(v)
    V, F = np.concatenate(vs), np.concatenate(fs)
    mesh = trimesh.Trimesh(V, F, vertex_colors=np.concatenate(cols).astype(np.uint8), process=False)
    return {
        "mesh": mesh,
        "face_mat": np.concatenate(fm),
        "face_smooth": np.concatenate(sm),
        "vnormals": np.concatenate(vn),
        "fnormals": np.asarray(mesh.face_normals),
        "rc_full": _raycaster(V, F),
        "rc_objects": _raycaster(V, np.concatenate(obj_faces)),
    }


def _lights(sc: _Scene, rng: np.random.Generator) -> None:
    """Sun (direction, colour), 1-3 point lights below the ceiling in free space, ambient."""
    az, el = rng.uniform(0, 2 * np.pi), rng.uniform(np.radians(30), np.radians(65))
    sc.sun_dir = np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
    sc.sun_rgb = rng.uniform(1.2, 2.5) * np.array([1.0, rng.uniform(0.85, 0.97), rng.uniform(0.7, 0.9)])
    xyz, rgb = [], []
    for _ in range(int(rng.integers(1, 4))):
        for _ in range(100):
            x, y = rng.uniform(0, sc.lay.wx), rng.uniform(0, sc.lay.dy)
            p = np.array([x, y, float(sc.lay.ceiling(x)) - rng.uniform(0.4, 0.8)])
            if sc.lay.inside(x, y, 0.6) and _clearance(sc.rc_full, p[None])[0] > 0.35:
                xyz.append(p)
                tint = np.array([1.0, rng.uniform(0.8, 1.0), rng.uniform(0.6, 1.0)])
                rgb.append(rng.uniform(3.0, 8.0) * tint)
                break
    sc.lights_xyz, sc.lights_rgb = np.array(xyz).reshape(-1, 3), np.array(rgb).reshape(-1, 3)
    sc.ambient_rgb = rng.uniform(0.08, 0.2) * np.array([rng.uniform(0.8, 1.0), rng.uniform(0.9, 1.0), 1.0])


def _clearance(rc: o3d.t.geometry.RaycastingScene, pts_n3: np.ndarray) -> np.ndarray:
    """Distance (metres) from each point [N, 3] to the nearest scene surface [N]."""
    return rc.compute_distance(o3d.core.Tensor(np.asarray(pts_n3, np.float32))).numpy()


def _build_scene(rng: np.random.Generator) -> _Scene:
    """The seeded studio: layout, materials, shell, objects, paintings and lights."""
    wx, dy = rng.uniform(5.0, 10.0), rng.uniform(5.0, 10.0)
    h0 = rng.uniform(2.5, 3.2)
    lay = _Layout(wx, dy, wb=wx * rng.uniform(0.45, 0.65), da=dy * rng.uniform(0.4, 0.6), h0=h0,
                  h1=min(4.0, h0 + rng.uniform(0.3, 1.0)))  # fmt: skip
    mats, parts = _Materials(), _Parts()
    pool = _material_pool(rng, mats)
    _shell(lay, parts, pool, rng)
    targets = _place_objects(lay, parts, pool, rng)
    _paintings(lay, parts, mats, rng)
    a = _assemble(parts, mats)
    sc = _Scene(
        lay=lay,
        tiles=np.stack(mats.tiles).astype(np.float32),
        origin=np.stack(mats.origin),
        scale=np.stack(mats.scale),
        ks=np.array(mats.ks),
        shininess=np.array(mats.shininess),
        targets=np.array(targets, np.float64).reshape(-1, 3),
        **a,
    )
    _lights(sc, rng)
    return sc


# ----------------------------------------------------------------------------- camera path


def _look_rotation(fwd: np.ndarray, roll: float) -> np.ndarray:
    """3×3 camera -> world rotation (OpenCV axes) looking along ``fwd`` with world z up, rolled by ``roll`` rad."""
    z = fwd / np.linalg.norm(fwd)
    x = np.cross(z, (0.0, 0.0, 1.0))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], 1)
    c, s = np.cos(roll), np.sin(roll)
    return R @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _turn_towards(a: np.ndarray, b: np.ndarray, max_rad: float) -> np.ndarray:
    """Unit vector ``a`` turned towards unit vector ``b`` by at most ``max_rad`` radians (slerp)."""
    theta = math.acos(float(np.clip(a @ b, -1, 1)))
    if theta <= max_rad:
        return b
    t = max_rad / theta
    out = (math.sin((1 - t) * theta) * a + math.sin(t * theta) * b) / math.sin(theta)
    return out / np.linalg.norm(out)


def _waypoints(sc: _Scene, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray] | None:
    """``n`` camera waypoints [n, 3] in free space (>= 0.6 m from geometry) and a look-at target [n, 3] each."""
    pts, tgts = [], []
    for _ in range(400):
        if len(pts) == n:
            break
        x, y, z = rng.uniform(0, sc.lay.wx), rng.uniform(0, sc.lay.dy), rng.uniform(0.95, 1.65)
        p = np.array([x, y, z])
        if not sc.lay.inside(x, y, 0.6) or _clearance(sc.rc_full, p[None])[0] < 0.6:
            continue
        if pts and not 0.5 < np.linalg.norm(p - pts[-1]) < 2.0:
            continue
        d = np.linalg.norm(sc.targets[:, :2] - p[:2], axis=1)
        ok = np.flatnonzero((d > 0.8) & (d < 5.0))
        if len(ok) == 0:
            continue
        pts.append(p)
        tgts.append(sc.targets[int(rng.choice(ok))])
    return (np.array(pts), np.array(tgts)) if len(pts) == n else None


def _path(sc: _Scene, rng: np.random.Generator, n_frames: int) -> np.ndarray | None:
    """One try at a hand-held path: spline through waypoints, arc-length stepped; [n, 4, 4] world_T_cam or None."""
    step = rng.uniform(0.015, 0.03)
    wp = _waypoints(sc, rng, max(3, int(math.ceil(step * n_frames / 0.9)) + 2))
    if wp is None:
        return None
    P, T = wp
    knots = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    pos_spline, tgt_spline = CubicSpline(knots, P, bc_type="natural"), CubicSpline(knots, T, bc_type="natural")
    dense = np.linspace(0, knots[-1], 4000)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pos_spline(dense), axis=0), axis=1))])
    if arc[-1] < step * (n_frames - 1):
        return None
    s = np.interp(np.arange(n_frames) * step, arc, dense)
    pos = pos_spline(s)
    if pos[:, 2].min() < 0.8 or pos[:, 2].max() > 1.8 or _clearance(sc.rc_full, pos).min() < 0.33:
        return None
    want = tgt_spline(s) - pos
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    amp, freq, phase = rng.uniform(0.2, 0.6, 3), rng.uniform(0.01, 0.04, 3), rng.uniform(0, 2 * np.pi, 3)
    radius = np.radians(rng.uniform(3.0, 6.0))
    circle = np.radians(rng.uniform(0.65, 1.0)) / radius * rng.choice([-1, 1])  # rad of gaze phase per frame
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    fwd = want[0]
    for k in range(n_frames):
        fwd = _turn_towards(fwd, want[k], np.radians(1.5))
        wob = np.radians(amp * np.sin(2 * np.pi * freq * k + phase))  # roll, pitch, yaw shake (rad)
        gaze = circle * k + phase[0]  # slow circular look-around: keeps the view turning >= ~0.5°/frame
        R = _look_rotation(fwd, wob[0])
        poses[k, :3, :3] = R @ _small_rotation(wob[1] + radius * np.cos(gaze), wob[2] + radius * np.sin(gaze))
        poses[k, :3, 3] = pos[k]
    if np.abs(poses[:, 2, 2]).max() > 0.9:  # looking (almost) straight up or down
        return None
    return poses


def _small_rotation(pitch: float, yaw: float) -> np.ndarray:
    """3×3 rotation about camera x by ``pitch`` then camera y by ``yaw`` (radians)."""
    cp, sp, cy, sy = np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])


def _trajectory(sc: _Scene, rng: np.random.Generator, n_frames: int) -> np.ndarray:
    """Hand-held camera path [n, 4, 4] world_T_cam; looks at content 0.4-7 m away in most frames."""
    for _ in range(300):
        poses = _path(sc, rng, n_frames)
        if poses is None:
            continue
        rays = np.concatenate([poses[:, :3, 3], poses[:, :3, 2]], 1).astype(np.float32)
        t = sc.rc_full.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        if np.mean((t > 0.4) & (t < 7.0)) >= 0.9:
            return poses
    raise RuntimeError("studio: no valid camera path found (scene too cluttered)")


# ----------------------------------------------------------------------------- rendering


def _pixel_rays(K_33: np.ndarray, world_T_cam: np.ndarray, width: int, height: int) -> np.ndarray:
    """Rays [H*W, 6] (origin, world direction) through pixel centres; direction has camera z = 1,
    so the ray parameter of a hit is its z-depth (metres)."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    d_cam = np.stack([(u - K_33[0, 2]) / K_33[0, 0], (v - K_33[1, 2]) / K_33[1, 1], np.ones_like(u)], -1)
    d_w = d_cam.reshape(-1, 3) @ world_T_cam[:3, :3].T
    o = np.broadcast_to(world_T_cam[:3, 3], d_w.shape)
    return np.concatenate([o, d_w], 1)


def _bilinear(tiles: np.ndarray, m: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Wrapped bilinear lookup of tiles [M, T, T, 3] at tile coordinates (s right, t down) -> [N, 3]."""
    x, y = s * TILE - 0.5, t * TILE - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.astype(np.int64) % TILE, y0.astype(np.int64) % TILE
    x1, y1 = (x0 + 1) % TILE, (y0 + 1) % TILE
    top = tiles[m, y0, x0] * (1 - fx) + tiles[m, y0, x1] * fx
    bot = tiles[m, y1, x0] * (1 - fx) + tiles[m, y1, x1] * fx
    return top * (1 - fy) + bot * fy


def _albedo(sc: _Scene, m: np.ndarray, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Triplanar world-space texture lookup at hits p [N, 3] with normals n [N, 3] -> albedo [N, 3]."""
    q = (p - sc.origin[m]) / sc.scale[m]
    w = np.abs(n) ** 4
    w /= w.sum(1, keepdims=True)
    out = np.zeros_like(p)
    for axis, (a, b) in enumerate(((1, 2), (0, 2), (0, 1))):
        sel = w[:, axis] > 0.01
        if sel.any():
            out[sel] += w[sel, axis, None] * _bilinear(sc.tiles, m[sel], q[sel, a], -q[sel, b])
    return out


def _surface(sc: _Scene, hits: dict, d_w: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """Shading normals [N, 3] at the selected hits: face normals, or barycentric vertex normals on smooth parts,
    flipped to face the camera."""
    prim = hits["primitive_ids"][sel].astype(np.int64)
    n = sc.fnormals[prim].copy()
    smooth = sc.face_smooth[prim]
    if smooth.any():
        uv = hits["primitive_uvs"][sel][smooth].astype(np.float64)
        tri = np.asarray(sc.mesh.faces)[prim[smooth]]
        w = np.stack([1 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], 1)
        n[smooth] = np.einsum("nk,nkc->nc", w, sc.vnormals[tri])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
    flip = np.einsum("nc,nc->n", n, d_w) > 0
    n[flip] *= -1
    return n


def _shade(sc: _Scene, p, n, view, m, rng: np.random.Generator) -> np.ndarray:
    """Blinn-Phong radiance [N, 3]: ambient + sun (object shadows) + point lights (soft ray-cast shadows)."""
    albedo = _albedo(sc, m, p, n)
    ks, shin = sc.ks[m][:, None], sc.shininess[m][:, None]
    out = albedo * sc.ambient_rgb
    start = p + n * 2e-3
    lights = [(np.broadcast_to(sc.sun_dir, p.shape), sc.sun_rgb, None)]
    for xyz, rgb in zip(sc.lights_xyz, sc.lights_rgb, strict=True):
        to_l = xyz + rng.normal(0, 0.06, p.shape) - start  # jittered area light -> soft shadows
        lights.append((to_l, rgb, to_l))
    for to_l, rgb, seg in lights:
        dist2 = (seg**2).sum(1, keepdims=True) if seg is not None else None
        l_dir = to_l / np.linalg.norm(to_l, axis=1, keepdims=True)
        ndl = np.clip((n * l_dir).sum(1, keepdims=True), 0, None)
        lit = ndl[:, 0] > 0
        if not lit.any():
            continue
        rc = sc.rc_objects if seg is None else sc.rc_full
        rays = np.concatenate([start[lit], (seg if seg is not None else l_dir)[lit]], 1).astype(np.float32)
        occ = rc.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=0.999 if seg is not None else 1e4).numpy()
        vis = np.zeros(len(p))
        vis[lit] = ~occ.astype(bool)
        half = l_dir + view
        half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-9)
        spec = ks * (shin + 8) / 8 * np.clip((n * half).sum(1, keepdims=True), 0, None) ** shin
        irr = rgb * ndl * vis[:, None] / (1.0 if dist2 is None else dist2 + 0.05)
        out += irr * (albedo + spec)
    return out


def _render(sc: _Scene, K_33: np.ndarray, world_T_cam: np.ndarray, width: int, height: int, rng) -> tuple:
    """(linear radiance [H, W, 3], z-depth [H, W] metres, 0 = no hit) of one view."""
    rays = _pixel_rays(K_33, world_T_cam, width, height)
    hits = {k: v.numpy() for k, v in sc.rc_full.cast_rays(o3d.core.Tensor(rays.astype(np.float32))).items()}
    ok = hits["primitive_ids"] != INVALID
    depth = np.where(ok, hits["t_hit"], 0.0).astype(np.float32)
    rgb = np.zeros((len(rays), 3))
    d_w = rays[ok, 3:]
    p = rays[ok, :3] + d_w * hits["t_hit"][ok, None]
    n = _surface(sc, hits, d_w, ok)
    view = -d_w / np.linalg.norm(d_w, axis=1, keepdims=True)
    m = sc.face_mat[hits["primitive_ids"][ok].astype(np.int64)]
    rgb[ok] = _shade(sc, p, n, view, m, rng)
    return rgb.reshape(height, width, 3), depth.reshape(height, width)


def _auto_exposure(radiance_hw3: np.ndarray, previous: float | None) -> float:
    """Exposure multiplier putting the log-mean luminance near mid grey, smoothed over frames."""
    lum = radiance_hw3 @ np.array([0.2126, 0.7152, 0.0722])
    target = 0.18 / max(float(np.exp(np.mean(np.log(lum + 1e-4)))), 1e-4)
    return target if previous is None else float(np.exp(0.8 * np.log(previous) + 0.2 * np.log(target)))


def _camera(radiance_hw3: np.ndarray, exposure: float, rng: np.random.Generator) -> np.ndarray:
    """Sensor model: exposure, vignetting, filmic tone curve, gamma, shot + read noise -> uint8 [H, W, 3]."""
    h, w = radiance_hw3.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
    x = radiance_hw3 * exposure * (1 - 0.15 * r2)[..., None]
    x = np.clip(x * (2.51 * x + 0.03) / (x * (2.43 * x + 0.59) + 0.14), 0, 1)  # ACES-like curve
    x = x ** (1 / 2.2)
    x = x + rng.normal(0, 1, x.shape) * np.sqrt(0.00004 + 0.0004 * x)
    return np.clip(np.round(x * 255), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------- generation


def _intrinsics(seed: int, width: int, height: int, hfov_deg: float | None) -> np.ndarray:
    """Pinhole K [3, 3] (pixels): fx = fy from the horizontal FOV (drawn in 50-75° when None),
    principal point within 2 % of the image centre."""
    rng = np.random.default_rng([int(seed), 0x4B])
    hfov = rng.uniform(50.0, 75.0) if hfov_deg is None else float(hfov_deg)
    off = rng.uniform(-0.02, 0.02, 2)
    f = (width / 2) / math.tan(math.radians(hfov) / 2)
    return np.array([[f, 0, width / 2 + off[0] * width], [0, f, height / 2 + off[1] * height], [0, 0, 1]])


def _check_args(seed, n_frames, width, height, hfov_deg, jpeg_quality) -> None:
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise UserError(f"seed must be a non-negative integer, got {seed!r}")
    if not isinstance(n_frames, (int, np.integer)) or n_frames < 2:
        raise UserError(f"n_frames must be an integer >= 2, got {n_frames!r}")
    if width < 16 or height < 16:
        raise UserError(f"width and height must be >= 16 pixels, got {width}×{height}")
    if hfov_deg is not None and not 20.0 <= float(hfov_deg) <= 120.0:
        raise UserError(f"hfov_deg must be in [20, 120] degrees, got {hfov_deg}")
    if not 1 <= int(jpeg_quality) <= 100:
        raise UserError(f"jpeg_quality must be in [1, 100], got {jpeg_quality}")


def generate_studio_scan(
    out_root: str | Path,
    seed: int,
    n_frames: int = 80,
    width: int = 256,
    height: int = 192,
    hfov_deg: float | None = None,
    jpeg_quality: int = 85,
) -> Path:
    """Render one studio scene into ``out_root/studio_{seed:05d}`` in the ScanNetv2 exported layout.

    Args:
        out_root: parent folder (created if needed).
        seed: scene seed (>= 0); the same arguments give byte-identical files.
        n_frames: number of frames (>= 2), 1.5-3 cm apart.
        width, height: image size (pixels); colour and depth share it.
        hfov_deg: horizontal field of view (degrees); None draws it per seed in 50-75°.
        jpeg_quality: JPEG quality of the colour frames (1-100).

    Returns:
        The scene folder. Depth PNGs are exact z-depth (millimetres) at pixel centres, poses are
        ``world_T_cam`` (OpenCV camera -> world, z-up metres). A folder whose ``<scene>.txt``
        (written last) exists is returned as is, without rendering.
    """
    _check_args(seed, n_frames, width, height, hfov_deg, jpeg_quality)
    scene_dir = Path(out_root) / studio_name(seed)
    if (scene_dir / f"{scene_dir.name}.txt").is_file():
        return scene_dir
    sc = _build_scene(np.random.default_rng([int(seed), 0x5CE]))
    K_33 = _intrinsics(seed, width, height, hfov_deg)
    poses = _trajectory(sc, np.random.default_rng([int(seed), 0x7A]), int(n_frames))
    scene_dir.mkdir(parents=True, exist_ok=True)
    write_intrinsics(scene_dir, K_33)
    write_mesh(scene_dir, sc.mesh, max_edge=0.1)
    depths, exposure = [], None
    for i, world_T_cam in enumerate(poses):
        rng = np.random.default_rng([int(seed), 0xF0, i])
        radiance, depth = _render(sc, K_33, world_T_cam, width, height, rng)
        exposure = _auto_exposure(radiance, exposure)
        write_frame(scene_dir, i, _camera(radiance, exposure, rng), depth, world_T_cam, jpeg_quality)
        depths.append(depth)
    crop = crop_to_observed(sc.mesh, depths, [K_33] * len(poses), list(poses), max_edge=0.05)
    gt = scene_dir / f"{scene_dir.name}_vh_clean_2.ply"
    atomic_write_bytes(gt, trimesh.exchange.ply.export_ply(crop, encoding="binary"))
    write_metadata(scene_dir, K_33, width, height, len(poses), "studio")
    return scene_dir


def main(argv: list[str] | None = None) -> int:
    """CLI: ``python -m simplerecon.data.synthetic.studio OUT_DIR --scenes N --seed S --frames F --width W --height H``."""
    ap = argparse.ArgumentParser(description="Render synthetic 'studio' validation scenes (ScanNetv2 layout).")
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--scenes", type=int, default=1, help="number of scenes (seeds S .. S+N-1)")
    ap.add_argument("--seed", type=int, default=0, help="first seed")
    ap.add_argument("--frames", type=int, default=80)
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--height", type=int, default=192)
    ap.add_argument("--hfov", type=float, default=None, help="horizontal FOV in degrees (default: per seed)")
    args = ap.parse_args(argv)
    if args.scenes < 1:
        raise UserError(f"--scenes must be >= 1, got {args.scenes}")
    for seed in range(args.seed, args.seed + args.scenes):
        d = generate_studio_scan(args.out_dir, seed, args.frames, args.width, args.height, args.hfov)
        print(f"{d}  seed={seed} frames={args.frames} size={args.width}x{args.height}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
