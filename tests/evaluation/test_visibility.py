"""Visibility volumes from ray-cast depth of a simple scene, trilinear sampling, I/O; mesh ray casting."""

import numpy as np
import pytest
import trimesh

from simplerecon.core.errors import ScanError
from simplerecon.evaluation import MeshRaycaster, VisibilityVolume

K = np.array([[50.0, 0, 32.0], [0, 50.0, 24.0], [0, 0, 1]])  # 64 x 48
SIZE = (64, 48)


def wall(z=2.0, half=3.0):
    V = [[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]]
    return trimesh.Trimesh(V, [[0, 1, 2], [0, 2, 3]], process=False)


def test_raycast_depth_is_analytic_z_depth():
    # camera at origin looking +z at a wall z = 2: z-depth is 2 everywhere (not the ray length)
    d = MeshRaycaster(wall()).render_depth(K, np.eye(4), SIZE)
    assert d.shape == (48, 64)
    np.testing.assert_allclose(d, 2.0, atol=1e-5)
    # tilted view of a small square: misses are NaN, hits are the right z
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, -1.0]  # camera 3 m from the wall
    small = wall(z=2.0, half=0.5)
    d2 = MeshRaycaster(small).render_depth(K, T, SIZE)
    hit = np.isfinite(d2)
    # the square spans |x| <= 0.5 m at 3 m: |u + 0.5 - 32| <= 50 * 0.5 / 3
    u = np.arange(64) + 0.5 - 32
    cols = np.abs(u) <= 50 * 0.5 / 3
    np.testing.assert_array_equal(hit[24], cols)
    np.testing.assert_allclose(d2[hit], 3.0, atol=1e-5)
    assert np.isnan(MeshRaycaster(trimesh.Trimesh()).render_depth(K, np.eye(4), SIZE)).all()


