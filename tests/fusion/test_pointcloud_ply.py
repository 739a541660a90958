"""Point-cloud fusion by multi-view consistency, and binary PLY export."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from simplerecon.fusion import (
    TSDFFuser,
    fuse_point_cloud,
    save_mesh_ply,
    save_point_cloud_ply,
    voxel_downsample,
    write_ply,
)


def test_point_cloud_fusion_keeps_consistent_points_only(sweep_scene, tmp_path):
    gt_mesh, frames = sweep_scene
    depths = [d.copy() for d, _, _ in frames]
    rng = np.random.default_rng(0)
    # corrupt 300 pixels of frame 0 by +/- 30 cm: no other view can agree with them
    bad = rng.choice(depths[0].size, 300, replace=False)
    depths[0].reshape(-1)[bad] += rng.choice([-0.3, 0.3], 300)
    Ks = [K for _, K, _ in frames]
    Ts = [T for _, _, T in frames]
    pts, col = fuse_point_cloud(depths, Ks, Ts, voxel_size=0.02)
    assert col is None and pts.shape[1] == 3 and len(pts) > 5000
    gt, _ = trimesh.sample.sample_surface(gt_mesh, 300_000, seed=0)
    d, _ = cKDTree(gt).query(pts)
    assert np.percentile(d, 99.9) < 0.03  # the corrupted points were rejected
    # stricter consistency keeps fewer points; without downsampling, more
    strict, _ = fuse_point_cloud(depths, Ks, Ts, n_consistent=6)
    assert len(strict) < len(pts)
    raw, _ = fuse_point_cloud(depths, Ks, Ts, voxel_size=0)
    assert len(raw) > 2 * len(pts)
    # colours follow the points
    cols = [np.full(d.shape + (3,), 10 * i, np.uint8) for i, d in enumerate(depths)]
    p2, c2 = fuse_point_cloud(depths, Ks, Ts, colors=cols)
    assert c2.shape == p2.shape and c2.dtype == np.uint8 and c2.max() <= 70
    path = save_point_cloud_ply(tmp_path / "pc.ply", p2, c2)
    pc = trimesh.load(path)
    np.testing.assert_allclose(np.asarray(pc.vertices), p2, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(pc.colors)[:, :3], c2)
    with pytest.raises(ValueError, match="poses"):
        fuse_point_cloud(depths, Ks, Ts[:3])
    with pytest.raises(ValueError, match="at least one"):
        fuse_point_cloud([], [], [])


def test_ply_export_roundtrip_and_atomic(room_scene, tmp_path):
    _, frames = room_scene
    f = TSDFFuser()
    for d, K, T in frames[:3]:
        f.integrate(d, K, T, color_hw3=np.full(d.shape + (3,), 128, np.uint8))
    mesh = f.extract_mesh()
    path = save_mesh_ply(mesh, tmp_path / "out" / "mesh.ply")
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    back = trimesh.load(path, process=False)
    np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-6)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    np.testing.assert_array_equal(np.asarray(back.visual.vertex_colors)[:, :3], 128)
    assert sorted(p.name for p in path.parent.iterdir()) == ["mesh.ply"]
    with pytest.raises(ValueError, match="face indices"):
        write_ply(tmp_path / "bad.ply", np.zeros((3, 3)), np.array([[0, 1, 5]]))
    assert not (tmp_path / "bad.ply").exists()


def test_voxel_downsample_means_per_voxel():
    rng = np.random.default_rng(1)
    p = rng.uniform(0.001, 0.099, (20_000, 3)).astype(np.float32)
    c = np.tile(np.array([[10.0, 20.0, 30.0]], np.float32), (len(p), 1))
    out, col = voxel_downsample(torch.from_numpy(p), 0.02, torch.from_numpy(c))
    assert out.shape == (125, 3)  # 5 x 5 x 5 voxels, one mean point each
    q = np.floor(p / 0.02).astype(np.int64)
    key = q @ np.array([25, 5, 1])
    ref = np.stack([p[key == k].mean(0) for k in range(125)])
    got = out.numpy()[np.argsort(np.floor(out.numpy() / 0.02).astype(np.int64) @ np.array([25, 5, 1]))]
    np.testing.assert_allclose(got, ref, atol=1e-6)
    np.testing.assert_allclose(col.numpy(), 10.0 * np.array([[1, 2, 3]]).repeat(125, 0), atol=1e-4)
