"""The fused C kernel of the feature volume's per-plane MLP inputs (core/kernels/feature_volume.c) equals
the tensor-op fast path: ``var`` itself, the cost volume and whole models (lite, official hero fixture)."""

from __future__ import annotations

import shutil

import pytest
import torch
import torch.nn.functional as F
from fixture_weights import load_fixture, normalised_images, official_state_dict

from simplerecon import load_model, native
from simplerecon.core import geometry
from simplerecon.model import build_model
from simplerecon.model import cost_volume as cvm

H, W, M, C = 24, 32, 7, 16

pytestmark = pytest.mark.skipif(
    not (shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")) or not native.kernels_enabled(),
    reason="no C compiler / kernels disabled: the feature volume uses its tensor ops",
)


def _scene(seed=0):
    """Poses a few cm to ~1 m apart; one source turned 100 degrees (points behind it), one far off to the
    side (samples outside its image)."""
    g = torch.Generator().manual_seed(seed)
    K = torch.eye(4).repeat(1, M, 1, 1)
    K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2] = 29.0, 29.5, 16.2, 11.9
    Tw = torch.eye(4, dtype=torch.float64).repeat(1, M + 1, 1, 1)
    for k in range(1, M + 1):
        axis = torch.randn(3, generator=g).tolist()
        Tw[0, k, :3, :3] = torch.from_numpy(geometry.rotation_matrix(axis, 0.1 * float(torch.rand(1, generator=g))))
        Tw[0, k, :3, 3] = 0.05 + 0.2 * torch.randn(3, generator=g, dtype=torch.float64)
    Tw[0, 2, :3, :3] = torch.from_numpy(geometry.rotation_matrix([0.0, 1.0, 0.0], 1.75))
    Tw[0, 3, :3, 3] = torch.tensor([1.2, 0.1, 0.0], dtype=torch.float64)
    cT = geometry.invert_pose(Tw)
    src_T_ref = (cT[:, 1:] @ Tw[:, :1]).float()
    ref_T_src = (cT[:, :1] @ Tw[:, 1:]).float()
    return src_T_ref, ref_T_src, K, torch.linalg.inv(K[:, 0])


def _torch_var(vol, feats, ref, src_T_ref, ref_T_src, K, invK, d_c, mlp):
    rays, A, t = vol._plane_points(invK, K, src_T_ref)
    rnorm = geometry.vector_norm(rays, dim=1)
    rdotc = torch.einsum("bkx,bxn->bkn", ref_T_src[:, :, :3, 3], geometry.normalize_vectors(rays, dim=1))
    c = ref_T_src[:, :, :3, 3]
    return vol._chunk_inputs(feats, ref, A[0], t[0], rays[0], rnorm[0], c[0], rdotc[0], d_c, mlp)


def test_kernel_var_matches_tensor_ops_and_float64_reference():
    torch.manual_seed(0)
    vol = cvm.FeatureVolume(H, W, 12, 0.25, 5.0, num_sources=M, matching_dim=C).eval()
    src_T_ref, ref_T_src, K, invK = _scene()
    feats, ref = torch.randn(M, C, H, W), torch.randn(C, H * W)
    planes, N = vol.depth_planes(), H * W
    mlp = cvm._ChunkedMLP(vol.mlp, vol._split_weights()[0], torch.device("cpu"), torch.float32)
    kern = vol._var_kernel(torch.device("cpu"), torch.float32, C, mlp.Fv)
    assert kern is not None
    rays64 = invK.double()[:, :3, :3] @ vol.backprojector.pix_coords_13N.double()
    P64 = (K.double() @ src_T_ref.double())[:, :, :3]
    kern.prepare(feats, ref, P64[0], rays64[0], ref_T_src[0, :, :3, 3], planes)
    o_mask, o_z, o_dot, o_ray = M * C, M * C + M, M * C + 2 * M, M * C + 4 * M
    for s in (0, 5, 10):  # (a partial last chunk too)
        d_c = planes[s : s + 5]
        Dc = d_c.numel()
        with torch.inference_mode():
            v0 = _torch_var(vol, feats, ref, src_T_ref, ref_T_src, K, invK, d_c, mlp).reshape(mlp.Fv, Dc * N)
        v1 = kern.columns(s * N, (s + Dc) * N).clone()
        assert torch.equal(v1[o_mask:o_z], v0[o_mask:o_z]) and torch.equal(v1[-1], v0[-1])
        # warped features and dot products: 1e-4 relative, the rounding of the tensor path's float32
        # projection (about 1e-5 px) times the feature gradient; the float64 check below is tight
        for a, b, tol in ((0, o_mask, 1e-4), (o_z, o_dot, 1e-5), (o_dot, o_dot + M, 1e-4), (o_dot + M, o_ray, 1e-5)):
            scale = max(1.0, v0[a:b].abs().max().item())
            assert (v1[a:b] - v0[a:b]).abs().max().item() <= tol * scale, (s, a)
        assert (v1[o_ray:-1] - v0[o_ray:-1]).abs().max().item() <= 1e-6  # (unit vectors)
        # the kernel's float64 projection: the warped features equal a float64 grid_sample
        d64 = d_c.double().view(1, Dc, 1)
        cam = [P64[0, :, i, :3] @ rays64[0] for i in range(3)]
        cam = [cam[i][:, None] * d64 + P64[0, :, i, 3].view(M, 1, 1) for i in range(3)]
        div = torch.where(cam[2].abs() > 1e-8, cam[2] + 1e-8, torch.ones_like(cam[2]))
        grid = torch.stack([((cam[0] / div) / W - 0.5) * 2, ((cam[1] / div) / H - 0.5) * 2], -1)
        w64 = F.grid_sample(feats.double(), grid.view(M, Dc * H, W, 2), align_corners=False)
        assert (v1[:o_mask].double() - w64.reshape(M * C, Dc * N)).abs().max().item() < 2e-6
    m = v0[o_mask:o_z]
    assert 0.0 < m.mean().item() < 1.0  # some points behind a source
    assert (v0[:o_mask] == 0).float().mean().item() > 0.05  # some samples outside the source images
    # any column range (rows padded in the buffer) gives the same values
    part = kern.columns(10 * N + 37, 11 * N + 5)
    assert part.stride(0) > part.shape[1] and torch.equal(part, v1[:, 37 : N + 5])