def test_volume_from_raycast_depth_marks_front_visible_and_back_not():
    depth = MeshRaycaster(wall()).render_depth(K, np.eye(4), SIZE)
    depth[:, :10] = np.nan  # invalid pixels see nothing
    vs = 0.05
    vol = VisibilityVolume.from_depth_maps(
        [depth], [K], [np.eye(4)], ((-1.0, -1.0, -0.5), (1.0, 1.0, 3.0)), voxel_size=vs
    )
    assert vol.grid.dtype == bool and vol.voxel_size == pytest.approx(vs)
    np.testing.assert_allclose(vol.origin, [-1, -1, -0.5])

    def vis(x, y, z):
        i, j, k = np.round((np.array([x, y, z]) - vol.origin) / vs).astype(int)
        return bool(vol.grid[i, j, k])

    for z in (0.5, 1.0, 1.95, 2.0, 2.1, 2.25):  # in front of the wall and up to 0.3 m behind it
        assert vis(0.0, 0.0, z), z
    for z in (2.35, 2.5, 3.0):  # more than 0.3 m behind the observed surface
        assert not vis(0.0, 0.0, z), z
    assert not vis(0.0, 0.0, -0.2)  # behind the camera
    assert not vis(0.9, 0.0, 0.5)  # outside the frustum (half-width 0.32 m at z = 0.5)
    assert vis(0.6, 0.0, 2.0)  # inside it further away (half-width 1.28 m at z = 2)
    assert not vis(-0.9, 0.0, 2.0)  # seen only through the invalid left columns
    # the whole visible set: every voxel whose centre projects inside with z <= 2.3
    idx = np.argwhere(np.ones(vol.shape, bool))
    P = idx * vs + vol.origin
    z = P[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.floor(50 * P[:, 0] / z + 32)
        v = np.floor(50 * P[:, 1] / z + 24)
    expect = (z > 0) & (u >= 10) & (u < 64) & (v >= 0) & (v < 48) & (z <= 2.3 + 1e-6)
    with np.errstate(divide="ignore", invalid="ignore"):
        fu, fv = 50 * P[:, 0] / z + 32, 50 * P[:, 1] / z + 24
    # voxels projecting exactly onto a pixel border (float32 vs float64 rounding) are ambiguous
    with np.errstate(invalid="ignore"):
        sharp = (np.abs(fu - np.round(fu)) > 1e-4) & (np.abs(fv - np.round(fv)) > 1e-4) & (np.abs(z - 2.3) > 1e-4)
    assert sharp.mean() > 0.5
    np.testing.assert_array_equal(vol.grid.reshape(-1)[sharp], expect[sharp])
    # a second camera looking from the side adds what it sees
    two = VisibilityVolume.from_depth_maps(
        [depth, depth], [K, K], [np.eye(4), np.eye(4)], ((-1.0, -1.0, -0.5), (1.0, 1.0, 3.0)), voxel_size=vs, chunk=1000
    )
    np.testing.assert_array_equal(two.grid, vol.grid)  # chunking does not change the result


def test_trilinear_sampling_align_corners_and_zero_padding():
    i, j, k = np.meshgrid(np.arange(4), np.arange(5), np.arange(6), indexing="ij")
    grid = (0.1 * i + 0.02 * j + 0.003 * k).astype(np.float32)
    vol = VisibilityVolume.from_origin(grid, (1.0, 2.0, 3.0), 0.5)
    pts = np.array([[1.0, 2.0, 3.0], [1.25, 2.6, 4.1], [2.5, 4.0, 5.5]])
    g = (pts - [1.0, 2.0, 3.0]) / 0.5
    np.testing.assert_allclose(vol.sample(pts), 0.1 * g[:, 0] + 0.02 * g[:, 1] + 0.003 * g[:, 2], rtol=1e-6)
    ones = VisibilityVolume.from_origin(np.ones((3, 3, 3), bool), (0, 0, 0), 1.0)
    s = ones.sample(np.array([[1.0, 1.0, 1.0], [2.0, 1.0, 1.0], [2.5, 1.0, 1.0], [-5, 0, 0], [1.0, 1.0, -0.25]]))
    np.testing.assert_allclose(s, [1.0, 1.0, 0.5, 0.0, 0.75])


def test_save_load_and_transformerfusion_files(tmp_path):
    grid = np.random.default_rng(0).random((3, 4, 5)) > 0.5
    vol = VisibilityVolume.from_origin(grid, (0.1, 0.2, 0.3), 0.02)
    p = vol.save(tmp_path / "vis.npz")
    back = VisibilityVolume.load(p)
    np.testing.assert_array_equal(back.grid, grid)
    np.testing.assert_allclose(back.world_to_grid, vol.world_to_grid)
    assert [q.name for q in tmp_path.iterdir()] == ["vis.npz"]  # no temp file left
    occ = (~grid).astype(np.float32)
    np.save(tmp_path / "occlusion_mask.npy", occ)
    np.savetxt(tmp_path / "world2grid.txt", vol.world_to_grid)
    tf = VisibilityVolume.load(tmp_path / "occlusion_mask.npy")
    np.testing.assert_array_equal(tf.grid, grid.astype(np.float32))
    with pytest.raises(ScanError, match="world2grid"):
        VisibilityVolume.from_transformerfusion(tmp_path / "occlusion_mask.npy", tmp_path / "missing.txt")
    with pytest.raises(ScanError, match="nothing.npz"):
        VisibilityVolume.load(tmp_path / "nothing.npz")


def test_crop_to_observed_keeps_the_seen_wall_only():
    from simplerecon.evaluation import crop_to_observed
    from simplerecon.evaluation.visibility import observed_vertex_mask

    # a box room 6 m wide, camera at the centre looking +z: it sees part of the front wall only
    front = wall(z=2.0)
    back = wall(z=-2.0)
    room = trimesh.util.concatenate([front, back])
    depth = MeshRaycaster(room).render_depth(K, np.eye(4), SIZE)
    depth[:, :32] = np.nan  # the left half of the image measured nothing
    crop = crop_to_observed(room, [depth], [K], [np.eye(4)], max_edge=0.05)
    v = np.asarray(crop.vertices)
    assert len(v) > 100
    np.testing.assert_allclose(v[:, 2], 2.0, atol=1e-6)  # nothing of the back wall
    # seen region: x in [0, 32/50 * 2] = [0, 1.28] m, |y| <= 24/50 * 2 = 0.96 m (+ one 5 cm edge)
    assert v[:, 0].min() >= -0.05 and v[:, 0].max() <= 1.28 + 0.05
    assert np.abs(v[:, 1]).max() <= 0.96 + 0.05
    assert crop.area == pytest.approx(1.28 * 1.92, rel=0.1)
    # the per-point rule: on the surface yes, 10 cm in front or behind it no, outside the image no
    pts = np.array([[0.5, 0.0, 2.0], [0.5, 0.0, 1.9], [0.5, 0.0, 2.1], [-0.5, 0.0, 2.0], [3.0, 0.0, 2.0]])
    np.testing.assert_array_equal(
        observed_vertex_mask(pts, [depth], [K], [np.eye(4)]), [True, False, False, False, False]
    )
    # a non-finite (lost tracking) pose observes nothing and is no error
    lost = np.full((4, 4), np.nan)
    np.testing.assert_array_equal(
        observed_vertex_mask(pts, [depth, depth], [K, K], [lost, np.eye(4)]), [True, False, False, False, False]
    )
