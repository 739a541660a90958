"""Losses against values worked out by hand on tiny inputs."""

import math

import torch

from simplerecon.core.geometry import make_K
from simplerecon.training.losses import (
    LossWeights,
    blur_pool,
    compute_losses,
    gradient_loss,
    log_l1_loss,
    multiscale_log_l1_loss,
    mv_depth_loss,
    normals_loss,
)

NAN = float("nan")


def test_log_l1_ignores_invalid():
    gt = torch.tensor([[[[1.0, math.e, NAN, 0.0]]]])
    pred = torch.zeros(1, 1, 1, 4)  # log depth 0 = 1 m
    # valid pixels: 1 m (err 0) and e m (err 1) -> mean 0.5
    assert abs(log_l1_loss(pred, gt).item() - 0.5) < 1e-6


def test_multiscale_log_l1_nearest_upsampling_and_weights():
    gt = torch.full((1, 1, 8, 8), math.e)
    gt[0, 0, 0, 0] = NAN  # 63 valid pixels, all log depth 1
    s0 = torch.zeros(1, 1, 8, 8)  # error 1 everywhere -> 1
    s1 = torch.full((1, 1, 4, 4), 0.5)  # error 0.5 -> 0.5 / 2
    s2 = torch.tensor([[[[1.0, 1.0], [1.0, 3.0]]]])  # bottom-right quadrant (16 px) error 2 -> (32/63) / 4
    s3 = torch.ones(1, 1, 1, 1)  # error 0
    got = multiscale_log_l1_loss([s0, s1, s2, s3], gt).item()
    want = 1.0 + 0.25 + (32.0 / 63.0) / 4.0
    assert abs(got - want) < 1e-6, (got, want)


def test_blur_pool_zero_padding_values():
    out = blur_pool(torch.ones(1, 1, 4, 4))
    want = torch.tensor([[9 / 16, 12 / 16], [12 / 16, 1.0]])
    assert out.shape == (1, 1, 2, 2)
    assert torch.allclose(out[0, 0], want, atol=1e-7)
    assert blur_pool(torch.ones(1, 1, 192, 256)).shape[-2:] == (96, 128)


def test_gradient_loss_level0_ramp_and_nan_mask():
    a = 2.0
    gt = (torch.arange(4.0) * a + 1.0).view(1, 1, 1, 4).expand(1, 1, 4, 4).clone()
    pred = torch.zeros_like(gt)
    # Sobel/8 with replicate border: d/du = [a/2, a, a, a/2] per row, d/dv = 0 -> mean over both = 0.375 a
    assert abs(gradient_loss(pred, gt, num_scales=1).item() - 0.375 * a) < 1e-6
    gt[0, 0, 1, 1] = NAN  # poisons the 3x3 block rows 0-2, cols 0-2: 7 pixels x 2 components left
    want = (3 * a / 2 + (a / 2 + a + a + a / 2)) / 14
    assert abs(gradient_loss(pred, gt, num_scales=1).item() - want) < 1e-6


def test_gradient_loss_second_level_of_constant_depth():
    c = 2.0
    gt = torch.full((1, 1, 4, 4), c)
    pred = torch.zeros_like(gt)
    # level 0: no gradient. level 1: blur_pool(c) = c [[9,12],[12,16]]/16; Sobel/8 (replicate) gives
    # du = c [[13,13],[15,15]]/128 and dv = its transpose -> mean 14 c / 128.
    assert abs(gradient_loss(pred, gt, num_scales=2).item() - 14 * c / 128) < 1e-6
    assert gradient_loss(gt.clone(), gt, num_scales=4).item() == 0.0


def test_normals_loss_hand_values():
    gt = torch.tensor([[0.0, 0.0, NAN], [0.0, 1.0, 0.0], [1.0, 0.0, 1.0]]).view(1, 3, 1, 3)
    pred = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]).view(1, 3, 1, 3)
    # pixel 0: same normal -> 0; pixel 1: orthogonal -> 0.5; pixel 2: NaN GT -> ignored
    assert abs(normals_loss(pred, gt).item() - 0.25) < 1e-6
    ang = 0.3
    gt2 = torch.tensor([0.0, math.sin(ang), math.cos(ang)]).view(1, 3, 1, 1)
    assert (
        abs(normals_loss(torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1), gt2).item() - 0.5 * (1 - math.cos(ang))) < 1e-6
    )


def _mv_setup():
    H, W = 4, 6
    K = torch.tensor(make_K(4.0, 4.0, W / 2, H / 2), dtype=torch.float32)[None]
    invK = torch.linalg.inv(K)
    ref_pose = torch.eye(4)[None]
    src1 = torch.eye(4)
    src2 = torch.eye(4)
    src2[0, 3] = 0.5  # 0.5 m to the right: f * b / z = 4 * 0.5 / 2 = 1 pixel shift
    src_poses = torch.stack([src1, src2])[None]
    src_K = K[:, None].expand(1, 2, 4, 4)
    gt = torch.full((1, 1, H, W), 2.0)
    src_gt = torch.full((1, 2, 1, H, W), 2.0)
    return H, W, invK, ref_pose, src_poses, src_K, gt, src_gt


