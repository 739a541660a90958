"""Handheld-phone-like camera trajectories through the free space of a synthetic room.

The walk follows shortest paths (on a 5 cm grid, weighted towards open space) between random
goals, smoothed into a gentle curve, at a varying walking speed of about 1-3 cm per frame, at
chest-to-eye height with slow bobbing and millimetre hand shake. The camera looks at a point
that glides between targets on surfaces 0.5-5 m away (objects, walls, floor), which gives
about 1-2 degrees of rotation between frames, plus a slight roll and rotational jitter.

The ``"varied"`` paths (:func:`camera_path`) widen each of these per scene, as phones are held:
camera height 0.6-1.9 m, 0.2-0.35 m clearance, targets 0.3-6 m away with a share of close-ups
within 1.2 m, pitch from 80° down to 35° up, and 0.5-4 cm steps.

Poses are ``world_T_cam`` (camera -> world), OpenCV camera axes (x right, y down, z forward),
world z up, metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from simplerecon.core.errors import ScanError, UserError
from simplerecon.core.geometry import rotation_matrix
from simplerecon.data.synthetic.room import Box3, Room

__all__ = ["FreeSpace", "free_space", "make_trajectory", "look_at", "CameraPath", "camera_path", "PATHS"]

CELL = 0.05  # m
PATHS = ("walk", "varied")


@dataclass(frozen=True)
class CameraPath:
    """How a trajectory moves and looks (metres, degrees): steps per frame within ``step_range``,
    camera height drawn in ``height_m`` (bobbing 7 cm), ``clearance`` from walls and objects,
    look-at targets ``target_m`` away within the pitch window ``target_pitch_deg``, a
    ``near_share`` of them picked within ``near_m`` (close-ups), view pitch capped at
    ``max_pitch_deg``, target switches at ``deg_per_frame`` and turns capped at ``max_deg_per_frame``."""

    step_range: tuple[float, float] = (0.01, 0.03)
    height_m: tuple[float, float] = (1.2, 1.55)
    clearance: float = 0.35
    target_m: tuple[float, float] = (0.5, 5.0)
    target_pitch_deg: tuple[float, float] = (-60.0, 20.0)
    near_share: float = 0.0
    near_m: float = 1.2
    max_pitch_deg: float = 60.0
    deg_per_frame: float = 1.4
    max_deg_per_frame: float = 2.5


def camera_path(name: str, seed: int) -> CameraPath:
    """The :class:`CameraPath` of scene ``seed``: ``"walk"`` the default walk; ``"varied"`` draws
    height, clearance, close-up share and step size per scene (its own random stream, so the
    walk's stream is unchanged)."""
    if name == "walk":
        return CameraPath()
    if name != "varied":
        raise ValueError(f"unknown camera path {name!r}; use one of {PATHS}")
    rng = np.random.default_rng([seed, 11])
    lo = float(rng.uniform(0.6, 1.5))
    return CameraPath(
        step_range=(0.005, float(rng.uniform(0.02, 0.04))),
        height_m=(lo, lo + float(rng.uniform(0.05, 0.4))),
        clearance=float(rng.uniform(0.2, 0.35)),
        target_m=(0.3, 6.0),
        target_pitch_deg=(-80.0, 35.0),
        near_share=float(rng.uniform(0.1, 0.4)),
        max_pitch_deg=80.0,
    )


class FreeSpace:
    """Where the camera may be: grid of clearance (m) to walls and to every placed object."""

    def __init__(self, room: Room, clearance: float, cell: float = CELL):
        W, D, _ = room.size
        self.cell = cell
        nx, ny = int(math.ceil(W / cell)), int(math.ceil(D / cell))
        xs = (np.arange(nx) + 0.5) * cell
        ys = (np.arange(ny) + 0.5) * cell
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        occ = np.zeros((nx, ny), bool)
        for b in room.obstacles:
            occ |= _inside(b, X, Y)
        dist = ndimage.distance_transform_edt(~occ) * cell
        wall = np.minimum.reduce([X, W - X, Y, D - Y])
        self.clearance = np.minimum(dist, wall)
        self.free = self.clearance >= clearance
        lab, n = ndimage.label(self.free)
        if n == 0:
            raise ScanError(f"room {room.seed}: no free space for the camera")
        sizes = ndimage.sum(self.free, lab, range(1, n + 1))
        self.component = lab == (1 + int(np.argmax(sizes)))
        self.X, self.Y = X, Y

    def clearance_at(self, xy: np.ndarray) -> np.ndarray:
        """Clearance (m) at points [N, 2] (nearest cell; 0 outside the room)."""
        i = np.floor(xy[:, 0] / self.cell).astype(int)
        j = np.floor(xy[:, 1] / self.cell).astype(int)
        ok = (i >= 0) & (j >= 0) & (i < self.free.shape[0]) & (j < self.free.shape[1])
        out = np.zeros(len(xy))
        out[ok] = self.clearance[i[ok], j[ok]]
        return out


def _inside(b: Box3, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    c, s = math.cos(b.yaw), math.sin(b.yaw)
    dx, dy = X - b.cx, Y - b.cy
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    return (np.abs(lx) <= b.hx) & (np.abs(ly) <= b.hy)


def free_space(room: Room, clearance: float = 0.35) -> FreeSpace:
    """Free-space grid of ``room`` for a camera keeping ``clearance`` metres from everything."""
    return FreeSpace(room, clearance)


def _smooth_noise(rng: np.random.Generator, n: int, sigma: float) -> np.ndarray:
    """Smooth random signal [n] with unit std and correlation length ``sigma`` samples."""
    x = ndimage.gaussian_filter1d(rng.standard_normal(n + int(6 * sigma) + 64), sigma, mode="wrap")
    return x[:n] / (x.std() + 1e-12)


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """``world_T_cam`` [4, 4] of a camera at ``eye`` looking at ``target`` (world z up), rolled by
    ``roll`` radians about the viewing direction."""
    f = np.asarray(target, np.float64) - np.asarray(eye, np.float64)
    f /= np.linalg.norm(f)
    right = np.cross(f, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    R = np.stack([right, down, f], 1)
    if roll:
        R = rotation_matrix(f, roll) @ R
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = eye
    return T


def _plan_path(fs: FreeSpace, rng: np.random.Generator, length: float) -> np.ndarray:
    """Polyline [N, 2] (m) through the free component, at least ``length`` metres long."""
    comp = fs.component
    idx = -np.ones(comp.shape, np.int64)
    cells = np.argwhere(comp)
    idx[comp] = np.arange(len(cells))
    rows, cols, w = [], [], []
    cl = fs.clearance
    for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
        a = cells
        b = cells + (di, dj)
        ok = (b[:, 0] >= 0) & (b[:, 1] >= 0) & (b[:, 0] < comp.shape[0]) & (b[:, 1] < comp.shape[1])
        a, b = a[ok], b[ok]
        ok = comp[b[:, 0], b[:, 1]]
        a, b = a[ok], b[ok]
        c = 0.5 * (cl[a[:, 0], a[:, 1]] + cl[b[:, 0], b[:, 1]])
        rows.append(idx[a[:, 0], a[:, 1]])
        cols.append(idx[b[:, 0], b[:, 1]])
        w.append(math.hypot(di, dj) * fs.cell * (1.0 + 0.4 / np.maximum(c, 0.05)))
    n = len(cells)
    G = coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    centres = (cells + 0.5) * fs.cell
    cur = int(rng.integers(n))
    pts = [centres[cur]]
    total = 0.0
    for _ in range(200):
        if total >= length:
            break
        dist, pred = dijkstra(G, directed=False, indices=cur, return_predecessors=True)
        far = np.flatnonzero(np.isfinite(dist) & (np.linalg.norm(centres - centres[cur], axis=1) > 1.0))
        if len(far) == 0:
            far = np.flatnonzero(np.isfinite(dist) & (dist > 0))
            if len(far) == 0:
                raise ScanError("the free space for the camera is too small to walk in")
        goal = int(rng.choice(far))
        chain = [goal]
        while chain[-1] != cur:
            chain.append(int(pred[chain[-1]]))
        seg = centres[chain[::-1][1:]]
        total += float(np.linalg.norm(np.diff(np.vstack([pts[-1], seg]), axis=0), axis=1).sum())
        pts.extend(seg)
        cur = goal
    return np.array(pts)


def _resample(poly: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.arange(0.0, s[-1], step)
    return np.stack([np.interp(t, s, poly[:, k]) for k in range(poly.shape[1])], 1)


def _surface_points(room: Room, rng: np.random.Generator, n: int, object_share: float = 0.75) -> np.ndarray:
    """Random points on the room mesh [n, 3], area-weighted within objects and within the room
    structure (floor, walls, ceiling), with ``object_share`` of them on objects: people film things."""
    tri = room.mesh.pos.reshape(-1, 3, 3).astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    emit = room.mesh.emit[::3] > 0.3
    area[emit] = 0  # do not stare into lamps
    struct = np.arange(len(tri)) < room.n_structure // 3
    a_s, a_o = area[struct].sum(), area[~struct].sum()
    if a_s > 0 and a_o > 0:
        area = np.where(struct, area * (1 - object_share) / a_s, area * object_share / a_o)
    k = rng.choice(len(tri), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], 1)
    return (tri[k] * w[..., None]).sum(1)


def _walk_xy(fs: FreeSpace, rng: np.random.Generator, arc: np.ndarray, clearance: float) -> np.ndarray:
    """Floor positions [len(arc), 2] (m) at arc lengths ``arc`` (m) along a smoothed walk through
    the free space; the smoothing is relaxed until the path keeps 80 % of ``clearance``."""
    poly = _plan_path(fs, rng, float(arc[-1]) + 0.5)
    dense = _resample(poly, 0.01)
    for sigma in (30.0, 15.0, 6.0, 0.0):  # in 1 cm samples
        sm = ndimage.gaussian_filter1d(dense, sigma, axis=0, mode="nearest") if sigma > 0 else dense
        if fs.clearance_at(sm).min() >= 0.8 * clearance:
            break
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(sm, axis=0), axis=1))])
    if s[-1] < arc[-1]:  # path shorter than needed (tiny rooms): walk back and forth
        reps = int(math.ceil(arc[-1] / max(s[-1], 1e-3))) + 1
        sm = np.concatenate([sm if k % 2 == 0 else sm[::-1] for k in range(reps)])
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(sm, axis=0), axis=1))])
    return np.stack([np.interp(arc, s, sm[:, 0]), np.interp(arc, s, sm[:, 1])], 1)


