"""Building blocks: blur pool, cost volumes (fast vs straightforward, hand-computed values), decoder, presets."""

from __future__ import annotations

import pytest
import torch

from simplerecon.core import geometry
from simplerecon.model import build_model
from simplerecon.model.cost_volume import DotProductVolume, FeatureVolume, mlp_input_width
from simplerecon.model.encoders import BlurPool, MatchingEncoder

torch.set_num_threads(2)
H, W, M, C = 24, 32, 7, 16


def _geometry(B=2, M=M, seed=0):
    K = torch.eye(4).repeat(B, M, 1, 1)
    K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2] = 29.0, 29.5, 16.2, 11.9
    Tw = torch.eye(4, dtype=torch.float64).repeat(B, M + 1, 1, 1)
    g = torch.Generator().manual_seed(seed)
    for b in range(B):
        for k in range(1, M + 1):
            axis = torch.randn(3, generator=g).tolist()
            Tw[b, k, :3, :3] = torch.from_numpy(
                geometry.rotation_matrix(axis, 0.08 * float(torch.rand(1, generator=g)))
            )
            Tw[b, k, :3, 3] = 0.15 * torch.randn(3, generator=g, dtype=torch.float64)
    cT = geometry.invert_pose(Tw)
    src_T_ref = (cT[:, 1:] @ Tw[:, :1]).float()
    ref_T_src = (cT[:, :1] @ Tw[:, 1:]).float()
    return src_T_ref, ref_T_src, K, torch.linalg.inv(K[:, 0])


def test_blurpool_filter_and_shape():
    bp = BlurPool(2, 4, 2)
    assert bp.filt.shape == (2, 1, 4, 4)
    expected = torch.tensor([1.0, 3.0, 3.0, 1.0])
    assert torch.allclose(bp.filt[0, 0], torch.outer(expected, expected) / 64)
    x = torch.full((1, 2, 191, 255), 3.0)
    y = bp(x)
    assert y.shape == (1, 2, 96, 128)
    assert torch.allclose(y, torch.full_like(y, 3.0))  # constant stays constant (reflect padding)
    imp = torch.zeros(1, 2, 8, 8)
    imp[0, :, 3, 3] = 64.0
    out = bp(imp)  # pad (1,2) -> output (i, j) covers padded rows 2i..2i+3 = input rows 2i-1..2i+2
    assert out[0, 0, 1, 1].item() == pytest.approx(9.0)  # centre taps 3*3
    assert out[0, 0, 2, 2].item() == pytest.approx(1.0)  # corner taps 1*1
    assert out[0, 0, 0, 0].item() == pytest.approx(0.0)


def test_matching_encoder_shapes_and_normalisation():
    enc = MatchingEncoder(16).eval()
    with torch.no_grad():
        f = enc(torch.randn(2, 3, 96, 128))
    assert f.shape == (2, 16, 24, 32)
    assert f.mean(dim=(2, 3)).abs().max().item() < 1e-4  # final InstanceNorm
    assert (f.var(dim=(2, 3), unbiased=False) - 1).abs().max().item() < 1e-2


