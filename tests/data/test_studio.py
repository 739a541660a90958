"""The independent "studio" validation generator: layout, exact depth, path, determinism, GT mesh."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import trimesh
from PIL import Image

from simplerecon import load_scan
from simplerecon.core.errors import UserError
from simplerecon.data.synthetic import studio
from simplerecon.data.synthetic.studio import generate_studio_scan

W, H, N = 64, 48, 6


@pytest.fixture(scope="module")
def scan_dir(tmp_path_factory) -> Path:
    return generate_studio_scan(tmp_path_factory.mktemp("studio"), seed=3, n_frames=N, width=W, height=H)


def _poses(scene_dir: Path) -> np.ndarray:
    return np.stack([np.loadtxt(scene_dir / "sensor_data" / f"frame-{i:06d}.pose.txt") for i in range(N)])


def _raycaster(mesh: trimesh.Trimesh) -> o3d.t.geometry.RaycastingScene:
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)), o3d.core.Tensor(np.asarray(mesh.faces, np.uint32))
    )
    return rc


def test_layout_is_read_by_load_scan(scan_dir):
    assert scan_dir.name == "studio_00003"
    scan = load_scan(scan_dir)
    assert scan.format == "scannet" and len(scan) == N and scan.name == "studio_00003"
    assert scan.gt_mesh_path is not None and scan.gt_mesh_path.name == "studio_00003_vh_clean_2.ply"
    K4 = np.loadtxt(scan_dir / "intrinsic" / "intrinsic_depth.txt")
    np.testing.assert_allclose(scan[0].K, K4[:3, :3], atol=1e-5)
    fx, cx, cy = K4[0, 0], K4[0, 2], K4[1, 2]
    hfov = math.degrees(2 * math.atan(W / 2 / fx))
    assert 50 <= hfov <= 75 and K4[1, 1] == fx
    assert abs(cx - W / 2) <= 0.02 * W + 1e-6 and abs(cy - H / 2) <= 0.02 * H + 1e-6
    for f in scan:
        img, _ = f.load_color()
        depth, _ = f.load_depth()
        assert img.shape == (H, W, 3) and img.std() > 8  # textured, lit: not a flat image
        assert depth.shape == (H, W) and np.isfinite(depth).all() and (depth > 0.05).all()  # closed space
        R = f.world_T_cam[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)


def test_depth_is_exact_z_depth_at_pixel_centres(scan_dir):
    full = trimesh.load(scan_dir / "studio_00003_full.ply", process=False)
    rc = _raycaster(full)
    K = np.loadtxt(scan_dir / "intrinsic" / "intrinsic_depth.txt")[:3, :3]
    rng = np.random.default_rng(0)
    for i, world_T_cam in enumerate(_poses(scan_dir)):
        depth_mm = np.asarray(Image.open(scan_dir / "sensor_data" / f"frame-{i:06d}.depth.png"), np.float64)
        u, v = rng.integers(0, W, 20), rng.integers(0, H, 20)
        d_cam = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1], np.ones(20)], 1)
        d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)  # unit rays: t is Euclidean distance
        d_w = d_cam @ world_T_cam[:3, :3].T
        rays = np.concatenate([np.broadcast_to(world_T_cam[:3, 3], d_w.shape), d_w], 1).astype(np.float32)
        dist = rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
        z = dist * d_cam[:, 2]
        np.testing.assert_allclose(depth_mm[v, u] / 1000.0, z, atol=1e-3)


def test_path_is_smooth_and_clear_of_geometry(scan_dir):
    poses = _poses(scan_dir)
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert ((step >= 0.005) & (step <= 0.05)).all(), step
    for a, b in zip(poses[:-1], poses[1:], strict=True):
        cos = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2
        assert math.degrees(math.acos(np.clip(cos, -1, 1))) < 4.0
    assert ((poses[:, 2, 3] >= 0.8) & (poses[:, 2, 3] <= 1.8)).all()
    rc = _raycaster(trimesh.load(scan_dir / "studio_00003_full.ply", process=False))
    clearance = rc.compute_distance(o3d.core.Tensor(poses[:, :3, 3].astype(np.float32))).numpy()
    assert clearance.min() >= 0.3


def test_gt_mesh_is_observed_subset_of_full_mesh(scan_dir):
    full = trimesh.load(scan_dir / "studio_00003_full.ply", process=False)
    gt = trimesh.load(scan_dir / "studio_00003_vh_clean_2.ply", process=False)
    assert len(gt.faces) > 0 and len(gt.vertices) > 0
    rc = _raycaster(full)
    d = rc.compute_distance(o3d.core.Tensor(np.asarray(gt.vertices, np.float32))).numpy()
    assert d.max() < 1e-4  # every GT vertex lies on the full scene surface
    extent = np.ptp(np.asarray(full.vertices), axis=0)
    assert 4.0 <= extent[:2].max() <= 10.0 + 1e-6 and 2.5 <= extent[2] <= 4.4


def test_deterministic_and_complete_folder_is_reused(scan_dir, tmp_path):
    again = generate_studio_scan(tmp_path, seed=3, n_frames=N, width=W, height=H)
    for i in range(N):
        for ext in ("color.jpg", "depth.png", "pose.txt"):
            name = f"sensor_data/frame-{i:06d}.{ext}"
            assert (again / name).read_bytes() == (scan_dir / name).read_bytes(), name
    marker = again / "studio_00003.txt"
    before = {p: p.stat().st_mtime_ns for p in again.rglob("*") if p.is_file()}
    assert generate_studio_scan(tmp_path, seed=3, n_frames=N, width=W, height=H) == again
    assert {p: p.stat().st_mtime_ns for p in again.rglob("*") if p.is_file()} == before and marker.is_file()


def test_scene_has_many_objects_and_glossy_highlights():
    sc = studio._build_scene(np.random.default_rng([5, 0x5CE]))
    assert 10 <= len(sc.targets) <= 40
    K = studio._intrinsics(5, W, H, None)
    pose = studio._trajectory(sc, np.random.default_rng([5, 0x7A]), 4)[0]
    shiny, _ = studio._render(sc, K, pose, W, H, np.random.default_rng(1))
    sc.ks[:] = 0.0
    matte, _ = studio._render(sc, K, pose, W, H, np.random.default_rng(1))
    assert (shiny >= matte - 1e-9).all()  # the specular term only adds light
    assert (shiny - matte).max() > 0.01  # and it is visible somewhere


@pytest.mark.parametrize(
    "kwargs", [{"seed": -1}, {"n_frames": 1}, {"width": 8}, {"hfov_deg": 170.0}, {"jpeg_quality": 0}]
)
def test_bad_arguments_raise_user_error(tmp_path, kwargs):
    args = {"seed": 0, "n_frames": 4, "width": W, "height": H} | kwargs
    with pytest.raises(UserError):
        generate_studio_scan(tmp_path, **args)


def test_synth_cli_writes_studio_scans(tmp_path, capsys):
    from simplerecon.cli import main

    args = ["synth", str(tmp_path), "--generator", "studio", "--scenes", "2", "--seed", "7", "--frames", "3"]
    assert main(args + ["--width", "48", "--height", "36", "--jpeg-quality", "80"]) == 0
    printed = capsys.readouterr().out.split()
    assert [Path(p).name for p in printed] == ["studio_00007", "studio_00008"]
    scan = load_scan(tmp_path / "studio_00008")
    assert len(scan) == 3 and scan[0].load_color()[0].shape == (36, 48, 3)