def test_mv_loss_occlusion_test_and_hand_value():
    H, W, invK, ref_pose, src_poses, src_K, gt, src_gt = _mv_setup()
    # source 1 (same pose): columns 0-1 hold an occluder at 1 m (2 > 1.05 * 1 -> excluded),
    # columns 2-3 hold 3 m (2 < 1.05 * 3 -> kept), columns 4-5 agree (2 m).
    src_gt[0, 0, 0, :, 0:2] = 1.0
    src_gt[0, 0, 0, :, 2:4] = 3.0
    pred = torch.full((1, 1, H, W), 2.0)
    # source 1: 8 kept pixels with |log 3 - log 2|, 8 with 0 -> mean 0.5 log 1.5; source 2 agrees: 0
    got = mv_depth_loss(pred, gt, src_gt, invK, ref_pose, src_K, src_poses).item()
    want = (0.5 * math.log(1.5) + 0.0) / 2
    assert abs(got - want) < 1e-5, (got, want)

    # a prediction 10% (in log) too far: source 2 sees it at the same z (pure x translation)
    H, W, invK, ref_pose, src_poses, src_K, gt, src_gt = _mv_setup()
    src_gt[0, 1, 0, :, 0] = NAN  # invalid source depth -> pixels sampling it are excluded
    pred = torch.full((1, 1, H, W), 2.0 * math.exp(0.1), requires_grad=True)
    loss = mv_depth_loss(pred, gt, src_gt, invK, ref_pose, src_K, src_poses)
    assert abs(loss.item() - 0.1) < 1e-5
    loss.backward()
    assert torch.isfinite(pred.grad).all()


def test_mv_loss_source_out_of_view_counts_nothing():
    H, W, invK, ref_pose, src_poses, src_K, gt, src_gt = _mv_setup()
    src_poses = src_poses.clone()
    src_poses[0, :, 2, 3] = 5.0  # both sources 5 m in front: the GT plane is behind them
    pred = torch.full((1, 1, H, W), 3.0)
    assert mv_depth_loss(pred, gt, src_gt, invK, ref_pose, src_K, src_poses).item() == 0.0


def test_compute_losses_total_weights_and_finite_grads():
    torch.manual_seed(0)
    H, W = 8, 12
    K = torch.tensor(make_K(8.0, 8.0, W / 2, H / 2), dtype=torch.float32)[None]
    invK = torch.linalg.inv(K)
    gt = 1.0 + torch.rand(1, 1, H, W)
    gt[0, 0, 2, 3] = NAN
    gt[0, 0, 5, 7] = 0.0
    logs = [torch.randn(1, 1, H >> i, W >> i, requires_grad=True) for i in range(4)]
    out = {f"log_depth_s{i}": l for i, l in enumerate(logs)}
    out["depth_s0"] = torch.exp(logs[0])
    src_gt = gt[:, None].expand(1, 2, 1, H, W).clone()
    poses = torch.eye(4)[None]
    src_poses = torch.eye(4).expand(1, 2, 4, 4).clone()
    src_poses[0, 1, 0, 3] = 0.1
    src_K = K[:, None].expand(1, 2, 4, 4)
    d = compute_losses(out, gt, invK, poses, src_gt, src_K, src_poses)
    want = d["ms_loss"] + d["grad_loss"] + d["normals_loss"] + 0.2 * d["mv_loss"]
    assert abs(d["loss"].item() - want.item()) < 1e-5
    assert all(d[k].item() > 0 for k in ("ms_loss", "grad_loss", "normals_loss", "mv_loss"))
    d["loss"].backward()
    assert all(torch.isfinite(l.grad).all() for l in logs)
    d2 = compute_losses(out, gt, invK, poses, src_gt, src_K, src_poses, weights=LossWeights(mv=0.0, normals=0.0))
    assert abs(d2["loss"].item() - (d["ms_loss"] + d["grad_loss"]).item()) < 1e-5
    # perfect prediction: every term vanishes
    perfect = torch.where(torch.isfinite(gt) & (gt > 0), gt, torch.ones_like(gt))
    lp = torch.log(perfect)
    out_p = {f"log_depth_s{i}": lp for i in range(1)}
    out_p["depth_s0"] = perfect
    # (random depth is no consistent surface, so use sources at the reference pose here)
    d3 = compute_losses(out_p, gt, invK, poses, src_gt, src_K, torch.eye(4).expand(1, 2, 4, 4))
    assert d3["ms_loss"].item() < 1e-6 and d3["mv_loss"].item() < 1e-5 and d3["normals_loss"].item() < 1e-5


def test_losses_run_in_fp32_under_autocast():
    H, W = 8, 12
    K = torch.tensor(make_K(8.0, 8.0, W / 2, H / 2), dtype=torch.float32)[None]
    gt = torch.full((1, 1, H, W), 2.0)
    out = {f"log_depth_s{i}": torch.full((1, 1, H >> i, W >> i), math.log(2.2)) for i in range(4)}
    out["depth_s0"] = torch.exp(out["log_depth_s0"])
    args = (
        out,
        gt,
        torch.linalg.inv(K),
        torch.eye(4)[None],
        gt[:, None].expand(1, 2, 1, H, W),
        K[:, None].expand(1, 2, 4, 4),
        torch.eye(4).expand(1, 2, 4, 4),
    )
    plain = compute_losses(*args)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        mixed = compute_losses(*args)
    for k in ("loss", "ms_loss", "mv_loss"):
        assert mixed[k].dtype == torch.float32 and abs(mixed[k].item() - plain[k].item()) < 1e-6, k
    assert abs(plain["mv_loss"].item() - math.log(1.1)) < 1e-5
