"""TSDF fusion: accuracy against an analytic scene, backend agreement, oracle, single-walled, I/O, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from fusion_scene import look_at, observed_points
from scipy.spatial import cKDTree

from simplerecon.core.geometry import invert_pose
from simplerecon.fusion import TSDFFuser
from simplerecon.fusion.blocks import decode_keys, encode_keys
from simplerecon.fusion.meshing import cube_mask_observed, marching_cubes_volume
from simplerecon.fusion.tsdf_dense import DenseTSDFVolume


def sample(mesh: trimesh.Trimesh, n: int = 100_000) -> np.ndarray:
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=0)
    return np.asarray(pts)


def prf(pred_pts: np.ndarray, gt_pts: np.ndarray, thr: float = 0.05) -> dict:
    d_pred, _ = cKDTree(gt_pts).query(pred_pts)
    d_gt, _ = cKDTree(pred_pts).query(gt_pts)
    p, r = float((d_pred < thr).mean()), float((d_gt < thr).mean())
    return {
        "P": p,
        "R": r,
        "F": 2 * p * r / max(p + r, 1e-12),
        "acc": d_pred.mean(),
        "comp": d_gt.mean(),
        "chamfer": 0.5 * (d_pred.mean() + d_gt.mean()),
    }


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


def _sorted_dump(f: TSDFFuser):
    d = f.volume.dump()
    order = np.argsort(encode_keys(d.block_coords))
    return d.block_coords[order], d.tsdf[order], d.weight[order], None if d.color is None else d.color[order]


def _assert_equals_dense(f: TSDFFuser, dense: DenseTSDFVolume, min_observed: int, only=None) -> None:
    coords, t, w, _ = _sorted_dump(f)
    if only is not None:  # restrict to these block keys
        keep = np.isin(encode_keys(coords), only)
        coords, t, w = coords[keep], t[keep], w[keep]
    r = f.block_resolution
    ar = np.arange(r)
    local = np.stack(np.meshgrid(ar, ar, ar, indexing="ij"), -1).reshape(-1, 3)
    vox = (coords[:, None, :] * r + local[None]).reshape(-1, 3)
    t_ref, w_ref = dense.values_at(vox)
    t, w = t.reshape(-1), w.reshape(-1)
    assert (w > 0).sum() > min_observed
    np.testing.assert_allclose(w, w_ref, atol=1e-6)
    np.testing.assert_allclose(t, t_ref, atol=1e-5)
    if only is None:
        band_dense = int(((dense.weight > 0) & (dense.tsdf < 1)).sum())
        assert band_dense == int(((w > 0) & (t < 1)).sum())


def test_torch_equals_dense_reference_many_frames(room_scene):
    """Six nearby frames (running averages, both update rates): in the blocks that every frame
    touched (the sparse volume carves free space only in blocks a frame touches) the values equal
    the dense reference's. (At least 15 common blocks: the band allocation touches fewer blocks per
    frame than the old ±trunc cube, which gave >= 30 here.)"""
    _, frames = room_scene
    sel = frames[:3] * 2
    f = fuse(sel)
    common = None
    for fr in sel:
        keys = fuse([fr]).volume.all_keys()
        common = keys if common is None else np.intersect1d(common, keys)
    assert len(common) >= 15
    _assert_equals_dense(f, _dense(sel), 5_000, only=common)
    # weights took both rates: some voxels saw conf < w_old (2 %), the first observations took 5 %
    _, _, w, _ = _sorted_dump(f)
    assert w.max() > 0.06 and 0 < w[w > 0].min() < 0.05


NEAR_VIEWS = [
    ((1.35, 0.2, 1.0), (1.8, 0.3, 1.0)),
    ((1.3, -1.0, 1.2), (1.8, -1.3, 1.0)),
    ((0.0, 0.0, 1.2), (1.0, 0.6, 0.9)),
]


def test_torch_equals_dense_reference_near_camera_and_far_cut(room_scene):
    """Blocks straddling the camera plane (z <= 0), the max-depth cut and the image border take the
    per-voxel mask path; still equal to the dense reference (one frame per volume)."""
    mesh, _ = room_scene
    from fusion_scene import render_depth

    W, H = 64, 48
    K = np.array([[0.9 * W, 0, W / 2], [0, 0.9 * W, H / 2], [0, 0, 1.0]])
    frames = []
    for eye, target in NEAR_VIEWS[:2]:
        T = look_at(eye, target)  # walls 0.25 m / 0.3 m away
        frames.append((render_depth(mesh, K, T, W, H), K, T))
    assert np.nanmin(frames[0][0]) < 0.3
    for max_depth in (1.2, 3.0):
        for d, K_, T in frames:
            f = TSDFFuser(max_depth=max_depth)
            dense = DenseTSDFVolume((-2.2, -2.0, -0.7), (2.2, 2.0, 3.2), 0.04, max_depth=max_depth)
            f.integrate(d, K_, T)
            dense.integrate(d, K_, invert_pose(T))
            _assert_equals_dense(f, dense, 100)


def test_block_index_growth_sorted_fallback_and_chunking_give_identical_volumes(room_scene, monkeypatch):
    """The dense block-index grid grows as the camera moves away (here: the views repeated
    20.48 m further along x); a volume forced onto the sorted-key index, and one updated in tiny block chunks, hold
    bit-identical blocks; lookups outside the grid read as unobserved."""
    from simplerecon.fusion import tsdf_torch

    _, frames = room_scene
    shifted = []
    for i, (d, K, T) in enumerate(frames[:4] + frames[:4]):
        T = T.copy()
        T[0, 3] += 20.48 * (i // 4)  # frames 4..7: the same views, 20 m further along x
        shifted.append((d, K, T))
    color = np.full(frames[0][0].shape + (3,), 200, np.uint8)

    def run(**attrs):
        f = TSDFFuser()
        for k, v in attrs.items():
            setattr(f.volume, k, v)
        for d, K, T in shifted:
            f.integrate(d, K, T, color_hw3=color)
        return f

    ref = run()
    assert ref.volume.grid is not None and ref.volume.grid_dims[0] * ref.volume.block_size > 20.0
    chunked = run(chunk_blocks=7)
    monkeypatch.setattr(tsdf_torch, "GRID_MAX_CELLS", 1000)
    sorted_keys = run()
    assert sorted_keys.volume.grid is None and sorted_keys.volume.keys.numel() == sorted_keys.n_blocks
    a = _sorted_dump(ref)
    for other in (chunked, sorted_keys):
        b = _sorted_dump(other)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
    assert abs(ref.n_blocks - 2 * fuse(frames[:4]).n_blocks) <= 4  # 20.48 m = 64 blocks
    far = np.array([[10_000, 0, 0], [-3, -3, -3]])  # outside the grid / not allocated
    for f in (ref, sorted_keys):
        t, w, c = f.volume.gather(far)
        assert (t == -1).all() and (w == 0).all() and (c == 0).all()
    # the same room 20 m further meshes the same (up to the shift)
    m = ref.extract_mesh()
    v = np.asarray(m.vertices)
    near, farv = v[v[:, 0] < 10], v[v[:, 0] >= 10] - np.array([20.48, 0, 0])
    assert len(near) > 1000 and len(farv) > 1000
    d, _ = cKDTree(near).query(farv)
    assert np.median(d) < 0.02


@torch.no_grad()
def _plain_integrate(vol, depth, K, cam_T_world, color=None):
    """Reference: the straightforward masked formulation of the official update (boolean masks,
    ``torch.where``), on the same blocks and voxel projection as ``TorchTSDFVolume.integrate``."""
    d = torch.nan_to_num(torch.as_tensor(depth, dtype=torch.float32), nan=0.0, posinf=0.0, neginf=0.0)
    d = torch.where(d < vol.max_depth, d, torch.zeros_like(d)).clamp_(min=0.0)
    H, W = d.shape
    d = d.reshape(-1)
    valid = (d > 0).float()
    if not bool(valid.any()):
        return
    rays = vol._pixel_rays(K, H, W)
    st = vol._alloc_stride()
    dpad = vol._depth_pad(torch.as_tensor(depth, dtype=torch.float32), st)
    coords, lo, hi = vol._touched_blocks(dpad, H, W, st, rays, invert_pose(cam_T_world))
    slots = vol._allocate(coords, lo, hi)
    P = torch.as_tensor(K @ cam_T_world[:3, :]).to(torch.float32)
    Pr, Pt = P[:, :3], P[:, 3]
    base = (coords.to(torch.float32) * vol.block_size) @ Pr.T + Pt
    off = (vol.local_offsets * vol.voxel_size) @ Pr.T
    uz, vz, z = (base[:, i : i + 1] + off[:, i] for i in range(3))
    inv_z = 1.0 / z
    ui, vi = torch.floor(uz * inv_z), torch.floor(vz * inv_z)
    inb = (z > 0) & (z < vol.max_depth) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
    pix = torch.where(inb, vi * W + ui, torch.zeros_like(ui)).to(torch.int64)
    dv = d[pix]
    sdf = dv - z
    conf = (1.0 - (dv - 0.5) / (vol.max_depth - 0.5)).clamp_(0.0, 1.0).square_()
    upd = inb & (dv > 0) & (sdf > -vol.trunc) & (conf > 0)
    tsdf_new = (sdf / vol.trunc).clamp_(-1.0, 1.0)
    w_old, t_old = vol.weight[slots], vol.tsdf[slots]
    w_new = torch.where(upd, conf * torch.where(conf < w_old, 0.02, 0.05), torch.zeros_like(conf))
    w_sum = w_old + w_new
    safe = torch.where(upd, w_sum, torch.ones_like(w_sum))
    vol.tsdf[slots] = torch.where(upd, (t_old * w_old + tsdf_new * w_new) / safe, t_old)
    vol.weight[slots] = torch.where(upd, w_sum.clamp(max=1.0), w_old)
    if color is not None:
        vol._ensure_color()
        c_old = vol.color[slots]
        c_new = torch.as_tensor(color, dtype=torch.float32).reshape(-1, 3)[pix]
        a, b = (w_old / safe)[..., None], (w_new / safe)[..., None]
        vol.color[slots] = torch.where(upd[..., None], c_old * a + c_new * b, c_old)


@pytest.mark.parametrize("kernel", [False, True], ids=["tensor-ops", "c-kernel"])
def test_fast_update_is_bit_identical_to_plain_masked_update(room_scene, kernel):
    """The mask-free update (border-padded maps, 0/1 float masks, lerp selections, work buffers,
    block chunks), and the C voxel-update kernel used on CPU, give exactly the values of the plain
    masked formulation: many frames (running averages, both rates, colour), near-camera views, a
    max-depth cut, NaN / inf / negative depth."""
    import shutil

    from simplerecon.core.native import kernels_enabled
    from simplerecon.fusion.tsdf_torch import TorchTSDFVolume, _update_kernel

    if kernel:
        if not kernels_enabled() or not (shutil.which("cc") or shutil.which("gcc")):
            pytest.skip("no C compiler / kernels disabled: the tensor-op update is used")
        assert _update_kernel() is not None  # a compiler is present: the kernel builds

    mesh, frames = room_scene
    from fusion_scene import render_depth

    W, H = 128, 96
    K = frames[0][1]
    seq = [(d, T) for d, _, T in frames[:10]]
    for eye, target in NEAR_VIEWS:
        T = look_at(eye, target)
        seq.append((render_depth(mesh, K, T, W, H), T))
    d, T = seq[1]
    d = d.copy()
    d[:10] = np.inf
    d[10:20] = -1.0
    d[20:30, :40] = 0.0
    seq.append((d, T))
    rng = np.random.default_rng(0)
    threads = torch.get_num_threads()
    if kernel:
        torch.set_num_threads(2)  # the kernel's blocks are split over two threads
    try:
        _run_fast_vs_plain(TorchTSDFVolume, seq, K, W, H, kernel, rng)
    finally:
        torch.set_num_threads(threads)


def _run_fast_vs_plain(TorchTSDFVolume, seq, K, W, H, kernel: bool, rng) -> None:
    for max_depth in (3.0, 1.5):
        fast = TorchTSDFVolume(max_depth=max_depth)
        fast.use_kernel = kernel
        fast.chunk_blocks = 50  # several chunks per frame (tensor ops)
        fast.kernel_parallel_voxels = 0 if kernel else fast.kernel_parallel_voxels  # kernel: split over threads
        plain = TorchTSDFVolume(max_depth=max_depth)
        plain.use_kernel = kernel  # (its block allocation: the same path as ``fast``)
        for i, (d, T) in enumerate(seq):
            col = rng.uniform(0, 255, (H, W, 3)).astype(np.float32) if i % 3 == 0 else None
            cTw = invert_pose(T)
            fast.integrate(d, K, cTw, None if col is None else torch.from_numpy(col))
            _plain_integrate(plain, d, K, cTw, col)
            assert fast.n_blocks == plain.n_blocks
            n = fast.n_blocks
            assert torch.equal(fast.slot_coords[:n], plain.slot_coords[:n])
            assert torch.equal(fast.tsdf[:n], plain.tsdf[:n]), i
            assert torch.equal(fast.weight[:n], plain.weight[:n]), i
            if col is not None or fast.color is not None:
                assert torch.equal(fast.color[:n], plain.color[:n]), i
        w = fast.weight[:n]
        assert (w > 0).sum() > 20_000 and w.max() > 0.06  # both rates were exercised


@pytest.mark.parametrize("res", [5, 12])
def test_c_kernel_equals_tensor_ops_for_other_block_sizes(room_scene, res):
    """Blocks of 5³ (125 voxels, not a multiple of the vector width) and 12³ (1728, more than one
    kernel pass): the C allocation and update equal the tensor-op ones (same blocks in the same
    slots, same values, colour included)."""
    from simplerecon.fusion.tsdf_torch import TorchTSDFVolume, _update_kernel

    if _update_kernel() is None:
        pytest.skip("no C compiler / kernels disabled")
    _, frames = room_scene
    vols = []
    for kernel in (True, False):
        v = TorchTSDFVolume(block_resolution=res)
        v.use_kernel = kernel
        for i, (d, K, T) in enumerate(frames[:6]):
            col = torch.full(d.shape + (3,), 10.0 * i)
            v.integrate(d, K, invert_pose(T), col)
        vols.append(v)
    a, b = vols
    n = a.n_blocks
    assert n == b.n_blocks and n > 20 and torch.equal(a.slot_coords[:n], b.slot_coords[:n])
    assert torch.equal(a.tsdf[:n], b.tsdf[:n]) and torch.equal(a.weight[:n], b.weight[:n])
    assert torch.equal(a.color[:n], b.color[:n])
    assert (a.weight[:n] > 0).sum() > 5_000


def _cube_rule_blocks(d, K, T, voxel: float, trunc: float, res: int = 8) -> int:
    """Blocks of the old allocation rule: the axis-aligned cube point ± trunc of every depth point."""
    p = _backproject(d, K, T)
    p = p[np.isfinite(d) & (d > 0) & (d < 3.0)]
    B = res * voxel
    lo, hi = np.floor((p - trunc) / B).astype(np.int64), np.floor((p + trunc) / B).astype(np.int64)
    blocks = set()
    for i in (0, 1):
        for j in (0, 1):
            for k in (0, 1):
                c = np.stack([(lo, hi)[i][:, 0], (lo, hi)[j][:, 1], (lo, hi)[k][:, 2]], 1)
                blocks.update(map(tuple, c))
    return len(blocks)


@pytest.mark.parametrize(
    "voxel, tile, kernel",
    [
        (0.04, None, True),
        pytest.param(0.02, None, True, marks=pytest.mark.slow),
        (0.04, 4, True),
        pytest.param(0.02, 3, True, marks=pytest.mark.slow),
        (0.04, None, False),
        (0.04, 4, False),
    ],
)
def test_band_allocation_keeps_every_band_voxel_of_dense_reference(room_scene, sweep_scene, voxel, tile, kernel):
    """Blocks are allocated along each pixel's viewing cone within [d - trunc, d + trunc] only, yet
    every voxel the official rule puts in the truncation band (weight > 0, |tsdf| < 1) lies in an
    allocated block with the dense reference's values (one frame per volume: the room circuit,
    the sweep and views close to walls), and fewer blocks than the old ±trunc cube rule. ``tile``:
    allocation on pixel tiles (the default for wide depth maps; these test images are small, so
    by default they use single pixels), still conservative. ``kernel``: the C allocation (CPU
    default) or the tensor-op one."""
    mesh, frames = room_scene
    from fusion_scene import render_depth

    views = frames if voxel == 0.04 else frames[::5]
    views = views + sweep_scene[1][::3]
    W, H = 64, 48
    Kn = np.array([[0.9 * W, 0, W / 2], [0, 0.9 * W, H / 2], [0, 0, 1.0]])
    for eye, target in NEAR_VIEWS:
        T = look_at(eye, target)
        views = views + [(render_depth(mesh, Kn, T, W, H), Kn, T)]
    n_band = n_blocks = n_cube = n_xor = n_diff = 0
    r = 8
    ar = np.arange(r)
    local = np.stack(np.meshgrid(ar, ar, ar, indexing="ij"), -1).reshape(-1, 3)
    for d, K, T in views:
        f = TSDFFuser(voxel_size=voxel)
        f.volume.alloc_tile = tile
        f.volume.use_kernel = kernel
        f.integrate(d, K, T)
        dense = DenseTSDFVolume((-2.2, -2.0, -0.7), (2.2, 2.0, 3.2), voxel)
        dense.integrate(d, K, invert_pose(T))
        coords, t, w, _ = _sorted_dump(f)
        vox = (coords[:, None, :] * r + local[None]).reshape(-1, 3)
        t, w = t.reshape(-1), w.reshape(-1)
        band = (w > 0) & (np.abs(t) < 1)
        dense_band = (dense.weight > 0) & (dense.tsdf.abs() < 1)
        # every band voxel of the dense reference lies in an allocated block (exact) ...
        dense_idx = np.stack(np.nonzero(dense_band.reshape(dense.dims).numpy()), 1) + dense.origin_index
        need = np.unique(encode_keys(np.floor_divide(dense_idx, r)))
        assert len(need) > 0 and np.isin(need, encode_keys(coords)).all()
        # ... and the sparse volume holds the same band with the same values, up to the odd voxel
        # whose projection rounds onto the neighbouring pixel (block origin + offset vs the dense
        # grid's own float32 points)
        key = lambda v: (v[:, 0] * 4096 + v[:, 1]) * 4096 + v[:, 2]  # noqa: E731
        a, b = key(vox[band] + 2048), key(dense_idx + 2048)
        assert len(b) > 100
        n_xor += len(np.setxor1d(a, b))
        t_ref, w_ref = dense.values_at(vox)
        same = (np.abs(w - w_ref) <= 1e-6) & (np.abs(t - t_ref) <= 1e-5)
        n_diff += int((~same).sum())  # (the old cube rule: 25 of 8771 in the third near view, too)
        n_band += int(band.sum())
        n_blocks += f.n_blocks
        n_cube += _cube_rule_blocks(d, K, T, voxel, f.volume.trunc)
    assert n_band > 20_000
    assert n_xor <= 3e-3 * n_band and n_diff <= 3e-3 * n_band, (n_xor, n_diff, n_band)
    if tile is None:
        assert n_blocks < 0.95 * n_cube, (n_blocks, n_cube)  # 2 cm: 0.92


def test_frames_of_another_size_do_not_read_the_previous_frame(room_scene):
    """A frame of another H x W (same padded size) after a full frame must not see the previous
    frame's depth outside its own image: integrating the top rows alone equals integrating the
    full-size frame with the other rows set to NaN."""
    _, frames = room_scene
    (d0, K0, T0), (d1, K1, T1) = frames[0], frames[2]
    H = d1.shape[0]
    top = np.ascontiguousarray(d1[: H // 2])  # same K: cutting rows off the bottom keeps the principal point
    padded = d1.copy()
    padded[H // 2 :] = np.nan
    a = TSDFFuser()
    a.integrate(d0, K0, T0)
    a.integrate(top, K1, T1)
    b = TSDFFuser()
    b.integrate(d0, K0, T0)
    b.integrate(padded, K1, T1)
    ca, ta, wa, _ = _sorted_dump(a)
    cb, tb, wb, _ = _sorted_dump(b)
    np.testing.assert_array_equal(ca, cb)
    np.testing.assert_array_equal(wa, wb)
    np.testing.assert_array_equal(ta, tb)


@pytest.mark.parametrize("kernel", [False, True], ids=["tensor-ops", "c-kernel"])
def test_integrate_leaves_torch_threads_alone(room_scene, monkeypatch, kernel):
    """With several CPU threads, ``integrate`` never calls torch.set_num_threads (a process-wide
    setting) unless the volume opts in with ``serial_bookkeeping=True``; that opt-in restores the
    count and fuses the same values."""
    from simplerecon.fusion.tsdf_torch import TorchTSDFVolume

    _, frames = room_scene
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    calls: list[int] = []
    set_threads = torch.set_num_threads
    monkeypatch.setattr(torch, "set_num_threads", lambda n: (calls.append(n), set_threads(n))[1])
    try:
        vols = []
        for serial in (False, True):
            v = TorchTSDFVolume(serial_bookkeeping=serial)
            v.use_kernel = kernel
            v.parallel_voxels = 0  # (tensor ops: the multi-threaded update branch)
            for d, K, T in frames[:4]:
                assert v.integrate(d, K, invert_pose(T)) > 0
                assert torch.get_num_threads() == 2
            if not serial:
                assert calls == []
            vols.append(v)
        assert calls and torch.get_num_threads() == 2  # the opt-in changed the count, and restored it
        a, b = vols
        n = a.n_blocks
        assert n == b.n_blocks and torch.equal(a.tw[:n], b.tw[:n])
        b.load_dump(b.dump())
        assert b.serial_bookkeeping
    finally:
        set_threads(threads)
