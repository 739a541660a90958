"""TSDF fusion: accuracy against an analytic scene, backend agreement, oracle, single-walled, I/O, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from simplerecon.fusion import TSDFFuser
from simplerecon.fusion.blocks import decode_keys, encode_keys
from simplerecon.fusion.meshing import cube_mask_observed, marching_cubes_volume
from simplerecon.fusion.tsdf_dense import DenseTSDFVolume
from simplerecon.geometry import invert_pose

from conftest import look_at, observed_points


def sample(mesh: trimesh.Trimesh, n: int = 100_000) -> np.ndarray:
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=0)
    return np.asarray(pts)


def prf(pred_pts: np.ndarray, gt_pts: np.ndarray, thr: float = 0.05) -> dict:
    d_pred, _ = cKDTree(gt_pts).query(pred_pts)
    d_gt, _ = cKDTree(pred_pts).query(gt_pts)
    p, r = float((d_pred < thr).mean()), float((d_gt < thr).mean())
    return {"P": p, "R": r, "F": 2 * p * r / max(p + r, 1e-12), "acc": d_pred.mean(), "comp": d_gt.mean(),
            "chamfer": 0.5 * (d_pred.mean() + d_gt.mean())}


def fuse(frames, backend="torch", **kw) -> TSDFFuser:
    f = TSDFFuser(backend=backend, **kw)
    for d, K, T in frames:
        f.integrate(d, K, T)
    return f


@pytest.fixture(scope="module")
def gt_points(room_scene) -> np.ndarray:
    return sample(room_scene[0], 300_000)


@pytest.fixture(scope="module")
def fused(room_scene):
    _, frames = room_scene
    return {b: fuse(frames, b) for b in ("torch", "open3d")}


@pytest.mark.parametrize("backend", ["torch", "open3d"])
def test_mesh_matches_gt_observed_part(room_scene, gt_points, fused, backend):
    gt_mesh, frames = room_scene
    mesh = fused[backend].extract_mesh(single_walled=True)
    assert len(mesh.faces) > 1000
    # Precision against the whole GT surface, recall of the part the cameras saw.
    gt_dense = gt_points
    pred = sample(mesh)
    d_pred, _ = cKDTree(gt_dense).query(pred)
    d_obs, _ = cKDTree(pred).query(observed_points(frames))
    P, R = (d_pred < 0.05).mean(), (d_obs < 0.05).mean()
    F = 2 * P * R / (P + R)
    chamfer = 0.5 * (d_pred.mean() + d_obs.mean())
    assert F >= 0.95, (P, R)
    assert chamfer <= 0.02
    # Normals point out of the surface, towards the cameras (free space inside the room).
    centre = np.array([0.0, 0.0, 1.2])
    n = np.asarray(mesh.vertex_normals)
    assert (((centre - mesh.vertices) * n).sum(1) > 0).mean() > 0.9
    fn = mesh.face_normals  # from the winding
    assert (((centre - mesh.triangles_center) * fn).sum(1) > 0).mean() > 0.9


def test_backends_agree(fused):
    a = sample(fused["torch"].extract_mesh())
    b = sample(fused["open3d"].extract_mesh())
    m = prf(a, b, thr=0.02)
    assert m["F"] > 0.9, m
    assert m["chamfer"] < 0.01, m


def _dense(frames) -> DenseTSDFVolume:
    dense = DenseTSDFVolume((-2.2, -2.0, -0.7), (2.2, 2.0, 3.2), 0.04)
    for d, K, T in frames:
        dense.integrate(d, K, invert_pose(T))
    return dense


def test_torch_equals_dense_reference_one_frame(room_scene):
    """One frame: inside allocated blocks the sparse volume equals the dense official-rule
    reference exactly, and every voxel in the truncation band (|tsdf| < 1) lies in a block."""
    _, frames = room_scene
    f = fuse(frames[3:4])
    dense = _dense(frames[3:4])
    dump = f.volume.dump()
    r = f.block_resolution
    ar = np.arange(r)
    local = np.stack(np.meshgrid(ar, ar, ar, indexing="ij"), -1).reshape(-1, 3)
    vox = (dump.block_coords[:, None, :] * r + local[None]).reshape(-1, 3)
    t_ref, w_ref = dense.values_at(vox)
    t, w = dump.tsdf.reshape(-1), dump.weight.reshape(-1)
    assert (w > 0).sum() > 5_000
    np.testing.assert_allclose(w, w_ref, atol=1e-6)
    np.testing.assert_allclose(t, t_ref, atol=1e-5)
    band_dense = int(((dense.weight > 0) & (dense.tsdf < 1)).sum())
    assert band_dense == int(((w > 0) & (t < 1)).sum())


def test_torch_mesh_matches_dense_reference(room_scene):
    """All frames: the sparse mesh equals the dense reference's mesh up to free-space carving
    outside the allocated blocks."""
    _, frames = room_scene
    v, fc, _, _ = _dense(frames[:6]).extract(single_walled=True)
    ref = trimesh.Trimesh(v, fc, process=False)
    m = prf(sample(fuse(frames[:6]).extract_mesh(), 50_000), sample(ref, 50_000), thr=0.02)
    assert m["F"] > 0.97, m
    assert m["chamfer"] < 0.008, m


def test_official_update_rule_single_voxel():
    """Fronto-parallel wall at 1.5 m: confidence, rate 5 then 2, capped weight, tsdf value."""
    W, H = 32, 24
    K = np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
    depth = np.full((H, W), 1.5, np.float32)
    f = TSDFFuser()
    conf = (1 - (1.5 - 0.5) / 2.5) ** 2
    w_expect = 0.0
    for _ in range(3):
        f.integrate(depth, K, np.eye(4))
        w_expect = min(w_expect + conf * (2 if conf < w_expect else 5) / 100, 1.0)
    t, w, _ = f.volume.gather(np.array([[0, 0, 4]]))  # block z 4 -> voxels z = 1.28 .. 1.56 m
    # voxel (0, 0, z=36) at 1.44 m: sdf 0.06 -> tsdf 0.5; x = y = 0 projects to the centre pixel.
    assert w[0, 0, 0, 4] == pytest.approx(w_expect, abs=1e-6)
    assert t[0, 0, 0, 4] == pytest.approx(0.5, abs=1e-5)
    # voxel at 1.56 m: sdf -0.06 -> -0.5; voxel beyond -trunc stays unobserved
    assert t[0, 0, 0, 7] == pytest.approx(-0.5, abs=1e-5)
    t2, w2, _ = f.volume.gather(np.array([[0, 0, 5]]))  # 1.60 .. 1.88 m
    assert w2[0, 0, 0, 2] == 0.0 and t2[0, 0, 0, 2] == -1.0  # 1.68 m: sdf -0.18 < -trunc


def test_max_depth_cuts_far_depth():
    W, H = 32, 24
    K = np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
    f = TSDFFuser(max_depth=3.0)
    f.integrate(np.full((H, W), 3.2, np.float32), K, np.eye(4))
    assert f.n_blocks == 0
    assert len(f.extract_mesh().faces) == 0


def test_single_walled_removes_back_faces(room_scene, gt_points):
    _, frames = room_scene
    f = fuse(frames[:4])
    single = f.extract_mesh(single_walled=True)
    double = f.extract_mesh(single_walled=False)
    assert len(double.faces) > 1.3 * len(single.faces)
    gt = gt_points
    d_single, _ = cKDTree(gt).query(single.vertices)
    d_double, _ = cKDTree(gt).query(double.vertices)
    # no back wall: vertices lie on the true surface (but for TSDF ridges at occlusion edges)
    assert np.median(d_single) < 0.01 and (d_single > 0.06).mean() < 0.02
    # back faces: faces whose front side no camera saw
    centres = np.stack([T[:3, 3] for _, _, T in frames[:4]])

    def seen_from_front(m):
        to_cam = centres[None] - m.triangles_center[:, None]
        return ((to_cam * m.face_normals[:, None]).sum(-1) > 0).any(1).mean()

    assert seen_from_front(single) > 0.97
    assert seen_from_front(double) < 0.85
    assert (d_double > 0.08).mean() > 0.1  # the extra walls lie a truncation behind / at the frontier


def test_cube_mask_semantics():
    """Pins scikit-image's mask convention (cube with origin c is kept iff mask[c + 1])."""
    v = np.full((4, 4, 4), -1.0, np.float32)
    v[:2] = 1.0
    w = np.ones_like(v)
    verts, faces, _, _ = marching_cubes_volume(v, w, 1.0, single_walled=True)
    assert len(faces) == 18 and np.allclose(verts[:, 0], 1.5)
    w[:, 3, :] = 0.0  # unobserved row: all cubes with y in 2..3 must go
    verts, faces, _, _ = marching_cubes_volume(v, w, 1.0, single_walled=True)
    assert len(faces) == 12 and verts[:, 1].max() <= 2.0  # 2 of 3 cube rows left
    m = cube_mask_observed(w > 0)
    assert m[2, 2, 2] and not m[2, 3, 2] and not m[0].any()


