"""Procedural indoor rooms as textured triangle meshes.

World frame as ScanNet: metres, z up, the floor at z = 0 and the room spanning
[0, W] × [0, D] × [0, H]. A room has floor, walls, ceiling, baseboards, a recessed door and
windows, furniture (tables, chairs, desks, shelves with books, beds, sofas, cabinets, lamps,
plants, boxes, clutter on tops, rugs, paintings) and ceiling lights. Objects are placed one
by one and rejected if their bounding box (an upright box with a yaw) overlaps anything
already placed, so nothing interpenetrates; objects on a support (books on a shelf, a mug on
a table) only touch that support.

The mesh is stored unindexed (three vertices per triangle) with per-vertex normal, texture
coordinates, texture layer, tint and emission, ready for the renderer.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import trimesh
from numpy.typing import ArrayLike

from simplerecon.core.errors import UserError
from simplerecon.data.synthetic.textures import Material, MaterialLibrary, make_library

__all__ = ["SceneMesh", "Light", "Box3", "Room", "MeshBuilder", "make_room", "ROOM_SIZES", "OBJECT_SETS"]

#: Room sizes (see make_room): side range (m), diagonal limit (m), height range (m).
_ROOM_SHAPES = {"standard": (3.0, 8.0, 9.5, (2.4, 3.0)), "large": (5.0, 12.0, 14.0, (2.6, 3.6))}
ROOM_SIZES = tuple(_ROOM_SHAPES)


@dataclass
class SceneMesh:
    """Unindexed triangle mesh: arrays have 3 rows per triangle (world metres)."""

    pos: np.ndarray  # [M, 3] float32
    normal: np.ndarray  # [M, 3] float32
    uv: np.ndarray  # [M, 2] float32 texture coordinates (repeat)
    layer: np.ndarray  # [M] float32 texture-array layer
    tint: np.ndarray  # [M, 3] float32 multiplies the texture (linear)
    emit: np.ndarray  # [M] float32 emission strength
    colour: np.ndarray  # [M, 3] float32 mean albedo in [0, 1] (GT mesh colours)

    @property
    def n_triangles(self) -> int:
        """Number of triangles."""
        return self.pos.shape[0] // 3

    def faces(self) -> np.ndarray:
        """Triangle vertex indices [T, 3] into :attr:`pos`."""
        return np.arange(self.pos.shape[0], dtype=np.int64).reshape(-1, 3)


@dataclass(frozen=True)
class Light:
    """A point light: position (m, world), linear RGB colour, intensity (radiance · m²)."""

    position: tuple[float, float, float]
    colour: tuple[float, float, float]
    intensity: float


@dataclass(frozen=True)
class Box3:
    """An upright box: centre (x, y), half sizes (hx, hy) in its own frame, yaw (rad), z0..z1 (m)."""

    cx: float
    cy: float
    hx: float
    hy: float
    yaw: float
    z0: float
    z1: float
    kind: str = ""

    def corners2d(self) -> np.ndarray:
        """Footprint corners [4, 2] (x, y metres, world), counter-clockwise."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        R = np.array([[c, -s], [s, c]])
        loc = np.array([[-self.hx, -self.hy], [self.hx, -self.hy], [self.hx, self.hy], [-self.hx, self.hy]])
        return loc @ R.T + np.array([self.cx, self.cy])

    def overlaps(self, other: Box3, margin: float = 0.0) -> bool:
        """True if the boxes intersect (z intervals and footprints, separating-axis test), with
        ``margin`` (m) added around this box. Touching faces do not count."""
        eps = 1e-6
        if self.z0 >= other.z1 - eps or other.z0 >= self.z1 - eps:
            return False
        a = Box3(self.cx, self.cy, self.hx + margin, self.hy + margin, self.yaw, self.z0, self.z1)
        pa, pb = a.corners2d(), other.corners2d()
        for box in (a, other):
            c, s = math.cos(box.yaw), math.sin(box.yaw)
            for axis in (np.array([c, s]), np.array([-s, c])):
                ra, rb = pa @ axis, pb @ axis
                if ra.max() <= rb.min() + eps or rb.max() <= ra.min() + eps:
                    return False
        return True


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def _translate(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


class MeshBuilder:
    """Accumulates textured triangles; primitives are given in a local frame set by :meth:`frame`."""

    def __init__(self, lib: MaterialLibrary):
        self.lib = lib
        self._T = np.eye(4)
        self._chunks: list[tuple[np.ndarray, ...]] = []

    @contextmanager
    def frame(self, T: np.ndarray) -> Iterator[None]:
        """Compose ``T`` (local -> parent, 4×4) onto the current frame inside the ``with`` block."""
        old = self._T
        self._T = old @ T
        try:
            yield
        finally:
            self._T = old

    def _add(
        self, pos: np.ndarray, nrm: np.ndarray, uv: np.ndarray, mat: Material, tint: ArrayLike, emit: float
    ) -> None:
        R, t = self._T[:3, :3], self._T[:3, 3]
        pos = pos @ R.T + t
        nrm = nrm @ R.T
        n = len(pos)
        tint = np.broadcast_to(np.asarray(tint, np.float32), (n, 3))
        colour = np.clip(np.asarray(mat.mean_rgb, np.float32) * tint, 0, 1)
        self._chunks.append(
            (
                pos.astype(np.float32),
                nrm.astype(np.float32),
                uv.astype(np.float32),
                np.full(n, mat.layer, np.float32),
                tint.astype(np.float32),
                np.full(n, emit, np.float32),
                colour,
            )
        )

    def quad(
        self,
        p0: ArrayLike,
        du: ArrayLike,
        dv: ArrayLike,
        mat: str | Material,
        tint: ArrayLike = (1.0, 1.0, 1.0),
        emit: float = 0.0,
        uv0: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        """Rectangle with corners p0, p0+du, p0+du+dv, p0+dv (local metres).

        ``tint``: linear RGB factor on the texture; ``emit``: emission strength. Repeating materials map ``tile_m`` metres to one texture repeat (offset ``uv0``); image
        materials are stretched once over the face, upright when ``dv`` points up.
        """
        m = self.lib[mat] if isinstance(mat, str) else mat
        p0, du, dv = (np.asarray(v, np.float64) for v in (p0, du, dv))
        P = np.array([p0, p0 + du, p0 + du + dv, p0, p0 + du + dv, p0 + dv])
        st = np.array([[0, 0], [1, 0], [1, 1], [0, 0], [1, 1], [0, 1]], np.float64)
        if m.tile_m is None:
            uv = np.stack([st[:, 0], 1.0 - st[:, 1]], 1)
        else:
            uv = st * np.array([np.linalg.norm(du), np.linalg.norm(dv)]) / m.tile_m + np.asarray(uv0)
        n = np.cross(du, dv)
        n = n / max(np.linalg.norm(n), 1e-12)
        self._add(P, np.broadcast_to(n, (6, 3)), uv, m, tint, emit)

    def box(
        self,
        center: ArrayLike,
        size: ArrayLike,
        mat: str | Material | dict,
        tint: ArrayLike = (1.0, 1.0, 1.0),
        emit: float = 0.0,
        skip: Sequence[str] = ("bottom",),
        uv0: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        """Axis-aligned box (local frame) given centre and full size (sx, sy, sz), metres; the
        faces named in ``skip`` are left out.

        ``mat`` may be a dict with per-face materials ("top", "bottom", "front" (-y), "back" (+y),
        "left" (-x), "right" (+x)) and a "default".
        """
        c = np.asarray(center, np.float64)
        sx, sy, sz = (float(v) for v in size)
        x0, y0, z0 = c - np.array([sx, sy, sz]) / 2
        faces = {
            "bottom": ((x0, y0 + sy, z0), (sx, 0, 0), (0, -sy, 0)),
            "top": ((x0, y0, z0 + sz), (sx, 0, 0), (0, sy, 0)),
            "front": ((x0, y0, z0), (sx, 0, 0), (0, 0, sz)),
            "back": ((x0 + sx, y0 + sy, z0), (-sx, 0, 0), (0, 0, sz)),
            "left": ((x0, y0 + sy, z0), (0, -sy, 0), (0, 0, sz)),
            "right": ((x0 + sx, y0, z0), (0, sy, 0), (0, 0, sz)),
        }
        for name, (p0, du, dv) in faces.items():
            if name in skip:
                continue
            m = mat.get(name, mat.get("default")) if isinstance(mat, dict) else mat
            self.quad(p0, du, dv, m, tint, emit, uv0)

    def frustum(
        self,
        base: ArrayLike,
        r0: float,
        r1: float,
        height: float,
        mat: str,
        tint: ArrayLike = (1.0, 1.0, 1.0),
        emit: float = 0.0,
        segments: int = 16,
        caps: tuple[bool, bool] = (True, True),
    ) -> None:
        """Upright truncated cone (cylinder if r0 == r1) from ``base`` (local) up by ``height``;
        radii ``r0`` (bottom), ``r1`` (top) and height in metres; ``caps``: (bottom, top) discs."""
        m = self.lib[mat]
        b = np.asarray(base, np.float64)
        a = np.linspace(0, 2 * np.pi, segments + 1)
        ca, sa = np.cos(a), np.sin(a)
        slope = (r0 - r1) / max(height, 1e-9)
        P, N, UV = [], [], []
        circ = 2 * np.pi * max(r0, r1)
        tile = m.tile_m or 1.0
        for i in range(segments):
            q = [
                (r0, 0.0, i),
                (r0, 0.0, i + 1),
                (r1, height, i + 1),
                (r0, 0.0, i),
                (r1, height, i + 1),
                (r1, height, i),
            ]
            for r, z, j in q:
                P.append(b + (r * ca[j], r * sa[j], z))
                n = np.array([ca[j], sa[j], slope])
                N.append(n / np.linalg.norm(n))
                UV.append((j / segments * circ / tile, z / tile))
        self._add(np.array(P), np.array(N), np.array(UV), m, tint, emit)
        for r, z, up, use in ((r0, 0.0, -1.0, caps[0]), (r1, height, 1.0, caps[1])):
            if not use or r <= 0:
                continue
            P, UV = [], []
            for i in range(segments):
                j0, j1 = (i, i + 1) if up > 0 else (i + 1, i)
                for pt in ((0.0, 0.0), (r * ca[j0], r * sa[j0]), (r * ca[j1], r * sa[j1])):
                    P.append(b + (pt[0], pt[1], z))
                    UV.append((pt[0] / tile, pt[1] / tile))
            self._add(np.array(P), np.tile([0.0, 0.0, up], (len(P), 1)), np.array(UV), m, tint, emit)

    def tube(
        self,
        p0: ArrayLike,
        p1: ArrayLike,
        radius: float,
        mat: str,
        tint: ArrayLike = (1.0, 1.0, 1.0),
        segments: int = 6,
        caps: bool = False,
    ) -> None:
        """Cylinder of ``radius`` m from ``p0`` to ``p1`` (local metres, any direction): rods, spokes, wires."""
        a, c = np.asarray(p0, np.float64), np.asarray(p1, np.float64)
        axis = c - a
        length = float(np.linalg.norm(axis))
        if length < 1e-9:
            return
        z = axis / length
        x = np.cross(z, (1.0, 0.0, 0.0) if abs(z[0]) < 0.9 else (0.0, 1.0, 0.0))
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
        T[:3, 3] = a
        with self.frame(T):
            self.frustum((0, 0, 0), radius, radius, length, mat, tint, segments=segments, caps=(caps, caps))

    def sphere(
        self,
        center: ArrayLike,
        radii: ArrayLike,
        mat: str,
        tint: ArrayLike = (1.0, 1.0, 1.0),
        emit: float = 0.0,
        n_lat: int = 8,
        n_lon: int = 12,
    ) -> None:
        """Ellipsoid with semi-axes ``radii`` (local metres), ``n_lat`` × ``n_lon`` quads."""
        m = self.lib[mat]
        c, r = np.asarray(center, np.float64), np.asarray(radii, np.float64)
        th = np.linspace(0, np.pi, n_lat + 1)
        ph = np.linspace(0, 2 * np.pi, n_lon + 1)
        tile = m.tile_m or 1.0

        def pt(i, j):
            d = np.array([np.sin(th[i]) * np.cos(ph[j]), np.sin(th[i]) * np.sin(ph[j]), np.cos(th[i])])
            return c + r * d, d / r / np.linalg.norm(d / r), (ph[j] * r[0] / tile, th[i] * r[2] / tile)

        P, N, UV = [], [], []
        for i in range(n_lat):
            for j in range(n_lon):
                for ii, jj in ((i, j), (i + 1, j), (i + 1, j + 1), (i, j), (i + 1, j + 1), (i, j + 1)):
                    p, n, uv = pt(ii, jj)
                    P.append(p)
                    N.append(n)
                    UV.append(uv)
        self._add(np.array(P), np.array(N), np.array(UV), m, tint, emit)

    def build(self) -> SceneMesh:
        """All triangles added so far as one :class:`SceneMesh`."""
        cols = list(zip(*self._chunks))
        return SceneMesh(*(np.concatenate(c) for c in cols))


@dataclass
class Room:
    """A generated room: mesh, textures, lights and the boxes of everything placed.

    ``size`` = (W, D, H) metres; the room spans [0, W] × [0, D] × [0, H] (z up).
    """

    seed: int
    size: tuple[float, float, float]
    scene_type: str
    mesh: SceneMesh
    library: MaterialLibrary
    lights: list[Light]
    obstacles: list[Box3]
    ambient: float
    openings: list[dict] = field(default_factory=list)
    n_structure: int = 0  # the first n_structure mesh vertices are room structure (not objects)

    def gt_trimesh(self) -> trimesh.Trimesh:
        """The ground-truth mesh as a ``trimesh.Trimesh`` (world metres, vertex colours, merged
        duplicate vertices)."""
        cols = (np.clip(self.mesh.colour, 0, 1) * 255).astype(np.uint8)
        cols = np.concatenate([cols, np.full((len(cols), 1), 255, np.uint8)], 1)
        m = trimesh.Trimesh(self.mesh.pos.astype(np.float64), self.mesh.faces(), vertex_colors=cols, process=False)
        m.merge_vertices(merge_tex=True, merge_norm=True)
        return m


# ----------------------------------------------------------------------------------------------
# Furniture. Each builder works in a local frame: footprint centred on the origin, floor at z = 0,
# width along x, depth along y, the front facing -y... except wall-standing objects, whose back is
# at +y (against the wall) and front at -y. Each returns its full size (w, d, h) and a list of
# support surfaces (x, y, hx, hy, z) for clutter.
# ----------------------------------------------------------------------------------------------

Support = tuple[float, float, float, float, float]


def _pick(rng: np.random.Generator, seq: Sequence[str]) -> str:
    return seq[int(rng.integers(len(seq)))]


def _tint(rng: np.random.Generator, amount: float = 0.15) -> tuple[float, float, float]:
    return tuple(float(v) for v in rng.uniform(1 - amount, 1 + amount, 3))


def table(
    b: MeshBuilder, rng: np.random.Generator, lib: MaterialLibrary, w: float, d: float, h: float
) -> list[Support]:
    """Table: top 2.5-5 cm thick on four square legs; the top is a support. Size ``w`` × ``d`` × ``h`` m."""
    mat = _pick(rng, lib.names("wood_") + ["speckle"])
    t = float(rng.uniform(0.025, 0.05))
    tint = _tint(rng)
    b.box((0, 0, h - t / 2), (w, d, t), mat, tint, skip=())
    leg = float(rng.uniform(0.04, 0.07))
    inset = leg / 2 + float(rng.uniform(0.02, 0.06))
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.box(
                (sx * (w / 2 - inset), sy * (d / 2 - inset), (h - t) / 2),
                (leg, leg, h - t),
                mat,
                tint,
                skip=("top", "bottom"),
            )
    return [(0.0, 0.0, w / 2 - 0.03, d / 2 - 0.03, h)]


def desk(b: MeshBuilder, rng: np.random.Generator, lib: MaterialLibrary, w: float, d: float, h: float) -> list[Support]:
    """Desk against a wall: top, a drawer block (3 handles) on the right, a side panel on the left. Size ``w`` × ``d`` × ``h`` m."""
    mat = _pick(rng, lib.names("wood_") + ["white", "speckle"])
    t = 0.03
    b.box((0, 0, h - t / 2), (w, d, t), mat, skip=())
    dw = min(0.45, w * 0.35)
    b.box(
        (w / 2 - dw / 2, 0, (h - t) / 2),
        (dw, d - 0.02, h - t),
        {"default": mat, "front": _pick(rng, lib.names("wood_"))},
        skip=("top", "bottom"),
    )
    b.box((-w / 2 + 0.025, 0, (h - t) / 2), (0.05, d - 0.02, h - t), mat, skip=("top", "bottom"))
    for k in range(3):
        zc = (h - t) * (k + 0.5) / 3
        b.box((w / 2 - dw / 2, -d / 2 + 0.005, zc), (0.12, 0.02, 0.02), "metal", skip=())
    return [(-0.05 * w, 0.05, w / 2 - 0.05, d / 2 - 0.05, h)]


def chair(
    b: MeshBuilder, rng: np.random.Generator, lib: MaterialLibrary, w: float, d: float, h: float
) -> list[Support]:
    """Chair: four legs, seat 42-48 cm high, a back rest at +y. Size ``w`` × ``d`` × ``h`` m."""
    mat = _pick(rng, lib.names("wood_") + ["metal"])
    seat_mat = _pick(rng, lib.names("fabric_") + lib.names("wood_"))
    sh = float(rng.uniform(0.42, 0.48))
    leg = 0.035
    for sx in (-1, 1):
        for sy in (-1, 1):
            lh = h if sy > 0 else sh - 0.04
            b.box((sx * (w / 2 - leg / 2), sy * (d / 2 - leg / 2), lh / 2), (leg, leg, lh), mat, skip=("bottom",))
    b.box((0, 0, sh - 0.02), (w, d, 0.04), seat_mat, _tint(rng), skip=())
    b.box((0, d / 2 - leg / 2, h - 0.12), (w - 2 * leg, leg * 0.8, 0.18), mat, skip=())
    return []


def shelf(
    b: MeshBuilder, rng: np.random.Generator, lib: MaterialLibrary, w: float, d: float, h: float
) -> list[Support]:
    """Bookshelf against a wall: sides, back, 30-42 cm levels filled with rows of books. Size ``w`` × ``d`` × ``h`` m."""
    mat = _pick(rng, lib.names("wood_") + ["white"])
    tint = _tint(rng, 0.1)
    t = 0.02
    n = max(2, int(h / rng.uniform(0.3, 0.42)))
    b.box((-w / 2 + t / 2, 0, h / 2), (t, d, h), mat, tint, skip=("bottom",))
    b.box((w / 2 - t / 2, 0, h / 2), (t, d, h), mat, tint, skip=("bottom",))
    b.box((0, d / 2 - 0.005, h / 2), (w - 2 * t, 0.01, h), mat, tint, skip=("bottom",))
    levels = np.linspace(0.05, h - t, n + 1)
    for z in levels:
        b.box((0, 0, z + t / 2 - t), (w - 2 * t, d - 0.01, t), mat, tint, skip=())
    # books: rows along x on every level but the top
    for zi in range(n):
        z = levels[zi]
        gap = levels[zi + 1] - z - t
        x = -w / 2 + t
        while True:
            bw = float(rng.uniform(0.015, 0.05))
            if x + bw > w / 2 - t - 0.002:
                break
            if rng.random() < 0.12:  # a gap in the row
                x += float(rng.uniform(0.03, 0.15))
                continue
            bh = float(min(gap - 0.01, rng.uniform(0.15, 0.32)))
            bd = float(min(d - 0.04, rng.uniform(0.14, 0.24)))
            if bh > 0.05:
                tint_b = tuple(float(v) for v in rng.uniform(0.3, 1.3, 3))
                b.box(
                    (x + bw / 2, -d / 2 + 0.015 + bd / 2, z + bh / 2),
                    (bw, bd, bh),
                    {"default": "books", "top": "white"},
                    tint_b,
                    skip=("bottom",),
                    uv0=(float(rng.random()), 0.0),
                )
            x += bw + 0.001
    return [(0.0, 0.0, w / 2 - 0.05, d / 2 - 0.05, h)]


def cabinet(
    b: MeshBuilder, rng: np.random.Generator, lib: MaterialLibrary, w: float, d: float, h: float
) -> list[Support]:
    """Cabinet or wardrobe against a wall: body with 40-60 cm doors and handles. Size ``w`` × ``d`` × ``h`` m."""
    mat = _pick(rng, lib.names("wood_") + ["white", "plaster_accent"])
    tint = _tint(rng, 0.1)
    body_d = d - 0.02
    b.box((0, 0.01, h / 2), (w, body_d, h), mat, tint, skip=("bottom",))
    n_doors = max(1, int(round(w / rng.uniform(0.4, 0.6))))
    dw = w / n_doors
    door_mat = _pick(rng, [mat] + lib.names("wood_"))
    for k in range(n_doors):
        x = -w / 2 + dw * (k + 0.5)
        b.box((x, -body_d / 2 + 0.01 - 0.009, h / 2), (dw - 0.006, 0.018, h - 0.02), door_mat, tint, skip=("back",))
        hx = x + (dw / 2 - 0.05) * (1 if k % 2 == 0 else -1)
        b.box(
            (hx, -body_d / 2 - 0.018 - 0.009, h * 0.55 if h > 1.2 else h - 0.1),
            (0.015, 0.018, 0.1),
            "metal",
            skip=("back",),
        )
    return [(0.0, 0.01, w / 2 - 0.04, body_d / 2 - 0.04, h)]


def bed(b: MeshBuilder, rng: np.random.Generator, lib: MaterialLibrary, w: float, d: float, h: float) -> list[Support]:
    """Bed against a wall: 30 cm frame, headboard at +y, mattress, blanket, 1-2 pillows. Size ``w`` × ``d`` × ``h`` m."""
    frame = _pick(rng, lib.names("wood_"))
    fh = 0.3
    b.box((0, 0, fh / 2), (w, d, fh), frame, skip=("bottom",))
    b.box((0, d / 2 - 0.03, h / 2), (w, 0.06, h), frame, skip=("bottom",))  # headboard
    mh = 0.2
    b.box((0, -0.03, fh + mh / 2), (w - 0.06, d - 0.1, mh), "white", (0.95, 0.95, 0.97), skip=("bottom",))
    blanket = _pick(rng, lib.names("fabric_"))
    bl = (d - 0.1) * float(rng.uniform(0.55, 0.75))
    b.box((0, -0.03 - (d - 0.1) / 2 + bl / 2, fh + mh + 0.015), (w - 0.04, bl, 0.03), blanket, skip=("bottom",))
    npil = 2 if w > 1.2 else 1
    for k in range(npil):
        x = (k + 0.5) / npil * (w - 0.1) - (w - 0.1) / 2
        b.box(
            (x, d / 2 - 0.06 - 0.2, fh + mh + 0.06),
            ((w - 0.2) / npil - 0.05, 0.36, 0.12),
            _pick(rng, lib.names("fabric_") + ["white"]),
            skip=("bottom",),
        )
    return []


def sofa(b: MeshBuilder, rng: np.random.Generator, lib: MaterialLibrary, w: float, d: float, h: float) -> list[Support]:
    """Sofa against a wall: base, back rest, two arm rests and 60 cm seat cushions. Size ``w`` × ``d`` × ``h`` m."""
    mat = _pick(rng, lib.names("fabric_"))
    tint = _tint(rng, 0.1)
    sh, arm = 0.42, float(rng.uniform(0.12, 0.22))
    b.box((0, 0, 0.1), (w, d, 0.2), mat, tint, skip=("bottom",))
    b.box((0, d / 2 - 0.1, (h + 0.2) / 2), (w - 2 * arm, 0.2, h - 0.2), mat, tint, skip=("bottom",))
    for sx in (-1, 1):
        b.box((sx * (w / 2 - arm / 2), 0, 0.31), (arm, d, 0.62), mat, tint, skip=("bottom",))
    n = max(2, int(round((w - 2 * arm) / 0.6)))
    cw = (w - 2 * arm) / n
    for k in range(n):
        b.box(
            (-w / 2 + arm + cw * (k + 0.5), -0.1, 0.2 + (sh - 0.2) / 2),
            (cw - 0.01, d - 0.2, sh - 0.2),
            mat,
            _tint(rng, 0.05),
            skip=("bottom",),
        )
    return []


def floor_lamp(
    b: MeshBuilder, rng: np.random.Generator, lib: MaterialLibrary, w: float, d: float, h: float
) -> list[Support]:
    """Floor lamp: round foot, thin pole and a glowing shade (its light is added by make_room). Size ``w`` × ``d`` × ``h`` m."""
    r = w / 2
    b.frustum((0, 0, 0), r * 0.8, r * 0.7, 0.03, "metal")
    b.frustum((0, 0, 0.03), 0.012, 0.012, h - 0.33, "metal", caps=(False, False), segments=8)
    b.frustum(
        (0, 0, h - 0.3), r, r * 0.65, 0.3, _pick(rng, ["white"] + lib.names("fabric_")), emit=0.6, caps=(False, False)
    )
    return []


def plant(
    b: MeshBuilder, rng: np.random.Generator, lib: MaterialLibrary, w: float, d: float, h: float
) -> list[Support]:
    """Potted plant: a pot 25-40 % of the height and 3-6 ellipsoid leaf clusters. Size ``w`` × ``d`` × ``h`` m."""
    pr = w / 2 * float(rng.uniform(0.5, 0.7))
    ph = h * float(rng.uniform(0.25, 0.4))
    b.frustum(
        (0, 0, 0),
        pr * 0.75,
        pr,
        ph,
        _pick(rng, ["white", "cardboard"] + lib.names("tiles_")),
        _tint(rng),
        caps=(False, True),
    )
    n = int(rng.integers(3, 7))
    fr = w / 2
    for _k in range(n):
        rz = float(rng.uniform(0.3, 0.55)) * (h - ph)
        rx = float(rng.uniform(0.45, 0.75)) * fr
        cx = float(rng.uniform(-1, 1)) * (fr - rx)
        cy = float(rng.uniform(-1, 1)) * (fr - rx)
        cz = float(rng.uniform(ph + rz * 0.6, h - rz))
        b.sphere((cx, cy, cz), (rx, rx, rz), "leaves", _tint(rng, 0.25))
    return []


def cardboard_boxes(
    b: MeshBuilder, rng: np.random.Generator, lib: MaterialLibrary, w: float, d: float, h: float
) -> list[Support]:
    """A stack of 1-2 cardboard boxes, each smaller than the one below. Size ``w`` × ``d`` × ``h`` m."""
    n = int(rng.integers(1, 3))
    z = 0.0
    sw, sd = w, d
    for _k in range(n):
        bh = h / n
        b.box(
            (0, 0, z + bh / 2),
            (sw, sd, bh),
            "cardboard",
            _tint(rng, 0.1),
            skip=("bottom",),
            uv0=(float(rng.random()), 0),
        )
        z += bh
        sw, sd = sw * float(rng.uniform(0.7, 0.95)), sd * float(rng.uniform(0.7, 0.95))
    return []


# small objects on a support surface: (name, builder(b, rng, lib) -> (w, d, h))
def _mug(b, rng, lib):
    r, h = float(rng.uniform(0.035, 0.05)), float(rng.uniform(0.08, 0.11))
    b.frustum(
        (0, 0, 0),
        r,
        r,
        h,
        _pick(rng, ["white", "metal"] + lib.names("tiles_")),
        _tint(rng, 0.3),
        caps=(True, True),
        segments=12,
    )
    return 2 * r, 2 * r, h


def _bottle(b, rng, lib):
    r, h = float(rng.uniform(0.03, 0.045)), float(rng.uniform(0.18, 0.3))
    mat = _pick(
        rng,
        ["leaves", "metal", "white", "image_coffee"]
        if "image_coffee" in lib.materials
        else ["leaves", "metal", "white"],
    )
    b.frustum((0, 0, 0), r, r, h * 0.65, mat, _tint(rng, 0.3), segments=12)
    b.frustum((0, 0, h * 0.65), r, r * 0.35, h * 0.25, mat, _tint(rng, 0.3), caps=(False, False), segments=12)
    b.frustum((0, 0, h * 0.9), r * 0.35, r * 0.35, h * 0.1, "metal", segments=8)
    return 2 * r, 2 * r, h


def _book_stack(b, rng, lib):
    w, d = float(rng.uniform(0.15, 0.25)), float(rng.uniform(0.2, 0.3))
    z = 0.0
    for _k in range(int(rng.integers(1, 5))):
        t = float(rng.uniform(0.02, 0.05))
        img = lib.names("image_")
        b.box(
            (float(rng.uniform(-0.01, 0.01)), float(rng.uniform(-0.01, 0.01)), z + t / 2),
            (w - 0.02, d - 0.02, t),
            {"default": "white", "top": _pick(rng, img) if img else "books"},
            skip=("bottom",),
        )
        z += t
    return w, d, z


def _small_box(b, rng, lib):
    w, d, h = (float(v) for v in rng.uniform([0.08, 0.08, 0.04], [0.3, 0.25, 0.2]))
    b.box(
        (0, 0, h / 2),
        (w, d, h),
        _pick(rng, ["cardboard", "speckle", "metal"] + lib.names("fabric_") + lib.names("image_")),
        _tint(rng),
        skip=("bottom",),
    )
    return w, d, h


def _bowl(b, rng, lib):
    r = float(rng.uniform(0.07, 0.14))
    h = r * 0.6
    b.frustum(
        (0, 0, 0),
        r * 0.55,
        r,
        h,
        _pick(rng, ["white", "speckle"] + lib.names("tiles_")),
        _tint(rng, 0.2),
        caps=(True, True),
    )
    return 2 * r, 2 * r, h


def _laptop(b, rng, lib):
    w, d = float(rng.uniform(0.3, 0.36)), float(rng.uniform(0.22, 0.25))
    b.box((0, 0, 0.01), (w, d, 0.02), "metal", skip=("bottom",))
    img = lib.names("image_")
    ang = math.radians(rng.uniform(95, 115))
    T = _translate(0, d / 2, 0.02) @ np.array(
        [[1, 0, 0, 0], [0, math.cos(ang), -math.sin(ang), 0], [0, math.sin(ang), math.cos(ang), 0], [0, 0, 0, 1]]
    )
    with b.frame(T):
        b.box(
            (0, -d / 2, 0.005),
            (w, d, 0.01),
            {"default": "metal", "top": _pick(rng, img) if img else "white"},
            skip=(),
            emit=0.0,
        )
    return w, d + 0.01, 0.02 + d * math.sin(ang)


def _table_lamp(b, rng, lib):
    r, h = float(rng.uniform(0.1, 0.16)), float(rng.uniform(0.35, 0.55))
    b.frustum((0, 0, 0), r * 0.6, r * 0.5, 0.03, "metal")
    b.frustum((0, 0, 0.03), 0.01, 0.01, h - 0.23, "metal", caps=(False, False), segments=8)
    b.frustum(
        (0, 0, h - 0.2), r, r * 0.6, 0.2, _pick(rng, ["white"] + lib.names("fabric_")), emit=0.6, caps=(False, False)
    )
    return 2 * r, 2 * r, h


def _small_plant(b, rng, lib):
    r = float(rng.uniform(0.06, 0.1))
    b.frustum(
        (0, 0, 0),
        r * 0.8,
        r,
        r * 1.5,
        _pick(rng, ["white", "cardboard"] + lib.names("tiles_")),
        _tint(rng),
        caps=(False, True),
        segments=12,
    )
    b.sphere((0, 0, r * 1.5 + r * 0.9), (r * 1.2, r * 1.2, r), "leaves", _tint(rng, 0.2))
    return 2.4 * r, 2.4 * r, r * 3.4


def _wheel(b: MeshBuilder, centre: tuple[float, float, float], r: float, spokes: int) -> None:
    """Bicycle wheel in the local x-z plane: tyre and rim as rings of tubes, hub and spokes."""
    cx, cy, cz = centre
    ring = np.linspace(0, 2 * np.pi, 25)
    for rr, rad, mat in ((r, 0.017, "speckle"), (r - 0.03, 0.006, "metal")):
        pts = [(cx + rr * math.cos(t), cy, cz + rr * math.sin(t)) for t in ring]
        for p, q in zip(pts[:-1], pts[1:]):
            b.tube(p, q, rad, mat, (0.25, 0.25, 0.25) if mat == "speckle" else (1, 1, 1))
    b.tube((cx, cy - 0.05, cz), (cx, cy + 0.05, cz), 0.02, "metal", caps=True)
    for k in range(spokes):
        t = 2 * np.pi * k / spokes
        side = 0.02 if k % 2 else -0.02
        b.tube(
            (cx, cy + side, cz),
            (cx + (r - 0.03) * math.cos(t), cy, cz + (r - 0.03) * math.sin(t)),
            0.0015,
            "metal",
            segments=4,
        )


def bicycle(
    b: MeshBuilder, rng: np.random.Generator, lib: MaterialLibrary, w: float, d: float, h: float
) -> list[Support]:
    """Bicycle along x: two spoked wheels, a diamond frame of tubes, fork, handlebar and saddle. Size ``w`` × ``d`` × ``h`` m."""
    r = min(0.36, h * 0.36)
    xr, xf = -w / 2 + r, w / 2 - r
    z = r
    col = np.asarray(_tint(rng, 0.5)) * rng.uniform(0.3, 1.0)
    mat = _pick(rng, ["metal", "white"])
    spokes = int(rng.integers(12, 33))
    _wheel(b, (xr, 0.0, z), r, spokes)
    _wheel(b, (xf, 0.0, z), r, spokes)
    bb = (xr + 0.42 * (xf - xr), 0.0, z - 0.05)  # bottom bracket
    seat = (bb[0] - 0.12, 0.0, h - 0.12)
    head = (xf - 0.12, 0.0, h - 0.1)
    for p, q in ((bb, seat), (seat, head), (bb, head), (bb, (xr, 0.0, z)), (seat, (xr, 0.0, z)), (head, (xf, 0.0, z))):
        b.tube(p, q, float(rng.uniform(0.012, 0.02)), mat, col)
    top = (head[0] - 0.03, 0.0, h)
    b.tube(head, top, 0.013, "metal")
    bar = float(rng.uniform(0.22, d / 2))
    b.tube((top[0], -bar, top[2]), (top[0], bar, top[2]), 0.011, "metal")
    b.tube(seat, (seat[0], 0.0, seat[2] + 0.06), 0.012, "metal")
    b.box((seat[0], 0.0, seat[2] + 0.075), (0.24, 0.1, 0.04), "speckle", (0.2, 0.2, 0.2), skip=())
    return []


def bar_stool(
    b: MeshBuilder, rng: np.random.Generator, lib: MaterialLibrary, w: float, d: float, h: float
) -> list[Support]:
    """Bar stool: round seat on 3-4 splayed thin legs joined by a foot ring. Size ``w`` × ``d`` × ``h`` m."""
    n = int(rng.integers(3, 5))
    r_top, r_foot = w * 0.3, w / 2 - 0.015
    leg_r = float(rng.uniform(0.008, 0.015))
    mat = _pick(rng, ["metal"] + lib.names("wood_"))
    for k in range(n):
        t = 2 * np.pi * k / n
        foot = (r_foot * math.cos(t), r_foot * math.sin(t), 0.0)
        b.tube(foot, (r_top * math.cos(t), r_top * math.sin(t), h - 0.04), leg_r, mat)
    zr = h * float(rng.uniform(0.3, 0.4))
    rr = r_foot + (r_top - r_foot) * zr / h
    ring = [(rr * math.cos(t), rr * math.sin(t), zr) for t in np.linspace(0, 2 * np.pi, 17)]
    for p, q in zip(ring[:-1], ring[1:]):
        b.tube(p, q, leg_r * 0.7, mat, segments=4)
    b.frustum(
        (0, 0, h - 0.04), w * 0.4, w * 0.42, 0.04, _pick(rng, lib.names("fabric_") + lib.names("wood_")), _tint(rng)
    )
    return []


def coat_stand(
    b: MeshBuilder, rng: np.random.Generator, lib: MaterialLibrary, w: float, d: float, h: float
) -> list[Support]:
    """Coat stand: a pole on 3-4 splayed feet with 4-8 hooks near the top. Size ``w`` × ``d`` × ``h`` m."""
    mat = _pick(rng, ["metal"] + lib.names("wood_"))
    pr = float(rng.uniform(0.012, 0.022))
    b.tube((0, 0, 0.02), (0, 0, h), pr, mat, caps=True)
    n = int(rng.integers(3, 5))
    for k in range(n):
        t = 2 * np.pi * k / n
        b.tube((0, 0, 0.25), (w / 2 * math.cos(t), w / 2 * math.sin(t), 0.0), pr * 0.8, mat)
    for k in range(int(rng.integers(4, 9))):
        t = 2 * np.pi * k / 8 + float(rng.uniform(-0.2, 0.2))
        z = h - float(rng.uniform(0.05, 0.25))
        b.tube((0, 0, z - 0.08), (0.16 * math.cos(t), 0.16 * math.sin(t), z), pr * 0.5, mat, segments=4)
    return []


def wire_rack(
    b: MeshBuilder, rng: np.random.Generator, lib: MaterialLibrary, w: float, d: float, h: float
) -> list[Support]:
    """Open wire shelving: four corner posts and 3-5 shelves of parallel wires. Size ``w`` × ``d`` × ``h`` m."""
    post = float(rng.uniform(0.008, 0.014))
    wire = float(rng.uniform(0.002, 0.004))
    gap = float(rng.uniform(0.02, 0.05))
    tint = _tint(rng, 0.1) if rng.random() < 0.5 else (0.25, 0.25, 0.25)
    hx, hy = w / 2 - post, d / 2 - post
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.tube((sx * hx, sy * hy, 0.0), (sx * hx, sy * hy, h), post, "metal", tint)
    levels = np.linspace(0.12, h - 0.02, int(rng.integers(3, 6)))
    for z in levels:
        for sy in (-1, 1):
            b.tube((-hx, sy * hy, z), (hx, sy * hy, z), wire * 1.5, "metal", tint, segments=4)
        for x in np.arange(-hx, hx + 1e-6, gap):
            b.tube((x, -hy, z), (x, hy, z), wire, "metal", tint, segments=4)
    return [(0.0, 0.0, hx, hy, float(z) + wire) for z in levels]


def slatted_screen(
    b: MeshBuilder, rng: np.random.Generator, lib: MaterialLibrary, w: float, d: float, h: float
) -> list[Support]:
    """Room divider or railing: a frame of vertical slats 1-3 cm wide, 3-10 cm apart. Size ``w`` × ``d`` × ``h`` m."""
    mat = _pick(rng, ["metal", "white"] + lib.names("wood_"))
    tint = _tint(rng, 0.3)
    slat = float(rng.uniform(0.01, 0.03))
    pitch = slat + float(rng.uniform(0.03, 0.1))
    fr = 0.04
    for x in (-w / 2 + fr / 2, w / 2 - fr / 2):
        b.box((x, 0, h / 2), (fr, d, h), mat, tint)
    for z in (0.06, h - 0.03):
        b.box((0, 0, z), (w - 2 * fr, d, 0.05), mat, tint, skip=())
    for x in np.arange(-w / 2 + fr + pitch / 2, w / 2 - fr, pitch):
        b.box((float(x), 0, h / 2), (slat, min(d, slat), h - 0.1), mat, tint, skip=("bottom", "top"))
    return []


CLUTTER: list[tuple[str, Callable]] = [
    ("mug", _mug),
    ("bottle", _bottle),
    ("book_stack", _book_stack),
    ("small_box", _small_box),
    ("bowl", _bowl),
    ("laptop", _laptop),
    ("table_lamp", _table_lamp),
    ("small_plant", _small_plant),
]

# name -> (builder, size ranges (w, d, h) low/high, against a wall?, clutter on top?)
FURNITURE: dict[str, tuple[Callable, tuple, tuple, bool, bool]] = {
    "table": (table, (0.8, 0.6, 0.7), (1.8, 1.0, 0.78), False, True),
    "coffee_table": (table, (0.7, 0.45, 0.38), (1.2, 0.7, 0.48), False, True),
    "desk": (desk, (1.0, 0.55, 0.72), (1.6, 0.8, 0.77), True, True),
    "chair": (chair, (0.42, 0.42, 0.8), (0.5, 0.5, 1.0), False, False),
    "shelf": (shelf, (0.6, 0.28, 1.0), (1.2, 0.38, 2.0), True, True),
    "cabinet": (cabinet, (0.5, 0.4, 0.7), (1.4, 0.6, 1.0), True, True),
    "wardrobe": (cabinet, (0.8, 0.5, 1.8), (1.6, 0.65, 2.2), True, False),
    "bed": (bed, (0.9, 1.9, 0.8), (1.8, 2.1, 1.1), True, False),
    "sofa": (sofa, (1.5, 0.8, 0.75), (2.3, 0.95, 0.9), True, False),
    "floor_lamp": (floor_lamp, (0.3, 0.3, 1.4), (0.44, 0.44, 1.8), False, False),
    "plant": (plant, (0.35, 0.35, 0.6), (0.7, 0.7, 1.5), False, False),
    "boxes": (cardboard_boxes, (0.3, 0.3, 0.25), (0.7, 0.6, 0.8), False, False),
    # thin structures (the "thin" object set)
    "bicycle": (bicycle, (1.6, 0.45, 0.95), (1.8, 0.6, 1.1), False, False),
    "bar_stool": (bar_stool, (0.38, 0.38, 0.6), (0.48, 0.48, 0.8), False, False),
    "coat_stand": (coat_stand, (0.4, 0.4, 1.65), (0.55, 0.55, 1.9), False, False),
    "wire_rack": (wire_rack, (0.6, 0.3, 0.9), (1.2, 0.45, 1.8), True, True),
    "slatted_screen": (slatted_screen, (0.9, 0.04, 0.9), (2.0, 0.06, 1.9), False, False),
}

#: Furniture of the "thin" object set: rods, wires, spokes and slats a few pixels wide or less.
THIN_OBJECTS = ("bicycle", "bar_stool", "coat_stand", "wire_rack", "slatted_screen")
#: Object sets of :func:`make_room`: ``"standard"``, or ``"thin"`` (standard plus thin structures).
OBJECT_SETS = ("standard", "thin")

ROOM_TYPES: dict[str, list[str]] = {
    "Bedroom / Hotel": ["bed", "wardrobe", "cabinet", "desk", "chair", "shelf", "plant", "floor_lamp", "boxes"],
    "Living room / Lounge": [
        "sofa",
        "coffee_table",
        "shelf",
        "cabinet",
        "table",
        "chair",
        "chair",
        "plant",
        "floor_lamp",
        "boxes",
        "plant",
    ],
    "Office": ["desk", "chair", "desk", "chair", "shelf", "shelf", "cabinet", "plant", "boxes", "boxes"],
    "Kitchen": ["table", "chair", "chair", "chair", "cabinet", "cabinet", "shelf", "plant", "boxes"],
    "Apartment": ["sofa", "table", "chair", "chair", "bed", "shelf", "cabinet", "plant", "floor_lamp", "boxes"],
}


def _wall_frame(k: int, W: float, D: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Wall k: origin, along-wall unit vector, inward normal (all 3D), length."""
    o = [np.array([0.0, 0, 0]), np.array([W, 0.0, 0]), np.array([W, D, 0.0]), np.array([0.0, D, 0])][k]
    a = [np.array([1.0, 0, 0]), np.array([0.0, 1, 0]), np.array([-1.0, 0, 0]), np.array([0.0, -1, 0])][k]
    n = np.array([-a[1], a[0], 0.0])
    return o, a, n, (W if k % 2 == 0 else D)


def _wall_yaw(k: int) -> float:
    """Yaw that turns a local object whose back is +y into one whose back is against wall k."""
    return [math.pi, -math.pi / 2, 0.0, math.pi / 2][k]


def _build_walls(b: MeshBuilder, rng, lib, W, D, H, openings: list[dict], wall_mats: list[str]) -> list[Box3]:
    """Walls with recessed openings, baseboards; returns boxes of things protruding into the room."""
    up = np.array([0.0, 0, 1])
    boxes: list[Box3] = []
    base_h, base_t = 0.08, 0.012
    base_mat = _pick(rng, ["white"] + lib.names("wood_"))
    for k in range(4):
        o, a, n, L = _wall_frame(k, W, D)
        mat = wall_mats[k]
        ops = sorted((op for op in openings if op["wall"] == k), key=lambda op: op["s0"])
        cur = 0.0
        segments = []
        for op in ops:
            s0, s1, z0, z1, e = op["s0"], op["s1"], op["z0"], op["z1"], op["depth"]
            if s0 > cur:
                segments.append((cur, s0))
            b.quad(o + a * s0, a * (s1 - s0), up * z0, mat, uv0=(s0 / 1.5, 0)) if z0 > 0 else None
            b.quad(o + a * s0 + up * z1, a * (s1 - s0), up * (H - z1), mat, uv0=(s0 / 1.5, z1 / 1.5))
            # recess: jambs, sill, lintel, back
            jamb = op.get("jamb_mat", mat)
            p00 = o + a * s0 + up * z0
            b.quad(p00, -n * e, up * (z1 - z0), jamb)
            b.quad(o + a * s1 + up * z0, up * (z1 - z0), -n * e, jamb)
            b.quad(p00, a * (s1 - s0), -n * e, op.get("sill_mat", jamb))  # sill / threshold floor
            b.quad(o + a * s0 + up * z1, -n * e, a * (s1 - s0), jamb)
            back = o + a * s0 + up * z0 - n * e
            b.quad(back, a * (s1 - s0), up * (z1 - z0), op["back_mat"], emit=op.get("emit", 0.0))
            if op["kind"] == "door":
                hs = s0 + (s1 - s0) * 0.88
                with b.frame(np.eye(4)):
                    c = o + a * hs + up * 1.0 - n * (e - 0.03)
                    R = np.eye(4)
                    R[:3, 0], R[:3, 1], R[:3, 2] = a, n, up
                    R[:3, 3] = c
                    with b.frame(R):
                        b.box((0, 0, 0), (0.12, 0.06, 0.025), "metal", skip=())
                # door panel frame lines
                for frac in (0.25, 0.62):
                    R = np.eye(4)
                    R[:3, 0], R[:3, 1], R[:3, 2] = a, n, up
                    R[:3, 3] = o + a * (s0 + s1) / 2 + up * (z1 * frac + 0.2) - n * (e - 0.005)
                    with b.frame(R):
                        b.box(
                            (0, 0, 0),
                            ((s1 - s0) * 0.7, 0.01, z1 * 0.3),
                            op["back_mat"],
                            (0.85, 0.85, 0.85),
                            skip=("front",),
                        )
            else:  # window mullions in front of the pane
                R = np.eye(4)
                R[:3, 0], R[:3, 1], R[:3, 2] = a, n, up
                R[:3, 3] = o + a * (s0 + s1) / 2 + up * (z0 + z1) / 2 - n * (e - 0.03)
                with b.frame(R):
                    b.box((0, 0, 0), (0.04, 0.04, z1 - z0), "white", skip=())
                    b.box((0, 0, 0), (s1 - s0, 0.04, 0.04), "white", skip=())
            cur = s1
        if cur < L:
            segments.append((cur, L))
        for s0, s1 in segments:
            b.quad(o + a * s0, a * (s1 - s0), up * H, mat, uv0=(s0 / 1.5, 0))
        # baseboards along the wall except across doors
        cur = 0.0
        door_spans = [(op["s0"], op["s1"]) for op in ops if op["kind"] == "door"] + [(L, L)]
        for ds0, ds1 in door_spans:
            s0, s1 = cur + (base_t if cur == 0 else 0), ds0 - (base_t if ds0 == L else 0)
            if s1 - s0 > 0.05:
                R = np.eye(4)
                R[:3, 0], R[:3, 1], R[:3, 2] = a, n, up
                R[:3, 3] = o + a * (s0 + s1) / 2 + n * base_t / 2 + up * base_h / 2
                with b.frame(R):
                    b.box(
                        (0, 0, 0), (s1 - s0, base_t, base_h), base_mat, skip=("bottom", "front")
                    )  # local -y lies on the wall
            cur = ds1
    return boxes


# ----------------------------------------------------------------------------------------------
# Room generation. make_room runs the steps below in a fixed order on one random stream
# (np.random.default_rng([seed, 0])): every step draws its numbers in the order it always has,
# so a seed keeps giving the same room.
# ----------------------------------------------------------------------------------------------


@dataclass
class _Layout:
    """What the steps of :func:`make_room` share: the random stream, the mesh being built, the room
    size (m) and everything placed so far."""

    rng: np.random.Generator
    lib: MaterialLibrary
    b: MeshBuilder
    W: float
    D: float
    H: float
    openings: list[dict] = field(default_factory=list)
    placed: list[Box3] = field(default_factory=list)  # furniture and paintings (camera obstacles)
    blockers: list[Box3] = field(default_factory=list)  # everything new objects must not overlap
    supports: list[tuple[np.ndarray, Support, Box3]] = field(default_factory=list)  # (world_T_local, support, parent)
    clutter: list[Box3] = field(default_factory=list)  # small objects on supports
    lights: list[Light] = field(default_factory=list)

    def fits(self, box: Box3) -> bool:
        """True if ``box`` is inside the room, below the ceiling (5 cm gap) and clear (2 cm) of
        every blocker."""
        corners = box.corners2d()
        if (
            corners.min() < -1e-9
            or corners[:, 0].max() > self.W + 1e-9
            or corners[:, 1].max() > self.D + 1e-9
            or box.z1 > self.H - 0.05
        ):
            return False
        return not any(box.overlaps(o, margin=0.02) for o in self.blockers)


def _room_shape(rng: np.random.Generator, size: str = "standard") -> tuple[float, float, float]:
    """(W, D, H) metres. ``"standard"``: 3-8 m across with the diagonal under 9.5 m (depth stays
    inside ScanNet's 10 m), 2.4-3 m high. ``"large"``: open-plan spaces and halls, 5-12 m across
    with the diagonal under 14 m, 2.6-3.6 m high, so that far surfaces (5-12 m) are common."""
    lo, hi, diag, h = _ROOM_SHAPES[size]
    while True:
        W, D = (float(v) for v in rng.uniform(lo, hi, 2))
        if math.hypot(W, D) < diag:
            break
    H = float(rng.uniform(*h))
    return W, D, H


def _floor_and_ceiling(lay: _Layout) -> str:
    """Floor and ceiling quads; returns the floor material (door thresholds use it too)."""
    rng, lib, W, D, H = lay.rng, lay.lib, lay.W, lay.D, lay.H
    floor_mat = _pick(rng, lib.names("wood_") + lib.names("tiles_") + ["carpet"])
    lay.b.quad((0, 0, 0), (W, 0, 0), (0, D, 0), floor_mat, _tint(rng, 0.08))
    lay.b.quad((0, D, H), (W, 0, 0), (0, -D, 0), "plaster_ceiling")
    return floor_mat


def _wall_materials(rng: np.random.Generator, lib: MaterialLibrary) -> list[str]:
    """Materials of walls 0..3: plaster, with a 60 % chance of one accent wall."""
    wall_mats = ["plaster_wall"] * 4
    if rng.random() < 0.6:
        wall_mats[int(rng.integers(4))] = _pick(
            rng, ["plaster_accent"] + [n for n in ("brick",) if n in lib.materials] + lib.names("tiles_")[:1]
        )
    return wall_mats


def _opening_span(lay: _Layout, k: int, width: float, z0: float, z1: float, kind: str) -> dict | None:
    """A free span of ``width`` m on wall ``k`` (30 cm from corners and other openings), as an
    opening dict, or None after 20 tries."""
    L = (lay.W, lay.D, lay.W, lay.D)[k]
    for _ in range(20):
        s0 = float(lay.rng.uniform(0.3, L - width - 0.3)) if L - width - 0.6 > 0 else None
        if s0 is None:
            return None
        s1 = s0 + width
        if all(op["wall"] != k or s1 + 0.3 < op["s0"] or s0 > op["s1"] + 0.3 for op in lay.openings):
            return {"wall": k, "s0": s0, "s1": s1, "z0": z0, "z1": z1, "kind": kind}
    return None


def _place_openings(lay: _Layout, floor_mat: str) -> None:
    """One door and 1-2 windows (photos seen through them), on non-overlapping wall spans."""
    rng, lib, H = lay.rng, lay.lib, lay.H
    door_wall = int(rng.integers(4))
    door = _opening_span(
        lay, door_wall, float(rng.uniform(0.8, 0.95)), 0.0, float(rng.uniform(2.0, min(2.15, H - 0.2))), "door"
    )
    if door:
        door.update(
            depth=float(rng.uniform(0.08, 0.15)),
            back_mat=_pick(rng, lib.names("wood_") + ["white"]),
            jamb_mat="white",
            sill_mat=floor_mat,
        )
        lay.openings.append(door)
    photos = [
        n
        for n in lib.names("image_")
        if n
        in (
            "image_rocket",
            "image_astronaut",
            "image_coffee",
            "image_chelsea",
            "image_camera",
            "image_hubble_deep_field",  # (not the motorcycle photo: it is validation-only, see textures)
        )
    ] or ["white"]
    for _ in range(int(rng.integers(1, 3))):
        k = int(rng.integers(4))
        z0 = float(rng.uniform(0.75, 1.0))
        win = _opening_span(
            lay, k, float(rng.uniform(0.7, 1.6)), z0, float(min(H - 0.25, z0 + rng.uniform(0.9, 1.4))), "window"
        )
        if win:
            win.update(
                depth=float(rng.uniform(0.15, 0.25)),
                back_mat=_pick(rng, photos),
                emit=2.5,
                jamb_mat="white",
                sill_mat=_pick(rng, ["white", "speckle"]),
            )
            lay.openings.append(win)


def _opening_keepouts(openings: list[dict], W: float, D: float) -> list[Box3]:
    """Boxes in front of each opening that furniture must leave free (1 m before a door, 35 cm
    before a window)."""
    keepout: list[Box3] = []
    for op in openings:
        o, a, n, _ = _wall_frame(op["wall"], W, D)
        mid = o + a * (op["s0"] + op["s1"]) / 2
        w2 = (op["s1"] - op["s0"]) / 2
        depth = 1.0 if op["kind"] == "door" else 0.35
        c = mid + n * depth / 2
        yaw = math.atan2(a[1], a[0])
        keepout.append(
            Box3(
                float(c[0]),
                float(c[1]),
                w2 + 0.1,
                depth / 2,
                yaw,
                op["z0"] - (0.0 if op["kind"] == "door" else 0.05),
                op["z1"],
                "keepout",
            )
        )
    return keepout


def _object_pose(lay: _Layout, on_wall: bool, near: Box3 | None, w: float, d: float) -> tuple[np.ndarray, float] | None:
    """One random try at a pose for a ``w`` × ``d`` m object: centre [3] (floor, m) and yaw
    (rad); against a wall, around the table ``near``, or anywhere. None: the wall is too short."""
    rng, W, D = lay.rng, lay.W, lay.D
    base_gap = 0.015
    if on_wall:
        k = int(rng.integers(4))
        o, a, n, L = _wall_frame(k, W, D)
        if L < w + 0.1:
            return None
        s = float(rng.uniform(w / 2 + 0.02, L - w / 2 - 0.02))
        c = o + a * s + n * (base_gap + d / 2)
        yaw = _wall_yaw(k)
    elif near is not None:  # chairs around a table
        side = int(rng.integers(4))
        ang = near.yaw + side * math.pi / 2
        reach = (near.hy if side % 2 == 0 else near.hx) + d / 2 - float(rng.uniform(0.0, 0.2))
        along = float(rng.uniform(-0.4, 0.4)) * (near.hx if side % 2 == 0 else near.hy)
        dirv = np.array([-math.sin(ang), -math.cos(ang)])
        perp = np.array([dirv[1], -dirv[0]])
        c2 = np.array([near.cx, near.cy]) + dirv * reach + perp * along
        c = np.array([c2[0], c2[1], 0.0])
        # chair back (+y local) away from the table
        yaw = math.atan2(-dirv[0], dirv[1]) + math.pi + float(rng.uniform(-0.3, 0.3))
    else:
        c = np.array([rng.uniform(0, W), rng.uniform(0, D), 0.0])
        yaw = float(rng.choice([0, math.pi / 2, math.pi, -math.pi / 2])) + (
            float(rng.normal(0, 0.25)) if rng.random() < 0.5 else 0.0
        )
    return c, yaw


def _add_object(lay: _Layout, kind: str, near: Box3 | None = None) -> Box3 | None:
    """Build one piece of furniture of ``kind`` (:data:`FURNITURE`) at the first of 40 random
    poses where it fits; returns its box, or None if none fits."""
    rng = lay.rng
    fn, lo, hi, on_wall, has_top = FURNITURE[kind]
    w, d, h = (float(v) for v in rng.uniform(lo, hi))
    h = min(h, lay.H - 0.2)
    for _ in range(40):
        pose = _object_pose(lay, on_wall, near, w, d)
        if pose is None:
            continue
        c, yaw = pose
        box = Box3(float(c[0]), float(c[1]), w / 2, d / 2, float(yaw), 0.0, h, kind)
        if not lay.fits(box):
            continue
        T = _translate(c[0], c[1], 0.0) @ _rot_z(yaw)
        with lay.b.frame(T):
            sup = fn(lay.b, rng, lay.lib, w, d, h)
        lay.placed.append(box)
        lay.blockers.append(box)
        if has_top:
            lay.supports.extend((T, s, box) for s in sup)
        return box
    return None


def _place_furniture(lay: _Layout, scene_type: str) -> None:
    """The furniture of :data:`ROOM_TYPES` ``scene_type`` (about one item per 1.3-2.2 m² of floor,
    extras when the list runs out); chairs go around the last table with 80 % chance."""
    rng = lay.rng
    items = list(ROOM_TYPES[scene_type])
    area = lay.W * lay.D
    n_items = int(np.clip(round(area / rng.uniform(1.3, 2.2)), 4, len(items) + 5))
    extra = ["boxes", "plant", "chair", "shelf", "cabinet"]
    order = items[:n_items] + [_pick(rng, extra) for _ in range(max(0, n_items - len(items)))]
    last_table = None
    for kind in order:
        near = last_table if kind == "chair" and last_table is not None and rng.random() < 0.8 else None
        box = _add_object(lay, kind, near)
        if box is not None and kind in ("table", "coffee_table", "desk"):
            last_table = box


def _place_thin_objects(lay: _Layout) -> None:
    """Thin structures (:data:`THIN_OBJECTS`), about one per 4-7 m² of floor (2-8), between the furniture."""
    rng = lay.rng
    n = int(np.clip(round(lay.W * lay.D / rng.uniform(4.0, 7.0)), 2, 8))
    for _ in range(n):
        _add_object(lay, _pick(rng, THIN_OBJECTS))


def _place_clutter(lay: _Layout) -> None:
    """0-3 small objects (:data:`CLUTTER`) on every support surface; each item's world box (a
    circle-bounding square) may touch only its support."""
    rng, lib, b = lay.rng, lay.lib, lay.b
    for T, (sx, sy, hx, hy, z), parent in lay.supports:
        for _ in range(int(rng.integers(0, 4))):
            name, fn = CLUTTER[int(rng.integers(len(CLUTTER)))]
            sub = MeshBuilder(lib)
            w, d, h = fn(sub, rng, lib)
            r = math.hypot(w, d) / 2
            if r > min(hx, hy) or z + h > lay.H - 0.1:
                continue
            px, py = float(rng.uniform(sx - hx + r, sx + hx - r)), float(rng.uniform(sy - hy + r, sy + hy - r))
            Tw = T @ _translate(px, py, z) @ _rot_z(float(rng.uniform(-math.pi, math.pi)))
            box = Box3(float(Tw[0, 3]), float(Tw[1, 3]), r, r, 0.0, z, z + h, "clutter")
            if any(box.overlaps(o, margin=0.01) for o in lay.clutter + lay.blockers if o is not parent):
                continue
            for chunk in sub._chunks:
                pos = chunk[0].astype(np.float64) @ Tw[:3, :3].T + Tw[:3, 3]
                nrm = chunk[1].astype(np.float64) @ Tw[:3, :3].T
                b._chunks.append((pos.astype(np.float32), nrm.astype(np.float32)) + tuple(chunk[2:]))
            lay.clutter.append(box)


def _hang_paintings(lay: _Layout) -> None:
    """1-4 framed pictures (0.3-1.1 m wide) on free wall space, bottom edge at least 0.9 m up."""
    rng, lib, b, H = lay.rng, lay.lib, lay.b, lay.H
    images = lib.names("image_")
    for _ in range(int(rng.integers(1, 5))):
        if not images:
            break
        k = int(rng.integers(4))
        o, a, n, L = _wall_frame(k, lay.W, lay.D)
        pw, ph = float(rng.uniform(0.3, 1.1)), float(rng.uniform(0.3, 0.9))
        if L < pw + 0.4:
            continue
        s = float(rng.uniform(pw / 2 + 0.2, L - pw / 2 - 0.2))
        zc = float(rng.uniform(max(1.1, ph / 2 + 0.9), min(H - 0.2 - ph / 2, 1.9)))
        if zc - ph / 2 < 0.9:
            continue
        t = 0.025
        c = o + a * s + n * (t / 2)
        box = Box3(
            float(c[0]), float(c[1]), pw / 2, t / 2, math.atan2(a[1], a[0]), zc - ph / 2, zc + ph / 2, "painting"
        )
        if any(box.overlaps(o2, margin=0.02) for o2 in lay.blockers + lay.clutter):
            continue
        R = np.eye(4)
        R[:3, 0], R[:3, 1], R[:3, 2] = a, -n, np.array([0.0, 0, 1])
        R[:3, 3] = (c[0], c[1], zc)
        with b.frame(R):
            frame_mat = _pick(rng, lib.names("wood_") + ["metal", "white"])
            b.box((0, 0, 0), (pw, t, ph), {"default": frame_mat, "front": _pick(rng, images)}, skip=("back",))
        lay.blockers.append(box)
        lay.placed.append(box)


def _lay_rug(lay: _Layout) -> None:
    """With 60 % chance a rug (1-2.5 m × 0.7-1.8 m, 8 mm thick) in free floor space; the camera
    may walk over it, so it is a blocker but no obstacle."""
    rng, lib = lay.rng, lay.lib
    if rng.random() < 0.6:
        for _ in range(30):
            rw, rd = float(rng.uniform(1.0, 2.5)), float(rng.uniform(0.7, 1.8))
            c = (float(rng.uniform(0, lay.W)), float(rng.uniform(0, lay.D)))
            box = Box3(c[0], c[1], rw / 2, rd / 2, 0.0, 0.0, 0.008, "rug")
            if lay.fits(box) and box.corners2d().min() > 0.1:
                mat = _pick(rng, lib.names("fabric_") + ["carpet"] + lib.names("image_")[:3])
                lay.b.box((c[0], c[1], 0.004), (rw, rd, 0.008), mat, skip=("bottom",))
                lay.blockers.append(box)
                break


def _add_lights(lay: _Layout) -> None:
    """1-3 ceiling lights (emissive fixture on the ceiling, point light 12 cm below it, about one
    per 8-16 m²), then a light in each floor lamp and in front of each window, 4 at most."""
    rng, W, D, H, lights = lay.rng, lay.W, lay.D, lay.H, lay.lights
    n_ceiling = int(np.clip(round(W * D / rng.uniform(8, 16)), 1, 3))
    warm = rng.random() < 0.5
    for _i in range(n_ceiling):
        for _ in range(20):
            x = float(rng.uniform(0.2, 0.8) * W)
            y = float(rng.uniform(0.2, 0.8) * D)
            if all(math.hypot(x - l.position[0], y - l.position[1]) > 1.2 for l in lights):
                break
        r = float(rng.uniform(0.12, 0.25))
        fh = float(rng.uniform(0.04, 0.1))
        lay.b.frustum((x, y, H - fh), r * 0.8, r, fh, "white", emit=3.0, caps=(True, False))
        col = (1.0, 0.86, 0.7) if warm else (1.0, 0.97, 0.93)
        lights.append(Light((x, y, H - fh - 0.12), col, float(rng.uniform(2.0, 4.0))))
    for box in lay.placed:
        if box.kind == "floor_lamp" and len(lights) < 4:
            lights.append(Light((box.cx, box.cy, box.z1 - 0.15), (1.0, 0.8, 0.6), float(rng.uniform(0.4, 0.8))))
    for op in lay.openings:
        if op["kind"] == "window" and len(lights) < 4:
            o, a, n, _ = _wall_frame(op["wall"], W, D)
            p = o + a * (op["s0"] + op["s1"]) / 2 + np.array([0, 0, (op["z0"] + op["z1"]) / 2]) + n * 0.25
            lights.append(Light(tuple(float(v) for v in p), (0.85, 0.92, 1.0), float(rng.uniform(0.8, 2.0))))


def make_room(seed: int, texture_size: int = 256, size: str = "standard", objects: str = "standard") -> Room:
    """Generate the room for ``seed`` (deterministic): layout, furniture, lights, textures.

    ``texture_size``: side of every texture in pixels; ``size``: one of :data:`ROOM_SIZES`
    (``"standard"`` rooms 3-8 m across, ``"large"`` spaces 5-12 m across; furniture and lights
    scale with the floor area); ``objects``: one of :data:`OBJECT_SETS` (``"thin"`` adds bicycles,
    bar stools, coat stands, wire racks and slatted screens before the furniture; ``"standard"`` rooms
    are unchanged by the option). The room spans [0, W] × [0, D] × [0, H] metres (z up); see
    :class:`Room`.
    """
    if size not in ROOM_SIZES:
        raise UserError(f"unknown room size {size!r}; use one of {', '.join(ROOM_SIZES)}")
    if objects not in OBJECT_SETS:
        raise UserError(f"unknown object set {objects!r}; use one of {', '.join(OBJECT_SETS)}")
    rng = np.random.default_rng([seed, 0])
    lib = make_library(np.random.default_rng([seed, 1]), texture_size)
    W, D, H = _room_shape(rng, size)
    scene_type = _pick(rng, list(ROOM_TYPES))
    lay = _Layout(rng, lib, MeshBuilder(lib), W, D, H)
    floor_mat = _floor_and_ceiling(lay)
    wall_mats = _wall_materials(rng, lib)
    _place_openings(lay, floor_mat)
    keepout = _opening_keepouts(lay.openings, W, D)
    _build_walls(lay.b, rng, lib, W, D, H, lay.openings, wall_mats)
    n_structure = sum(len(c[0]) for c in lay.b._chunks)  # vertices of floor, ceiling, walls, openings
    lay.blockers.extend(keepout)
    if objects == "thin":  # first: a furnished room has little floor left for them
        _place_thin_objects(lay)
    _place_furniture(lay, scene_type)
    _place_clutter(lay)
    _hang_paintings(lay)
    _lay_rug(lay)
    _add_lights(lay)
    return Room(
        seed,
        (W, D, H),
        scene_type,
        lay.b.build(),
        lib,
        lay.lights,
        lay.placed + lay.clutter,
        float(rng.uniform(0.12, 0.25)),
        lay.openings,
        n_structure,
    )
