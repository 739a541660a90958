"""The SimpleRecon training losses (paper Eq. 2-6), computed as the official code does.

Ground-truth depth ``depth_gt_b1hw`` is z-depth in metres at the depth-output resolution s0
(H/2 x W/2 of the network input), NaN (or <= 0) where invalid. Predictions are the model's
``log_depth_s0..s3`` (natural log of metres) at s0..s3 (s_i = s0 / 2^i) and ``depth_s0``.

Poses are ``world_T_cam`` (camera -> world, ``X_w = world_T_cam @ X_c``), OpenCV axes;
intrinsics are 4x4 in pixels for the s0 grid, pixel centres at +0.5.

* :func:`multiscale_log_l1_loss` - sum_i mean_valid |log d - log d̂_i| / 2^i, d̂_i nearest-upsampled to s0.
* :func:`gradient_loss` - sum over a 4-level blur-pool pyramid of mean |∇d̂ - ∇d| (Sobel / 8).
* :func:`normals_loss` - mean 0.5 (1 - n̂·n) over pixels where both normals are finite.
* :func:`mv_depth_loss` - log-L1 of the predicted depth moved into each source view against the
  source GT depth, with the occlusion test z_proj < 1.05 · d_src.
* :func:`compute_losses` - total = ms + 1·grad + 1·normals + 0.2·mv, plus logged-only metrics.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from simplerecon.core.geometry import (
    backproject_depth,
    invert_pose,
    normals_from_depth,
    project_points,
    sobel_gradients,
)

__all__ = [
    "LossWeights",
    "valid_depth_mask",
    "log_l1_loss",
    "multiscale_log_l1_loss",
    "blur_pool",
    "gradient_loss",
    "normals_loss",
    "mv_depth_loss",
    "compute_losses",
]


@dataclass(frozen=True)
class LossWeights:
    """Weights of the total loss (paper Eq. 6; official values 1, 1, 1, 0.2)."""

    ms: float = 1.0
    grad: float = 1.0
    normals: float = 1.0
    mv: float = 0.2
    photometric: float = 1.0
    smoothness: float = 1e-3


def valid_depth_mask(depth_b1hw: torch.Tensor) -> torch.Tensor:
    """Bool mask [B, 1, H, W] of usable depth: finite and > 0."""
    return torch.isfinite(depth_b1hw) & (depth_b1hw > 0)


def _safe_log(depth: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    # log where valid, 0 elsewhere; no NaN/inf enters the graph (so no NaN gradients leak).
    return torch.log(torch.where(valid, depth, torch.ones_like(depth)))


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of x over mask; 0 (with a graph to x) when the mask is empty."""
    n = mask.sum()
    s = torch.where(mask, x, torch.zeros_like(x)).sum()
    return s / n.clamp(min=1)


def log_l1_loss(log_depth_pred_b1hw: torch.Tensor, depth_gt_b1hw: torch.Tensor) -> torch.Tensor:
    """Mean |log d - log d̂| over valid GT pixels (one scale; shapes must match). Scalar."""
    if log_depth_pred_b1hw.shape != depth_gt_b1hw.shape:
        raise ValueError(f"prediction {tuple(log_depth_pred_b1hw.shape)} and GT {tuple(depth_gt_b1hw.shape)} differ")
    valid = valid_depth_mask(depth_gt_b1hw)
    err = (_safe_log(depth_gt_b1hw, valid) - log_depth_pred_b1hw.float()).abs()
    return _masked_mean(err, valid)


def multiscale_log_l1_loss(log_depth_preds: Sequence[torch.Tensor], depth_gt_b1hw: torch.Tensor) -> torch.Tensor:
    """Paper Eq. 2: sum_i (1 / 2^i) · log_l1(nearest_upsample(log d̂_i → GT size), d).

    ``log_depth_preds`` = [s0, s1, s2, s3] log-depth maps [B, 1, H/2^i, W/2^i]; GT [B, 1, H, W] (m).
    """
    H, W = depth_gt_b1hw.shape[-2:]
    total = depth_gt_b1hw.new_zeros(())
    for i, pred in enumerate(log_depth_preds):
        if pred.shape[-2:] != (H, W):
            pred = F.interpolate(pred.float(), size=(H, W), mode="nearest")
        total = total + log_l1_loss(pred, depth_gt_b1hw) / (2**i)
    return total