def test_incremental_extraction_remeshes_only_touched(room_scene):
    _, frames = room_scene
    f = TSDFFuser()
    for d, K, T in frames[:8]:
        f.integrate(d, K, T)
    f.extract_mesh()
    total_chunks = f.mesher.last_remeshed_chunks
    f.integrate(*frames[8])
    inc = f.extract_mesh()
    assert 0 < f.mesher.last_remeshed_chunks < total_chunks
    f.extract_mesh()
    assert f.mesher.last_remeshed_chunks == 0
    fresh = fuse(frames[:9]).extract_mesh()
    assert len(inc.faces) == len(fresh.faces)
    a = np.unique(np.round(np.asarray(inc.vertices), 5), axis=0)
    b = np.unique(np.round(np.asarray(fresh.vertices), 5), axis=0)
    assert a.shape == b.shape and np.abs(a - b).max() < 1e-4


def test_nan_and_zero_depth_are_ignored(room_scene):
    _, frames = room_scene
    d, K, T = frames[0]
    d_nan = d.copy()
    d_nan[:, : d.shape[1] // 2] = np.nan
    d_zero = np.nan_to_num(d_nan, nan=0.0)
    a, b = TSDFFuser(), TSDFFuser()
    a.integrate(d_nan, K, T)
    b.integrate(torch.from_numpy(d_zero), torch.from_numpy(K), torch.from_numpy(T))
    ta, tb = a.volume.dump(), b.volume.dump()
    assert a.n_blocks == b.n_blocks > 0
    np.testing.assert_array_equal(ta.tsdf, tb.tsdf)
    c = TSDFFuser()
    c.integrate(np.full_like(d, np.nan), K, T)
    assert c.n_blocks == 0 and len(c.extract_mesh().faces) == 0
    # only the right half of the image was fused: every vertex projects into it
    mesh = a.extract_mesh()
    pc = np.asarray(mesh.vertices) @ invert_pose(T)[:3, :3].T + invert_pose(T)[:3, 3]
    u = K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]
    assert (u > d.shape[1] / 2 - 3).all()