def test_feature_volume_with_kernel_matches_tensor_ops():
    torch.manual_seed(1)
    vol = cvm.FeatureVolume(H, W, 20, 0.25, 5.0, num_sources=M, matching_dim=C).eval()
    vol.kernel_columns = 200  # several chunks per plane, a partial one too
    ref, src = torch.randn(1, C, H, W), torch.randn(1, M, C, H, W)
    geo = _scene(2)
    with torch.inference_mode():
        out = {}
        for k in (False, True):
            vol.use_kernel = k
            out[k] = vol(ref, src, *geo, return_mask=True, fast=True)
        slow = vol(ref, src, *geo, return_mask=True, fast=False)
    (c0, a0, m0), (c1, a1, m1) = out[False], out[True]
    scale = max(1.0, c0.abs().max().item())
    assert (c1 - c0).abs().max().item() <= 1e-5 * scale
    assert (c1 - slow[0]).abs().max().item() <= 1e-4 * scale
    assert torch.equal(m0, m1) and torch.equal(m1, slow[2]) and 0.0 < m1.float().mean().item() < 1.0
    assert (a0 == a1).float().mean().item() >= 0.999


def _compare_models(model, inputs, tol):
    out = {}
    with torch.inference_mode():
        for k in (False, True):
            model.cost_volume.use_kernel = k
            out[k] = model(*inputs, fast=True)
    model.cost_volume.use_kernel = True
    for i in range(4):
        d = (out[True][f"log_depth_s{i}"] - out[False][f"log_depth_s{i}"]).abs().max().item()
        assert d <= tol, (i, d)
    assert torch.equal(out[True]["mask"], out[False]["mask"])


def test_lite_model_with_kernel_matches_tensor_ops():
    torch.manual_seed(0)
    model = build_model("lite", image_width=128, image_height=96).eval()
    g = torch.Generator().manual_seed(0)
    V = model.config.num_views
    images = torch.randn(1, V, 3, 96, 128, generator=g)
    K = torch.from_numpy(geometry.make_K(110.0, 111.0, 64.3, 47.8)).float().repeat(1, V, 1, 1)
    Tw = torch.eye(4).repeat(1, V, 1, 1)
    for v in range(1, V):
        Tw[0, v, :3, :3] = torch.from_numpy(geometry.rotation_matrix([0.3, 1.0, 0.1], 0.03 * v)).float()
        Tw[0, v, :3, 3] = torch.tensor([0.04 * v, -0.01 * v, 0.02])
    _compare_models(model, (images, K, Tw), 1e-5)


@pytest.mark.slow
def test_hero_fixture_with_kernel_matches_tensor_ops():
    torch.set_num_threads(2)
    fx = load_fixture()
    model = load_model(official_state_dict(fx["weights"]))
    I = fx["inputs"]
    _compare_models(model, (normalised_images(I["images_u8"])[None], I["K_full"][None], I["world_T_cam"][None]), 2e-5)
