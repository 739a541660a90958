"""Tiny ray-cast box rooms written in the ScanNet layout, for training tests (no generator needed); writers
killed mid-write."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from simplerecon.core.geometry import make_K
from simplerecon.data.formats.writers import write_scannet

ROOM_LO = np.array([-2.0, -2.0, -1.2])
ROOM_HI = np.array([2.0, 2.0, 1.4])
CUBE_LO = np.array([0.3, -0.6, -1.2])
CUBE_HI = np.array([1.1, 0.2, -0.2])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """world_T_cam of an OpenCV camera at ``eye`` looking at ``target`` (z up in the world)."""
    f = np.asarray(target, float) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    T = np.eye(4)
    T[:3, :3] = np.stack([r, d, f], 1)
    T[:3, 3] = eye
    return T


def _texture(X: np.ndarray, normal_axis: np.ndarray) -> np.ndarray:
    x, y, z = X[..., 0], X[..., 1], X[..., 2]
    c1 = np.sin(7.0 * x + 3.0 * z) * np.sin(5.0 * y - 2.0 * z)
    c2 = np.sin(13.0 * y + 11.0 * x) * np.cos(9.0 * z)
    checker = ((np.floor(2.5 * x) + np.floor(2.5 * y) + np.floor(2.5 * z)) % 2) * 2 - 1
    base = np.stack([0.5 + 0.25 * c1 + 0.15 * checker, 0.5 + 0.3 * c2, 0.5 + 0.2 * c1 * c2 - 0.1 * checker], -1)
    tint = np.array([[0.9, 1.0, 1.1], [1.1, 0.9, 1.0], [1.0, 1.1, 0.9]])[normal_axis]
    return np.clip(base * tint, 0, 1)


def render(world_T_cam: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Colour uint8 [h, w, 3] and z-depth float32 [h, w] of the room + cube."""
    w, h = size
    v, u = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d = rays_c @ world_T_cam[:3, :3].T
    o = world_T_cam[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_room = np.where(d > 0, (ROOM_HI - o) / d, (ROOM_LO - o) / d)
        t_exit = t_room.min(-1)
        axis = t_room.argmin(-1)
        t1 = (CUBE_LO - o) / d
        t2 = (CUBE_HI - o) / d
        tn = np.minimum(t1, t2)
        tf = np.maximum(t1, t2)
        t_in = tn.max(-1)
        cube_hit = (t_in <= tf.min(-1)) & (t_in > 0) & (t_in < t_exit)
    t = np.where(cube_hit, t_in, t_exit)
    axis = np.where(cube_hit, tn.argmax(-1), axis)
    X = o + t[..., None] * d
    col = _texture(X, axis)
    return (col * 255).round().astype(np.uint8), t.astype(np.float32)  # rays_c has z = 1, so z-depth = t


def make_room_scan(root: Path, name: str = "scene0000_00", n_frames: int = 12, size=(192, 128), seed: int = 0) -> Path:
    """A scan of ``n_frames`` moving cameras in the box room, ScanNet layout; returns its folder."""
    rng = np.random.default_rng(seed)
    w, h = size
    K = make_K(0.9 * w, 0.9 * w, 0.44 * w, 0.53 * h, size4=False)  # off-centre: the flip moves cx
    colors, depths, poses = [], [], []
    phase = rng.uniform(0, 2 * np.pi)
    for i in range(n_frames):
        a = phase + 0.09 * i
        eye = np.array([-0.8 + 0.05 * i, 0.3 * np.sin(a), 0.1 + 0.05 * np.cos(a)])
        target = np.array([2.0, 1.2 * np.sin(0.5 * a) - 0.2, -0.3])
        T = look_at(eye, target)
        c, dep = render(T, K, size)
        colors.append(c)
        depths.append(dep)
        poses.append(T)
    return write_scannet(root, name, colors, np.stack(poses), K, depths)


@pytest.fixture(scope="session")
def room_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("rooms")
    make_room_scan(root, "scene0000_00", seed=0)
    return root


@pytest.fixture(scope="session")
def room_render():
    """(look_at, render) of the box room, for tests that render their own cameras."""
    return look_at, render