@pytest.mark.parametrize("backend", ["torch", "open3d"])
def test_bad_inputs_raise_clear_errors(room_scene, backend):
    _, frames = room_scene
    d, K, T = frames[0]
    f = TSDFFuser(backend=backend)
    with pytest.raises(ValueError, match="depth must be a \\[H, W\\]"):
        f.integrate(d[None, None, None], K, T)
    with pytest.raises(ValueError, match="depth must be a \\[H, W\\]"):
        f.integrate(d.reshape(-1), K, T)
    bad = T.copy()
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        f.integrate(d, K, bad)
    with pytest.raises(ValueError, match="4x4"):
        f.integrate(d, K, T[:3])
    with pytest.raises(ValueError, match="K must"):
        f.integrate(d, K[:2], T)
    with pytest.raises(ValueError, match="color"):
        f.integrate(d, K, T, color_hw3=np.zeros((d.shape[0], d.shape[1]), np.uint8))
    with pytest.raises(ValueError, match="rigid"):
        f.integrate(d, K, T * 2)
    assert f.n_frames == 0 and f.n_blocks == 0
    with pytest.raises(ValueError, match="backend"):
        TSDFFuser(backend="nope")
    with pytest.raises(ValueError, match="voxel_size"):
        TSDFFuser(voxel_size=-1)