def _camera_centres(
    room: Room,
    fs: FreeSpace,
    rng: np.random.Generator,
    n_frames: int,
    path: CameraPath,
) -> np.ndarray:
    """Camera centres [n_frames, 3] (m): the walk at a smoothly varying speed within
    ``path.step_range`` m per frame, at a height drawn in ``path.height_m`` with slow bobbing,
    plus 2 mm hand shake."""
    lo, hi = path.step_range
    clearance = path.clearance
    mean_step = 0.5 * (lo + hi)
    speed = np.clip(mean_step + (hi - lo) * 0.3 * _smooth_noise(rng, n_frames, 25.0), lo, hi)
    arc = np.concatenate([[0.0], np.cumsum(speed[:-1])])
    xy = _walk_xy(fs, rng, arc, clearance)
    H = room.size[2]
    z0 = rng.uniform(*path.height_m)
    z = np.clip(z0 + 0.07 * _smooth_noise(rng, n_frames, 60.0), min(0.9, path.height_m[0]), H - 0.35)
    pos = np.concatenate([xy, z[:, None]], 1)
    pos += 0.002 * np.stack([_smooth_noise(rng, n_frames, 2.0) for _ in range(3)], 1)  # hand shake
    return pos


def _look_targets(
    room: Room, rng: np.random.Generator, pos: np.ndarray, path: CameraPath
) -> tuple[np.ndarray, np.ndarray]:
    """Surface points to look at and the frames they are reached: (targets [K, 3] m, frames [K]).

    A target is ``path.target_m`` from the camera (a ``path.near_share`` of them within
    ``path.near_m``), within ``path.target_pitch_deg`` of the horizon and, after the first,
    20-110° away from the previous viewing direction; the next one is picked after the turn to it
    takes about ``path.deg_per_frame`` degrees per frame (12-120 frames).
    """
    d_lo, d_hi = path.target_m
    p_lo, p_hi = path.target_pitch_deg
    n_frames = len(pos)
    cand = _surface_points(room, rng, 4000)
    near_rng = np.random.default_rng(int(rng.integers(2**31))) if path.near_share > 0 else None
    targets, t_keys = [], []
    t = 0
    heading = None
    while True:
        p = pos[min(t, n_frames - 1)]
        v = cand - p
        d = np.linalg.norm(v, axis=1)
        pitch = np.degrees(np.arcsin(np.clip(v[:, 2] / np.maximum(d, 1e-9), -1, 1)))
        ok = (d > d_lo) & (d < d_hi) & (pitch > p_lo) & (pitch < p_hi)
        if heading is not None:
            cosang = (v @ heading) / np.maximum(d, 1e-9)
            ok &= (cosang > math.cos(math.radians(110))) & (cosang < math.cos(math.radians(20)))
        # close-ups draw from their own stream, so the walk's draws stay as they were
        if path.near_share > 0 and near_rng.random() < path.near_share and (ok & (d < path.near_m)).any():
            ok &= d < path.near_m
        if not ok.any():
            ok = (d > d_lo) & (d < d_hi)
        if not ok.any():
            ok = d > 0.3
        k = int(rng.choice(np.flatnonzero(ok)))
        targets.append(cand[k])
        t_keys.append(t)
        if t >= n_frames - 1:
            break
        heading = (cand[k] - p) / d[k]
        if len(targets) >= 2:
            a = targets[-2] - p
            ang = math.degrees(math.acos(np.clip(a @ heading / max(np.linalg.norm(a), 1e-9), -1, 1)))
            dur = int(np.clip(ang / path.deg_per_frame * rng.uniform(0.8, 1.25), 12, 120))
        else:
            dur = int(rng.integers(20, 60))
        t += dur
    return np.array(targets), np.array(t_keys, np.float64)