def blur_pool(x_bchw: torch.Tensor) -> torch.Tensor:
    """Binomial blur-pool (kornia ``blur_pool2d(x, 3)``): [1,2,1]²/16, zero padding 1, stride 2.

    [B, C, H, W] -> [B, C, ceil(H/2), ceil(W/2)]. NaN propagates into every output it touches.
    """
    B, C, H, W = x_bchw.shape
    k1 = torch.tensor([1.0, 2.0, 1.0], device=x_bchw.device, dtype=x_bchw.dtype)
    k = (k1[:, None] * k1[None, :]) / 16.0
    y = F.conv2d(x_bchw.reshape(B * C, 1, H, W), k.view(1, 1, 3, 3), stride=2, padding=1)
    return y.reshape(B, C, y.shape[-2], y.shape[-1])


def gradient_loss(depth_pred_b1hw: torch.Tensor, depth_gt_b1hw: torch.Tensor, num_scales: int = 4) -> torch.Tensor:
    """Paper Eq. 3 (official ``MSGradientLoss``) on linear depth (m).

    Pyramid level 0 is the input, each next level is :func:`blur_pool` of the previous. At each
    level the normalised Sobel gradients (d/du, d/dv) of prediction and GT are compared;
    elements where the GT gradient is not finite are ignored (invalid GT is NaN, so it poisons
    its neighbourhood). Loss = sum over levels of mean |∇d̂ - ∇d|. Scalar.
    """
    gt = torch.where(valid_depth_mask(depth_gt_b1hw), depth_gt_b1hw, torch.full_like(depth_gt_b1hw, float("nan")))
    pred = depth_pred_b1hw.float()
    total = pred.new_zeros(())
    for level in range(num_scales):
        if level > 0:
            gt = blur_pool(gt)
            pred = blur_pool(pred)
        gu, gv = sobel_gradients(gt)
        pu, pv = sobel_gradients(pred)
        g = torch.stack([gu, gv])
        p = torch.stack([pu, pv])
        m = torch.isfinite(g)
        total = total + _masked_mean((p - torch.where(m, g, torch.zeros_like(g))).abs(), m)
    return total


def normals_loss(normals_pred_b3hw: torch.Tensor, normals_gt_b3hw: torch.Tensor) -> torch.Tensor:
    """Paper Eq. 4: mean over pixels with both normals finite of 0.5 · (1 - n̂·n). Scalar.

    Normals are unit vectors [B, 3, H, W] (e.g. :func:`simplerecon.core.geometry.normals_from_depth`).
    """
    m = torch.isfinite(normals_gt_b3hw).all(1, keepdim=True) & torch.isfinite(normals_pred_b3hw).all(1, keepdim=True)
    zero = torch.zeros_like(normals_gt_b3hw)
    dot = (torch.where(m, normals_pred_b3hw.float(), zero) * torch.where(m, normals_gt_b3hw.float(), zero)).sum(
        1, keepdim=True
    )
    return _masked_mean(0.5 * (1.0 - dot), m)