def test_color_is_fused_onto_vertices(room_scene):
    """Colour = function of world position; vertex colours must reproduce it (both backends)."""
    _, frames = room_scene

    def colour_of(p):
        return np.clip(60 * (p + np.array([1.6, 1.4, 0.0])), 0, 255)

    for backend in ("torch", "open3d"):
        f = TSDFFuser(backend=backend)
        for d, K, T in frames[:6]:
            pts = _backproject(d, K, T)
            col = np.nan_to_num(colour_of(pts)).astype(np.uint8)
            f.integrate(d, K, T, color_hw3=col)
        mesh = f.extract_mesh()
        vc = np.asarray(mesh.visual.vertex_colors)[:, :3].astype(float)
        err = np.abs(vc - colour_of(np.asarray(mesh.vertices)))
        assert np.median(err) < 4.0, backend
        assert np.percentile(err, 90) < 12.0, backend


def _backproject(d, K, T):
    H, W = d.shape
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    p = np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], -1)
    return p @ T[:3, :3].T + T[:3, 3]


def test_save_load_roundtrip(room_scene, fused, tmp_path):
    f = fused["torch"]
    path = f.save(tmp_path / "scene.tsdf.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.tsdf.npz"]  # no temp file left
    g = TSDFFuser.load(path)
    assert g.backend == "torch" and g.n_blocks == f.n_blocks and g.n_frames == f.n_frames
    m1, m2 = f.extract_mesh(), g.extract_mesh()
    np.testing.assert_allclose(np.sort(m1.vertices, axis=0), np.sort(m2.vertices, axis=0), atol=1e-6)
    # A torch TSDF loaded into the Open3D backend meshes the same.
    h = TSDFFuser.load(path, backend="open3d")
    m3 = h.extract_mesh()
    assert len(m3.faces) == len(m1.faces)
    # ... and can keep integrating.
    _, frames = room_scene
    h.integrate(*frames[0])
    # Open3D save -> torch load
    p2 = fused["open3d"].save(tmp_path / "o3d.npz")
    k = TSDFFuser.load(p2, backend="torch")
    assert k.n_blocks == fused["open3d"].n_blocks
    assert len(k.extract_mesh().faces) == len(fused["open3d"].extract_mesh().faces)
    (tmp_path / "junk.npz").write_bytes(b"not a tsdf")
    with pytest.raises(ValueError, match="not a simplerecon TSDF"):
        TSDFFuser.load(tmp_path / "junk.npz")
    with pytest.raises(ValueError, match="not found"):
        TSDFFuser.load(tmp_path / "missing.npz")


def test_keys_roundtrip():
    c = np.array([[0, 0, 0], [-5, 7, -1_000_000], [1_000_000, -3, 2]], np.int64)
    np.testing.assert_array_equal(decode_keys(encode_keys(c)), c)
    t = torch.as_tensor(c)
    assert torch.equal(decode_keys(encode_keys(t)), t)