def _glide(targets: np.ndarray, t_keys: np.ndarray, n_frames: int) -> np.ndarray:
    """Look-at point [n_frames, 3] (m) gliding (smoothstep, then a 3-frame blur) between
    ``targets`` [K, 3] reached at frames ``t_keys`` [K]."""
    frames = np.arange(n_frames, dtype=np.float64)
    kk = (
        np.clip(np.searchsorted(t_keys, frames, side="right") - 1, 0, len(t_keys) - 2)
        if len(t_keys) > 1
        else np.zeros(n_frames, int)
    )
    if len(t_keys) > 1:
        u = np.clip((frames - t_keys[kk]) / np.maximum(t_keys[kk + 1] - t_keys[kk], 1), 0, 1)
        u = u * u * (3 - 2 * u)
        look = targets[kk] * (1 - u[:, None]) + targets[kk + 1] * u[:, None]
    else:
        look = np.repeat(targets[:1], n_frames, 0)
    return ndimage.gaussian_filter1d(look, 3.0, axis=0, mode="nearest")


def _capped_directions(
    pos: np.ndarray, look: np.ndarray, max_deg_per_frame: float, max_pitch_deg: float = 60.0
) -> np.ndarray:
    """Unit viewing directions [N, 3] from ``pos`` towards ``look`` (both [N, 3] m) as (yaw,
    pitch), pitch within ±``max_pitch_deg``; the turn rate is capped at ``max_deg_per_frame``
    degrees in this space, which bounds the camera rotation between frames (the camera is kept upright)."""
    n_frames = len(pos)
    want = look - pos
    yaw_w = np.arctan2(want[:, 1], want[:, 0])
    cap = math.radians(max_pitch_deg)
    pitch_w = np.clip(np.arctan2(want[:, 2], np.linalg.norm(want[:, :2], axis=1)), -cap, cap)
    yaw = np.empty(n_frames)
    pitch = np.empty(n_frames)
    yaw[0], pitch[0] = yaw_w[0], pitch_w[0]
    max_step = math.radians(max_deg_per_frame)
    for i in range(1, n_frames):
        dy = (yaw_w[i] - yaw[i - 1] + math.pi) % (2 * math.pi) - math.pi
        dp = pitch_w[i] - pitch[i - 1]
        n = math.hypot(dy, dp)
        if n > max_step:
            dy, dp = dy * max_step / n, dp * max_step / n
        yaw[i], pitch[i] = yaw[i - 1] + dy, pitch[i - 1] + dp
    yaw = ndimage.gaussian_filter1d(yaw, 2.0, mode="nearest")
    pitch = ndimage.gaussian_filter1d(pitch, 2.0, mode="nearest")
    return np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], 1)