def mv_depth_loss(
    depth_pred_b1hw: torch.Tensor,
    depth_gt_b1hw: torch.Tensor,
    src_depth_gt_bk1hw: torch.Tensor,
    invK_b44: torch.Tensor,
    world_T_cam_b44: torch.Tensor,
    src_K_bk44: torch.Tensor,
    src_world_T_cam_bk44: torch.Tensor,
    occlusion_factor: float = 1.05,
) -> torch.Tensor:
    """Paper Eq. 5 (official ``MVDepthLoss``): multi-view log-L1 depth consistency. Scalar.

    For each source k the *GT* reference depth is backprojected (``invK_b44``, s0 grid) to the
    world (``world_T_cam_b44``, camera -> world) and projected into source k
    (``src_K_bk44`` [B, K, 4, 4] s0 intrinsics, ``src_world_T_cam_bk44`` camera -> world);
    the source GT depth [B, K, 1, H, W] (m, NaN invalid) is sampled there with nearest
    neighbour, zeros outside. A pixel is valid if projected depth > 0, sampled depth > 0 and
    projected depth < ``occlusion_factor`` · sampled depth (not occluded). The *predicted*
    reference depth is moved into source k the same way and its z compared in log space:
    error_k = mean_valid |log d_src - log z_pred|; the loss is the mean of error_k over sources
    that have any valid pixel (0 if none has).
    """
    B, K = src_depth_gt_bk1hw.shape[:2]
    H, W = depth_gt_b1hw.shape[-2:]
    gt_valid = valid_depth_mask(depth_gt_b1hw)
    gt = torch.where(gt_valid, depth_gt_b1hw, torch.zeros_like(depth_gt_b1hw))
    src_gt = torch.where(valid_depth_mask(src_depth_gt_bk1hw), src_depth_gt_bk1hw, torch.zeros_like(src_depth_gt_bk1hw))
    pts_gt_w = world_T_cam_b44.float() @ backproject_depth(gt.float(), invK_b44.float())  # [B, 4, N]
    pts_pred_w = world_T_cam_b44.float() @ backproject_depth(depth_pred_b1hw.float(), invK_b44.float())
    errors = []
    for k in range(K):
        cam_T_world = invert_pose(src_world_T_cam_bk44[:, k].float())
        pix, z_gt = project_points(pts_gt_w, src_K_bk44[:, k].float(), cam_T_world)
        grid = torch.stack([2.0 * pix[:, 0] / W - 1.0, 2.0 * pix[:, 1] / H - 1.0], -1)  # [B, N, 2]
        sampled = F.grid_sample(
            src_gt[:, k].float(), grid[:, None], mode="nearest", padding_mode="zeros", align_corners=False
        )[:, :, 0]  # [B, 1, N]
        valid = gt_valid.reshape(B, 1, -1) & (z_gt > 0) & (sampled > 0) & (z_gt < occlusion_factor * sampled)
        _, z_pred = project_points(pts_pred_w, src_K_bk44[:, k].float(), cam_T_world)
        valid = valid & (z_pred > 0)
        err = (_safe_log(sampled, valid) - _safe_log(z_pred, valid)).abs()
        if bool(valid.any()):
            errors.append(_masked_mean(err, valid))
    if not errors:
        return (depth_pred_b1hw.float() * 0).sum()
    return torch.stack(errors).mean()


