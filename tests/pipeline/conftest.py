"""Fixtures for the pipeline tests: a tiny ray-traced room scan, a tiny random-weight model, an
oracle model whose "prediction" is the exact depth of the GT mesh (to check geometry and scoring)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from simplerecon.data.formats.writers import write_scannet
from simplerecon.model import DepthPrediction, build_model, get_preset, save_model
from simplerecon.viz.render import look_at, render_mesh

W, H = 96, 72
N_FRAMES = 12


def _room():
    rng = np.random.default_rng(0)
    room = trimesh.creation.box((4.0, 3.0, 2.5)).subdivide_to_size(0.12)
    V = np.asarray(room.vertices) + [0.0, 0.0, 1.25]
    F = np.asarray(room.faces)[:, ::-1]  # inward-facing, as a room seen from inside
    C = rng.integers(0, 256, size=(len(V), 3), dtype=np.uint8)
    return V, F, C


@pytest.fixture(scope="session")
def tiny_scan_dir(tmp_path_factory) -> Path:
    """ScanNet-layout scan of a textured 4 x 3 x 2.5 m room: 12 frames at 96x72, GT depth and mesh."""
    V, F, C = _room()
    K = np.array([[70.0, 0, W / 2], [0, 70.0, H / 2], [0, 0, 1]])
    cols, deps, poses = [], [], []
    for i in range(N_FRAMES):
        a = 0.15 * i
        eye = np.array([0.6 * np.cos(a) - 0.3, 0.5 * np.sin(a), 1.4])
        T = look_at(eye, eye + np.array([np.cos(a + 1.0), np.sin(a + 1.0), -0.35]))
        c, d = render_mesh(V, F, K, T, (W, H), vertex_colors_n3=C, return_depth=True)
        cols.append(c)
        deps.append(d)
        poses.append(T)
    root = tmp_path_factory.mktemp("tiny_scan")
    scene = write_scannet(root, "scene_tiny", cols, np.stack(poses), K, deps)
    trimesh.Trimesh(V, F, process=False).export(scene / "scene_tiny_vh_clean_2.ply")
    return scene


@pytest.fixture
def scan_copy(tiny_scan_dir, tmp_path) -> Path:
    """A private copy of the tiny scan that a test may damage."""
    dst = tmp_path / "scans" / tiny_scan_dir.name
    shutil.copytree(tiny_scan_dir, dst)
    return dst


@pytest.fixture(scope="session")
def tiny_weights(tmp_path_factory) -> Path:
    """A random-weight lite model at 96x64 with 4 views, saved in the project format."""
    torch.manual_seed(0)
    model = build_model(get_preset("lite", image_width=96, image_height=64, num_views=4))
    return save_model(model, tmp_path_factory.mktemp("weights") / "tiny.safetensors")


@pytest.fixture(autouse=True)
def _one_thread():
    """One torch thread: on a loaded 2-core machine more threads are much slower."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


class OracleModel:
    """Stands in for the network: returns the exact z-depth of the GT room (ray cast)."""

    def __init__(self, image_size=(96, 64), num_views=4):
        self.config = get_preset("lite", image_width=image_size[0], image_height=image_size[1], num_views=num_views)
        self.image_size = image_size
        self.V, self.F, _ = _room()
        self.calls: list[str] = []

    def eval(self):
        return self

    def predict(self, ref_image, ref_K, ref_world_T_cam, src_images, src_Ks, src_world_T_cams, **kw):
        h, w = ref_image.shape[:2]
        ow, oh = self.image_size[0] // 2, self.image_size[1] // 2
        K = np.asarray(ref_K, np.float64)[:3, :3].copy()
        K[0] *= ow / w
        K[1] *= oh / h
        _, d = render_mesh(self.V, self.F, K, np.asarray(ref_world_T_cam), (ow, oh), return_depth=True)
        self.calls.append("x")
        z = torch.from_numpy(d)
        return DepthPrediction(
            z, torch.from_numpy(K), z[::2, ::2], torch.from_numpy(K), None, list(range(len(src_images)))
        )


@pytest.fixture
def oracle():
    return OracleModel()


@pytest.fixture(scope="session")
def oracle_model_class():
    """The :class:`OracleModel` class, for module-scoped fixtures (``oracle`` is per test)."""
    return OracleModel