def test_matching_encoder_fast_path_equals_module_path():
    """Folded BatchNorm, shifted-maxima max-pool into a reflect-padded buffer, the two-pass instance norm
    into a replicate-padded buffer give the module's features (channels-last and not, odd sizes too)."""
    torch.manual_seed(3)
    enc = MatchingEncoder(16)
    for m in enc.modules():
        if isinstance(m, torch.nn.BatchNorm2d):  # non-trivial eval statistics so the folding is exercised
            m.running_mean.normal_(0, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.normal_(0, 0.2)
    enc.eval()
    x = torch.randn(3, 3, 96, 128) * 2 + 0.5
    with torch.inference_mode():
        ref = enc(x)
        fast = enc(x, fast=True)
        assert fast.is_contiguous()
        assert (fast - ref).abs().max().item() < 1e-4
        enc.net[1].running_mean.add_(1.0)  # folded weights follow parameter/buffer changes
        ref2 = enc(x)
        assert (ref2 - ref).abs().max().item() > 1e-2
        assert (enc(x, fast=True) - ref2).abs().max().item() < 1e-4
        enc.net[1].running_mean.sub_(1.0)
        for shape in ((2, 3, 40, 72), (1, 3, 44, 36)):
            y = torch.randn(*shape)
            ref3 = enc(y)
            assert (enc(y, fast=True) - ref3).abs().max().item() < 1e-4
            assert (enc(y.contiguous(memory_format=torch.channels_last), fast=True) - ref3).abs().max().item() < 1e-4
    with torch.enable_grad():  # under autograd the module path is used
        assert torch.equal(enc(x, fast=True).detach(), enc(x).detach())


def test_dot_product_identity_pose_hand_value():
    """Sources identical to the reference under the identity pose: every plane scores M·|f|²."""
    vol = DotProductVolume(H, W, 16, 0.25, 5.0)
    ref = torch.randn(1, C, H, W)
    src = ref[:, None].repeat(1, 3, 1, 1, 1)
    K = torch.eye(4).repeat(1, 3, 1, 1)
    K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2] = 30.0, 30.0, 16.0, 12.0
    I = torch.eye(4).repeat(1, 3, 1, 1)
    expected = 3 * (ref**2).sum(1)  # [1, H, W]
    for fast in (False, True):
        cost, argmax_depth, mask = vol(ref, src, I, I, K, torch.linalg.inv(K[:, 0]), fast=fast)
        assert mask is None
        assert torch.allclose(cost, expected[:, None].expand_as(cost), atol=1e-4)
        planes = vol.depth_planes()
        assert torch.isin(argmax_depth, planes).all()  # argmax depth is one of the plane depths


def test_depth_planes_log_spaced():
    vol = DotProductVolume(H, W, 64, 0.25, 5.0)
    d = vol.depth_planes()
    assert d[0].item() == pytest.approx(0.25) and d[-1].item() == pytest.approx(5.0, rel=1e-6)
    assert torch.allclose(d, 0.25 * 20 ** (torch.arange(64) / 63.0), rtol=1e-5)


@pytest.mark.parametrize("volume_cls", [DotProductVolume, FeatureVolume])
def test_fast_cost_volume_matches_straightforward(volume_cls):
    torch.manual_seed(1)
    kw = dict(num_sources=M, matching_dim=C) if volume_cls is FeatureVolume else {}
    vol = volume_cls(H, W, 20, 0.25, 5.0, **kw).eval()
    vol.chunk_planes = 6  # a partial last chunk too
    ref = torch.randn(2, C, H, W)
    src = torch.randn(2, M, C, H, W)
    geo = _geometry()
    with torch.no_grad():
        c0, a0, m0 = vol(ref, src, *geo, return_mask=True, fast=False)
        c1, a1, m1 = vol(ref, src, *geo, return_mask=True, fast=True)
    assert c0.shape == c1.shape == (2, 20, H, W)
    assert (c0 - c1).abs().max().item() <= 1e-4 * max(1.0, c0.abs().max().item())
    assert (a0 == a1).float().mean().item() >= 0.999
    if volume_cls is FeatureVolume:
        assert torch.equal(m0, m1) and 0.0 < m0.float().mean().item() < 1.0
    else:
        assert m0 is None and m1 is None


@pytest.mark.parametrize("channels", [16, 32, 8])
def test_fused_dot_kernel_matches_grid_sample_paths(channels):
    """The fused C dot-product kernel (fast CPU path) equals the per-plane grid_sample path and the chunked
    torch path, including sources behind the camera (masked) and samples outside the source image."""
    import os
    import shutil

    from simplerecon.model import cost_volume as cvm

    if channels % 16 == 0 and (
        shutil.which("cc") is None
        and shutil.which("gcc") is None
        or os.environ.get("SIMPLERECON_NO_CKERNEL", "") in ("1", "true", "yes")
    ):
        pytest.skip("no C compiler / kernel disabled: the fast path uses the torch implementation")
    torch.manual_seed(3)
    vol = DotProductVolume(H, W, 12, 0.25, 5.0)
    ref = torch.randn(2, channels, H, W)
    src = torch.randn(2, M, channels, H, W)
    src_T_ref, ref_T_src, K, invK = _geometry()
    src_T_ref = src_T_ref.clone()
    src_T_ref[0, 1] = torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0]))  # looks backwards: masked everywhere
    src_T_ref[1, 2, 0, 3] = 0.4  # large baseline: many samples leave the source image
    geo = (src_T_ref, ref_T_src, K, invK)
    with torch.inference_mode():
        c0, a0, _ = vol(ref, src, *geo, fast=False)
        vol.use_kernel = False
        c1, _, _ = vol(ref, src, *geo, fast=True)
        vol.use_kernel = True
        c2, a2, _ = vol(ref, src, *geo, fast=True)
    fn = cvm._load_dot_kernel(channels) if channels % 16 == 0 else None
    assert (fn is not None) == (channels % 16 == 0)  # built here (C compiler present); 8 channels: torch path
    scale = max(1.0, c0.abs().max().item())
    assert (c2 - c0).abs().max().item() <= 1e-5 * scale
    assert (c2 - c1).abs().max().item() <= 1e-5 * scale
    assert (a2 == a0).float().mean().item() >= 0.999
    # the masked source contributes nothing: dropping it changes nothing
    keep = [k for k in range(M) if k != 1]
    with torch.inference_mode():
        c3, _, _ = vol(
            ref[:1], src[:1, keep], src_T_ref[:1, keep], ref_T_src[:1, keep], K[:1, keep], invK[:1], fast=True
        )
    assert (c3 - c2[:1]).abs().max().item() <= 1e-5 * scale