def _handheld_poses(pos: np.ndarray, fwd: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``world_T_cam`` [N, 4, 4] at ``pos`` [N, 3] (m) looking along ``fwd`` [N, 3], with a slow
    roll (2° std) and rotational jitter (0.15° std)."""
    n_frames = len(pos)
    roll = np.radians(2.0) * _smooth_noise(rng, n_frames, 40.0)
    jitter = np.radians(0.15) * np.stack([_smooth_noise(rng, n_frames, 1.5) for _ in range(2)], 1)
    poses = np.zeros((n_frames, 4, 4))
    for i in range(n_frames):
        T = look_at(pos[i], pos[i] + fwd[i], roll[i])
        R = T[:3, :3]
        R = R @ rotation_matrix([1.0, 0, 0], jitter[i, 0]) @ rotation_matrix([0.0, 1, 0], jitter[i, 1])
        T[:3, :3] = R
        poses[i] = T
    return poses


def make_trajectory(room: Room, n_frames: int, rng: np.random.Generator, path: CameraPath | None = None) -> np.ndarray:
    """Camera poses ``world_T_cam`` [n_frames, 4, 4] (float64, metres) for a handheld walk in ``room``.

    ``path`` (default :class:`CameraPath`'s walk): steps between frames within ``step_range``
    metres (varying smoothly); look-at targets are surface points ``target_m`` from the camera,
    switched at about ``deg_per_frame`` degrees of rotation per frame (the turn rate is capped at
    ``max_deg_per_frame`` degrees). The camera stays ``clearance`` m (minus shake) from walls and
    objects. All randomness comes from ``rng``.
    """
    if n_frames < 1:
        raise UserError(f"n_frames must be >= 1, got {n_frames}")
    path = path or CameraPath()
    fs = free_space(room, path.clearance)
    pos = _camera_centres(room, fs, rng, n_frames, path)
    targets, t_keys = _look_targets(room, rng, pos, path)
    fwd = _capped_directions(pos, _glide(targets, t_keys, n_frames), path.max_deg_per_frame, path.max_pitch_deg)
    return _handheld_poses(pos, fwd, rng)