def _scale_invariant(log_pred: torch.Tensor, depth_gt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    d = torch.where(valid, _safe_log(depth_gt, valid) - log_pred, torch.zeros_like(log_pred))
    n = valid.sum().clamp(min=1)
    m1 = d.sum() / n
    m2 = (d**2).sum() / n
    return torch.sqrt((m2 - 0.85 * m1**2).clamp(min=0))


def compute_losses(
    outputs: Mapping[str, torch.Tensor],
    depth_gt_b1hw: torch.Tensor,
    invK_b44: torch.Tensor,
    world_T_cam_b44: torch.Tensor | None = None,
    src_depth_gt_bk1hw: torch.Tensor | None = None,
    src_K_bk44: torch.Tensor | None = None,
    src_world_T_cam_bk44: torch.Tensor | None = None,
    weights: LossWeights = LossWeights(),
) -> dict[str, torch.Tensor]:
    """All losses for one batch (paper Eq. 6).

    ``outputs`` holds the model's ``log_depth_s0..s3`` and ``depth_s0`` (s0 = GT grid);
    ``invK_b44`` is the inverse s0 intrinsics of the reference. The multi-view term needs the
    pose and source arguments; when they are None it is 0. Returns a dict: ``loss`` (optimised)
    = ms + w·grad + w·normals + w·mv, the four terms, and logged-only ``si_loss``, ``abs_loss``,
    ``inv_abs_loss`` and ``log_l1_loss`` (s0 only).
    """
    # All loss arithmetic in fp32, also under mixed precision (projections in fp16 would be too coarse).
    with torch.autocast(device_type=depth_gt_b1hw.device.type, enabled=False):
        return _compute_losses(
            outputs,
            depth_gt_b1hw,
            invK_b44,
            world_T_cam_b44,
            src_depth_gt_bk1hw,
            src_K_bk44,
            src_world_T_cam_bk44,
            weights,
        )


def _compute_losses(
    outputs, depth_gt_b1hw, invK_b44, world_T_cam_b44, src_depth_gt_bk1hw, src_K_bk44, src_world_T_cam_bk44, weights
) -> dict[str, torch.Tensor]:
    log_preds = [outputs[f"log_depth_s{i}"].float() for i in range(4) if f"log_depth_s{i}" in outputs]
    if not log_preds:
        raise KeyError("model outputs hold no log_depth_s0..s3")
    if depth_gt_b1hw.shape[-2:] != log_preds[0].shape[-2:]:
        raise ValueError(
            f"GT depth {tuple(depth_gt_b1hw.shape[-2:])} must be at the s0 output size {tuple(log_preds[0].shape[-2:])}"
        )
    depth_s0 = outputs["depth_s0"].float() if "depth_s0" in outputs else torch.exp(log_preds[0])
    ms = multiscale_log_l1_loss(log_preds, depth_gt_b1hw)
    grad = gradient_loss(depth_s0, depth_gt_b1hw)
    gt_nan = torch.where(
        valid_depth_mask(depth_gt_b1hw), depth_gt_b1hw.float(), torch.full_like(depth_gt_b1hw.float(), float("nan"))
    )
    n_gt = normals_from_depth(gt_nan, invK_b44.float())
    n_pred = normals_from_depth(depth_s0, invK_b44.float())
    norm = normals_loss(n_pred, n_gt)
    if src_depth_gt_bk1hw is not None and weights.mv != 0:
        if world_T_cam_b44 is None or src_K_bk44 is None or src_world_T_cam_bk44 is None:
            raise ValueError("the multi-view loss needs world_T_cam_b44, src_K_bk44 and src_world_T_cam_bk44")
        mv = mv_depth_loss(
            depth_s0, depth_gt_b1hw, src_depth_gt_bk1hw, invK_b44, world_T_cam_b44, src_K_bk44, src_world_T_cam_bk44
        )
    else:
        mv = depth_s0.new_zeros(())
    loss = weights.ms * ms + weights.grad * grad + weights.normals * norm + weights.mv * mv
    with torch.no_grad():
        valid = valid_depth_mask(depth_gt_b1hw)
        gt0 = torch.where(valid, depth_gt_b1hw, torch.ones_like(depth_gt_b1hw))
        si = _scale_invariant(log_preds[0], depth_gt_b1hw, valid)
        abs_l = _masked_mean((depth_s0 - gt0).abs(), valid)
        inv_valid = valid & (depth_s0 > 0.1)
        inv_abs = _masked_mean((1.0 / depth_s0.clamp(min=0.1) - 1.0 / gt0).abs(), inv_valid)
        l1_s0 = log_l1_loss(log_preds[0], depth_gt_b1hw)
    return {
        "loss": loss,
        "ms_loss": ms,
        "grad_loss": grad,
        "normals_loss": norm,
        "mv_loss": mv,
        "si_loss": si,
        "abs_loss": abs_l,
        "inv_abs_loss": inv_abs,
        "log_l1_loss": l1_s0,
    }