def test_feature_volume_width_and_mask_semantics():
    assert mlp_input_width(7, 16) == 202
    assert mlp_input_width(2, 8) == 3 * 8 + 3 + 9 + 6 + 6
    vol = FeatureVolume(H, W, 4, 0.25, 5.0, num_sources=1, matching_dim=C).eval()
    K = torch.eye(4)[None, None].clone()
    K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2] = 30.0, 30.0, 16.0, 12.0
    behind = torch.eye(4)[None, None].clone()
    behind[..., 2, 3] = 10.0  # src_T_ref: z_src = z_ref + 10 (source 10 m behind): all in front, near the centre
    with torch.no_grad():
        _, _, m_ok = vol(
            torch.randn(1, C, H, W),
            torch.randn(1, 1, C, H, W),
            behind,
            torch.linalg.inv(behind),
            K,
            torch.linalg.inv(K[:, 0]),
            return_mask=True,
        )
    assert m_ok.all()
    flipped = torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0]))[None, None]  # source looks backwards: z_src < 0
    with torch.no_grad():
        _, _, m_bad = vol(
            torch.randn(1, C, H, W),
            torch.randn(1, 1, C, H, W),
            flipped,
            flipped,
            K,
            torch.linalg.inv(K[:, 0]),
            return_mask=True,
        )
    assert not m_bad.any()


def test_decoder_skipping_discarded_heads_is_exact():
    model = build_model("lite", image_width=128, image_height=96)
    enc_ch = model.encoder.num_ch_enc
    feats = [torch.randn(1, enc_ch[0], 48, 64)] + [
        torch.randn(1, c, 24 >> i, 32 >> i) for i, c in enumerate(model.config.cv_channels)
    ]
    with torch.no_grad():
        a = model.depth_decoder(feats, all_heads=True)
        b = model.depth_decoder(feats, all_heads=False)
    assert list(a) == ["log_depth_s3", "log_depth_s2", "log_depth_s1", "log_depth_s0"]
    for k in a:
        assert torch.equal(a[k], b[k])
    assert a["log_depth_s0"].shape == (1, 1, 48, 64) and a["log_depth_s3"].shape == (1, 1, 6, 8)


def test_fused_decoder_and_cv_encoder_match_module_path():
    """oneDNN convolutions with fused LeakyReLU / residual add (fast CPU path) give the module values."""
    from simplerecon.model import decoder as dec

    assert dec._HAS_FUSED_CONV  # the fused op is available in this torch build (CPU oneDNN)
    model = build_model("lite", image_width=128, image_height=96).optimize_for_inference()
    enc_ch = model.encoder.num_ch_enc
    cl = torch.channels_last
    img = [torch.randn(1, c, 24 >> i, 32 >> i).contiguous(memory_format=cl) for i, c in enumerate(enc_ch[1:])]
    cost = torch.randn(1, model.config.num_planes, 24, 32).contiguous(memory_format=cl)
    x0 = torch.randn(1, enc_ch[0], 48, 64).contiguous(memory_format=cl)
    with torch.inference_mode():
        cv_a = model.cost_volume_net(cost, img)
        cv_b = model.cost_volume_net(cost, img, fused=True)
        a = model.depth_decoder([x0, *cv_a])
        b = model.depth_decoder([x0, *cv_b], fused=True)
    for u, v in zip(cv_a, cv_b):
        assert (u - v).abs().max().item() < 1e-5
    for k in a:
        assert (a[k] - b[k]).abs().max().item() < 1e-5
    assert b["log_depth_s0"].shape == (1, 1, 48, 64)
    block = model.depth_decoder.convs["right_conv_00"]
    y = torch.randn(1, enc_ch[0], 8, 8)  # not channels-last: the fused flag falls back to the module path
    with torch.inference_mode():
        assert torch.equal(block(y, fused=True), block(y))


