"""Camera geometry against hand-derived values and round trips."""

import math

import numpy as np
import pytest
import torch

from simplerecon.core.geometry import (
    backproject_depth,
    flip_K,
    flip_pose,
    invert_pose,
    make_K,
    normals_from_depth,
    pairwise_pose_measures,
    pixel_grid,
    pose_distance,
    project_points,
    relative_pose,
    reproject_depth,
    rotation_matrix,
    scale_intrinsics,
    transform_points,
)


def pose(R=None, t=(0, 0, 0)):
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


def random_poses(n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        axis = rng.normal(size=3)
        out.append(pose(rotation_matrix(axis, rng.uniform(-math.pi, math.pi)), rng.normal(size=3)))
    return np.stack(out)


def test_make_K_and_scale_intrinsics_hand_values():
    K = make_K(100.0, 90.0, 50.0, 40.0)
    assert K.shape == (4, 4) and make_K(1, 1, 0, 0, size4=False).shape == (3, 3)
    K2 = scale_intrinsics(K, (100, 80), (200, 40))
    np.testing.assert_allclose(K2[:3, :3], [[200, 0, 100], [0, 45, 20], [0, 0, 1]])
    assert K[0, 0] == 100  # input untouched
    Kt = scale_intrinsics(torch.tensor(K[None]), (100, 80), (50, 20))
    np.testing.assert_allclose(Kt[0, :3, :3].numpy(), [[50, 0, 25], [0, 22.5, 10], [0, 0, 1]])


def test_scale_intrinsics_is_exact_for_pixel_centres():
    # A pixel centre of the 4x3 image covers pixel centres region exactly 2x in the 8x6 image.
    K = make_K(3.0, 3.0, 2.0, 1.5)
    K_hi = scale_intrinsics(K, (4, 3), (8, 6))
    X = torch.tensor([[[0.7], [-0.2], [2.0], [1.0]]], dtype=torch.float64)
    I = torch.eye(4, dtype=torch.float64)[None]
    uv_lo, _ = project_points(X, torch.tensor(K[None]), I)
    uv_hi, _ = project_points(X, torch.tensor(K_hi[None]), I)
    np.testing.assert_allclose(uv_hi.numpy(), 2 * uv_lo.numpy(), atol=1e-9)
    # the image centre (pixel-corner convention: W/2) projects to cx
    assert K_hi[0, 2] == 4.0 and K_hi[1, 2] == 3.0


def test_invert_pose_hand_case_and_round_trip():
    R = rotation_matrix([0, 0, 1], math.pi / 2)  # x -> y
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    T = pose(R, (1, 2, 3))
    Ti = invert_pose(T)
    # inverse translation = -R^T t = -(2, -1, 3)
    np.testing.assert_allclose(Ti[:3, 3], [-2, 1, -3], atol=1e-12)
    np.testing.assert_allclose(T @ Ti, np.eye(4), atol=1e-12)
    P = random_poses(5)
    np.testing.assert_allclose(invert_pose(P) @ P, np.broadcast_to(np.eye(4), P.shape), atol=1e-12)
    Pt = torch.tensor(P)
    np.testing.assert_allclose(invert_pose(Pt).numpy(), np.linalg.inv(P), atol=1e-12)


def test_relative_pose_hand_case():
    ref = pose(t=(1, 0, 0))
    src = pose(t=(3, 0, 0))
    rel = relative_pose(ref, src)  # src in ref frame
    np.testing.assert_allclose(rel[:3, 3], [2, 0, 0])
    # with the reference turned 90 deg about z, world +x is the ref camera's -y
    ref2 = pose(rotation_matrix([0, 0, 1], math.pi / 2), (1, 0, 0))
    np.testing.assert_allclose(relative_pose(ref2, src)[:3, 3], [0, -2, 0], atol=1e-12)


def test_transform_points_batched_matches_loop():
    P = torch.tensor(random_poses(3))
    pts = torch.randn(3, 5, 3, dtype=torch.float64)
    out = transform_points(P, pts)
    for b in range(3):
        ref = (P[b, :3, :3] @ pts[b].T).T + P[b, :3, 3]
        torch.testing.assert_close(out[b], ref)


def test_pixel_grid_centres():
    g = pixel_grid(2, 3)
    assert g.shape == (1, 3, 6)
    np.testing.assert_allclose(g[0, :, 4].numpy(), [1.5, 1.5, 1.0])  # v=1, u=1


def test_backproject_hand_value_and_projection_round_trip():
    K = torch.tensor(make_K(2.0, 4.0, 1.0, 1.0)[None], dtype=torch.float64)
    depth = torch.full((1, 1, 2, 2), 2.0, dtype=torch.float64)
    depth[0, 0, 1, 1] = 3.0
    pts = backproject_depth(depth, torch.linalg.inv(K))
    # pixel (0,0): centre (0.5, 0.5) -> x = 2*(0.5-1)/2 = -0.5, y = 2*(0.5-1)/4 = -0.25
    np.testing.assert_allclose(pts[0, :, 0].numpy(), [-0.5, -0.25, 2.0, 1.0])
    # pixel (1,1): centre (1.5, 1.5), depth 3 -> (0.75, 0.375, 3)
    np.testing.assert_allclose(pts[0, :, 3].numpy(), [0.75, 0.375, 3.0, 1.0])
    T = torch.tensor(random_poses(1, seed=3))
    world = T @ pts
    uv, z = project_points(world, K, invert_pose(T))
    np.testing.assert_allclose(uv[0].numpy(), pixel_grid(2, 2, dtype=torch.float64)[0, :2].numpy(), atol=1e-7)
    np.testing.assert_allclose(z[0, 0].numpy(), depth.reshape(-1).numpy(), atol=1e-7)


def test_reproject_depth_to_translated_camera():
    K = torch.tensor(make_K(10.0, 10.0, 8.0, 6.0)[None], dtype=torch.float64)
    depth = torch.full((1, 1, 12, 16), 2.0, dtype=torch.float64)
    src = torch.eye(4, dtype=torch.float64)[None]
    dst = src.clone()
    dst[0, 2, 3] = -1.0  # destination camera 1 m behind
    uv, z = reproject_depth(depth, torch.linalg.inv(K), src, K, dst)
    np.testing.assert_allclose(z.numpy(), 3.0, atol=1e-7)
    # x offsets from the principal point shrink by 2/3
    u_src = pixel_grid(12, 16, dtype=torch.float64)[0, 0]
    np.testing.assert_allclose(uv[0, 0].numpy(), 8 + (u_src.numpy() - 8) * 2 / 3, atol=1e-6)


def test_pose_distance_hand_values():
    comb, R_m, t_m = pose_distance(pose(t=(0.3, 0.4, 0)))
    assert t_m == pytest.approx(0.5) and R_m == pytest.approx(0.0) and comb == pytest.approx(0.5)
    # 90 deg: trace = 1 -> R = sqrt(2 (1 - 1/3)) = sqrt(4/3)
    c, R_m, _ = pose_distance(pose(rotation_matrix([0, 0, 1], math.pi / 2)))
    assert R_m == pytest.approx(math.sqrt(4 / 3)) and c == pytest.approx(math.sqrt(4 / 3))
    # 180 deg: trace = -1 -> sqrt(8/3); plus t = 1 -> combined sqrt(1 + 8/3)
    c, R_m, _ = pose_distance(pose(rotation_matrix([1, 0, 0], math.pi), (0, 0, 1)))
    assert R_m == pytest.approx(math.sqrt(8 / 3)) and c == pytest.approx(math.sqrt(1 + 8 / 3))
    # torch gives the same
    ct, Rt, tt = pose_distance(torch.tensor(pose(rotation_matrix([1, 0, 0], math.pi), (0, 0, 1))))
    assert float(ct) == pytest.approx(math.sqrt(1 + 8 / 3))


def test_pairwise_pose_measures_match_relative_pose():
    a, b = random_poses(4, seed=1), random_poses(6, seed=2)
    comb, R_m, t_m = pairwise_pose_measures(a, b)
    assert comb.shape == (4, 6)
    for i in range(4):
        for j in range(6):
            c, r, t = pose_distance(relative_pose(a[i], b[j]))
            assert comb[i, j] == pytest.approx(c, abs=1e-9)
            assert R_m[i, j] == pytest.approx(r, abs=1e-7)
            assert t_m[i, j] == pytest.approx(t, abs=1e-9)
    # symmetric, zero on the diagonal
    c_aa = pairwise_pose_measures(a, a)[0]
    np.testing.assert_allclose(c_aa, c_aa.T, atol=1e-9)
    np.testing.assert_allclose(np.diag(c_aa), 0, atol=1e-6)


def test_normals_fronto_parallel_and_tilted_plane():
    H, W = 12, 16
    K = make_K(10.0, 10.0, 8.0, 6.0)
    invK = torch.tensor(np.linalg.inv(K)[None])
    flat = torch.full((1, 1, H, W), 2.0, dtype=torch.float64)
    n = normals_from_depth(flat, invK)
    np.testing.assert_allclose(
        n[0, :, 3:-3, 3:-3].reshape(3, -1).T.numpy(), np.tile([0, 0, 1], ((H - 6) * (W - 6), 1)), atol=1e-6
    )
    # plane a x + c z = d with normal (a, 0, c): depth z = d / (a x' + c), x' the normalised ray
    a, c, d = 0.6, 0.8, 2.0
    u = (np.arange(W) + 0.5 - 8.0) / 10.0
    z = d / (a * u + c)
    depth = torch.tensor(np.tile(z, (H, 1))[None, None])
    n = normals_from_depth(depth, invK, blur=False)[0, :, 1:-1, 1:-1].reshape(3, -1).T.numpy()
    np.testing.assert_allclose(n, np.tile([a, 0, c], (len(n), 1)), atol=1e-9)


def test_rotation_matrix_is_rotation():
    R = rotation_matrix([1, 2, 3], 0.7)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(rotation_matrix([1, 0, 0], math.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-12)


def test_fast_vector_helpers_match_torch_functional():
    """normalize_vectors / cosine_similarity / vector_norm give torch.nn.functional's values and
    gradients (they only avoid torch's slow CPU reduction over a short middle axis); zero vectors
    stay zero (the eps clamp)."""
    import torch.nn.functional as F

    from simplerecon.core.geometry import cosine_similarity, normalize_vectors, vector_norm

    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 7, 3, 50, generator=g, dtype=torch.float64)
    x[0, 0, :, 0] = 0.0  # a zero vector
    y = torch.randn(2, 1, 3, 50, generator=g, dtype=torch.float64)
    xa, ya = x.clone().requires_grad_(), y.clone().requires_grad_()
    xb, yb = x.clone().requires_grad_(), y.clone().requires_grad_()
    n_ours, n_ref = normalize_vectors(xa, 2), F.normalize(xb, dim=2)
    torch.testing.assert_close(n_ours, n_ref, rtol=1e-12, atol=1e-12)
    assert (n_ours[0, 0, :, 0] == 0).all()
    c_ours = cosine_similarity(ya, xa, dim=2, eps=1e-5)
    c_ref = F.cosine_similarity(yb, xb, dim=2, eps=1e-5)
    torch.testing.assert_close(c_ours, c_ref, rtol=1e-10, atol=1e-10)
    assert c_ours.shape == (2, 7, 50) and c_ours.abs().max() <= 1 + 1e-12
    (n_ours.sum() + (c_ours * torch.arange(50.0, dtype=torch.float64)).sum()).backward()
    (n_ref.sum() + (c_ref * torch.arange(50.0, dtype=torch.float64)).sum()).backward()
    assert torch.isfinite(xa.grad).all()  # also at the zero vector (training must not see NaN)
    mask = torch.ones_like(x, dtype=torch.bool)
    mask[0, 0, :, 0] = False  # the gradient at the zero vector itself is a convention
    torch.testing.assert_close(xa.grad[mask], xb.grad[mask], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(ya.grad, yb.grad, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(vector_norm(x, 2), torch.linalg.vector_norm(x, dim=2), rtol=1e-12, atol=0)


@pytest.mark.parametrize("as_torch", [False, True])
def test_flipped_camera_sees_every_point_at_the_mirrored_pixel(as_torch):
    """flip_K + flip_pose: a world point lands at u' = W - u, v' = v, same depth (pixel-corner origin)."""
    W = 64
    K = make_K(50.0, 52.0, 23.0, 19.0)  # off-centre principal point, so the cx flip matters
    K[0, 1] = 0.7  # and a skew
    T = random_poses(3, seed=5)
    rng = np.random.default_rng(2)
    cam = np.concatenate([rng.uniform(-1, 1, (3, 2, 40)), rng.uniform(0.5, 4, (3, 1, 40)), np.ones((3, 1, 40))], 1)
    world = T @ cam  # [3, 4, N]: points in front of each camera
    conv = (lambda a: torch.tensor(a)) if as_torch else (lambda a: a)
    K0, T0 = K.copy(), T.copy()
    fK, fT = flip_K(conv(K), W), flip_pose(conv(T))
    assert np.array_equal(K, K0) and np.array_equal(T, T0)  # inputs untouched
    assert type(fK) is type(conv(K)) and type(fT) is type(conv(T))
    if as_torch:
        assert fK.dtype == torch.float64 and fT.dtype == torch.float64
    fK, fT = np.asarray(fK), np.asarray(fT)
    Kt, fKt = torch.tensor(K[None].repeat(3, 0)), torch.tensor(fK[None].repeat(3, 0))
    uv, z = project_points(torch.tensor(world), Kt, invert_pose(torch.tensor(T)))
    fuv, fz = project_points(torch.tensor(world), fKt, invert_pose(torch.tensor(fT)))
    np.testing.assert_allclose(fuv[:, 0].numpy(), W - uv[:, 0].numpy(), atol=1e-9)
    np.testing.assert_allclose(fuv[:, 1].numpy(), uv[:, 1].numpy(), atol=1e-9)
    np.testing.assert_allclose(fz.numpy(), z.numpy(), atol=1e-9)
    np.testing.assert_allclose(np.asarray(flip_pose(flip_pose(conv(T)))), T)
    np.testing.assert_allclose(np.asarray(flip_K(flip_K(conv(K), W), W)), K)