def _views(B=1, V=8, Hi=96, Wi=128, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = torch.randn(B, V, 3, Hi, Wi, generator=g)
    K = torch.eye(4).repeat(B, V, 1, 1)
    K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2] = 115.0, 115.0, 64.0, 48.0
    src_T_ref, ref_T_src, _, _ = _geometry(B, V - 1, seed)
    T = torch.eye(4).repeat(B, V, 1, 1)
    T[:, 1:] = ref_T_src  # reference at the world origin
    return images, K, T


@pytest.mark.parametrize("preset", ["dot_product", "lite"])
def test_presets_build_and_run(preset):
    torch.manual_seed(0)
    model = build_model(preset, image_width=128, image_height=96)
    images, K, T = _views()
    with torch.inference_mode():
        slow = model(images, K, T, fast=False)
        fast = model(images, K, T, fast=True)
    assert fast["log_depth_s0"].shape == (1, 1, 48, 64) and fast["argmax_depth"].shape == (1, 24, 32)
    if preset == "dot_product":
        assert fast["mask"] is None
    else:
        assert fast["mask"].dtype == torch.bool
    for i in range(4):
        assert (slow[f"log_depth_s{i}"] - fast[f"log_depth_s{i}"]).abs().max().item() <= 1e-4
        assert torch.isfinite(fast[f"depth_s{i}"]).all()


def test_forward_input_errors():
    model = build_model("lite", image_width=128, image_height=96)
    images, K, T = _views()
    with pytest.raises(ValueError, match="model runs at 128x96"):
        model(images[..., :64], K, T)
    with pytest.raises(ValueError, match="takes 8 views"):
        model(images[:, :5], K[:, :5], T[:, :5])
    with pytest.raises(ValueError, match="world_T_cam must be"):
        model(images, K, T[:, :, :3])


def test_feature_volume_trains_with_autograd():
    """With autograd on, the volume falls back to the differentiable path; gradients reach the MLP and features."""
    torch.manual_seed(2)
    vol = FeatureVolume(H, W, 4, 0.25, 5.0, num_sources=M, matching_dim=C)
    ref = torch.randn(1, C, H, W, requires_grad=True)
    src = torch.randn(1, M, C, H, W, requires_grad=True)
    geo = _geometry(B=1)
    cost, _, _ = vol(ref, src, *geo, fast=True)
    cost.square().mean().backward()
    assert vol.mlp.net[0].weight.grad.abs().sum().item() > 0
    assert src.grad.abs().sum().item() > 0 and ref.grad.abs().sum().item() > 0
    with torch.no_grad():
        fast, _, _ = vol(ref, src, *geo, fast=True)
    assert (fast - cost.detach()).abs().max().item() <= 1e-4 * max(1.0, fast.abs().max().item())


def test_fused_dot_kernel_rejects_mismatched_inputs():
    from simplerecon.model.cost_volume import fused_dot_volume

    M, C, H, W = 2, 16, 4, 5
    feats = torch.zeros(M, C, H, W)
    ref = torch.zeros(C, H * W)
    A = torch.zeros(M, 3, H * W, dtype=torch.float64)
    t = torch.zeros(M, 3, dtype=torch.float64)
    planes = torch.linspace(0.5, 2.0, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="shapes"):
        fused_dot_volume(ref[:, :-1], feats, A, t, planes, 1e-7)  # N != H*W
    with pytest.raises(ValueError, match="shapes"):
        fused_dot_volume(ref, feats, A[:1], t, planes, 1e-7)  # one source short
    with pytest.raises(ValueError, match="shapes"):
        fused_dot_volume(ref, feats, A, t[:, :2], planes, 1e-7)
