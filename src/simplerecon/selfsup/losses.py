"""Self-supervised depth losses: what a posed video says about depth without any depth sensor.

Used by test-time adaptation (``reconstruct --adapt``, :mod:`simplerecon.selfsup.adapt`) and by
self-supervised training (``train --self-supervised``). The terms follow Monodepth2 (Godard et al.,
ICCV 2019) and ManyDepth (Watson et al., CVPR 2021), with poses given instead of learned:

* :func:`photometric_loss` - the reference image against each source warped through the predicted
  depth and the known poses: 0.85 · (1 - SSIM) / 2 + 0.15 · L1, the per-pixel minimum over sources
  (occlusions), auto-masking (pixels that match better *unwarped* - static camera, moving objects,
  textureless walls - are left out) and a per-source affine brightness fit (auto exposure and white
  balance of real cameras change between frames).
* :func:`smoothness_loss` - edge-aware smoothness of mean-normalised inverse depth.
* :func:`consistency_loss` - two keyframes' predicted depth agree where they see the same surface.

Conventions: images float RGB in [0, 1] [B, 3, H, W]; depth z-depth in metres [B, 1, H, W]; intrinsics
4x4 in pixels *at the image's resolution*, pixel centres at +0.5; ``src_T_ref`` = src_cam_T_ref_cam
(moves reference-camera points into the source camera).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
import torch.nn.functional as F

from simplerecon.core.geometry import backproject_depth

__all__ = [
    "SSIM_WEIGHT",
    "ssim_map",
    "photometric_error",
    "warp_to_reference",
    "match_brightness",
    "identity_error",
    "photometric_loss",
    "smoothness_loss",
    "consistency_loss",
    "self_supervised_loss",
    "tuple_terms",
    "depth_from_log",
]

#: Monodepth2's mix of structural and absolute error.
SSIM_WEIGHT = 0.85
#: Loss of a pixel that no source sees (larger than any real photometric error, which is <= 1).
_UNSEEN = 10.0


def ssim_map(x_b3hw: torch.Tensor, y_b3hw: torch.Tensor) -> torch.Tensor:
    """Structural similarity [B, 3, H, W] over 3x3 windows (reflection padded), C1 = 0.01², C2 = 0.03²."""
    C = x_b3hw.shape[1]
    x = F.pad(x_b3hw, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y_b3hw, (1, 1, 1, 1), mode="reflect")
    # the five local means in one depthwise convolution (on a CPU 2-3x faster than avg_pool2d, with backward)
    stats = torch.cat([x, y, x * x, y * y, x * y], 1)
    box = torch.full((5 * C, 1, 3, 3), 1.0 / 9.0, dtype=stats.dtype, device=stats.device)
    stats = F.conv2d(stats, box, groups=5 * C)
    mu_x, mu_y, exx, eyy, exy = stats.split(C, 1)
    sxx, syy, sxy = exx - mu_x**2, eyy - mu_y**2, exy - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    num = (2 * mu_x * mu_y + c1) * (2 * sxy + c2)
    den = (mu_x**2 + mu_y**2 + c1) * (sxx + syy + c2)
    return (num / den).clamp(-1, 1)


def photometric_error(pred_b3hw: torch.Tensor, target_b3hw: torch.Tensor) -> torch.Tensor:
    """Per-pixel photometric error [B, 1, H, W]: 0.85 · (1 - SSIM) / 2 + 0.15 · |pred - target| (channel mean)."""
    l1 = (pred_b3hw - target_b3hw).abs().mean(1, keepdim=True)
    dssim = (1 - ssim_map(pred_b3hw, target_b3hw)).mean(1, keepdim=True) / 2
    return SSIM_WEIGHT * dssim + (1 - SSIM_WEIGHT) * l1


def warp_to_reference(
    src_b3hw: torch.Tensor,
    depth_b1hw: torch.Tensor,
    ref_invK_b44: torch.Tensor,
    src_K_b44: torch.Tensor,
    src_T_ref_b44: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The source image resampled at the reference pixels through the reference depth (metres).

    Returns the warped image [B, 3, H, W] (bilinear, zeros outside) and a bool mask [B, 1, H, W] of the
    pixels whose point lies in front of the source camera and inside its image.
    """
    B, _, H, W = depth_b1hw.shape
    pts = src_T_ref_b44[:, :3, :] @ backproject_depth(depth_b1hw, ref_invK_b44)  # [B, 3, N] source camera
    z = pts[:, 2:3]
    uv = (src_K_b44[:, :3, :3] @ pts)[:, :2] / z.clamp(min=1e-3)
    Hs, Ws = src_b3hw.shape[-2:]
    # pixel-corner origin (centres at +0.5) -> align_corners=False grid in [-1, 1]
    grid = torch.stack([2 * uv[:, 0] / Ws - 1, 2 * uv[:, 1] / Hs - 1], -1).view(B, H, W, 2)
    warped = F.grid_sample(src_b3hw, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    inside = (grid.abs() <= 1).all(-1)[:, None] & (z.view(B, 1, H, W) > 1e-3)
    return warped, inside


def match_brightness(
    warped_b3hw: torch.Tensor, target_b3hw: torch.Tensor, valid_b1hw: torch.Tensor, max_gain: float = 2.0
) -> torch.Tensor:
    """``a · warped + b`` per image and channel, (a, b) the least-squares fit to ``target`` over ``valid``
    pixels (no gradient through the fit; gain clamped to [1/max_gain, max_gain]). Real cameras change
    exposure and white balance between frames; a photometric loss that does not allow for it pulls
    depth towards whatever matches the brightness change."""
    with torch.no_grad():
        m = valid_b1hw.to(warped_b3hw.dtype)
        n = m.sum((2, 3), keepdim=True).clamp(min=1)
        mx = (warped_b3hw * m).sum((2, 3), keepdim=True) / n
        my = (target_b3hw * m).sum((2, 3), keepdim=True) / n
        dx = (warped_b3hw - mx) * m
        cov = (dx * (target_b3hw - my)).sum((2, 3), keepdim=True)
        var = (dx * dx).sum((2, 3), keepdim=True)
        a = (cov / var.clamp(min=1e-6)).clamp(1 / max_gain, max_gain)
        b = my - a * mx
    return a * warped_b3hw + b


def identity_error(ref_b3hw: torch.Tensor, sources_bk3hw: torch.Tensor, source_valid_bk=None) -> torch.Tensor:
    """Per-pixel minimum [B, 1, H, W] over sources of the photometric error of the *unwarped* sources
    (the auto-mask's reference; no gradient, so compute it once for all depth scales)."""
    with torch.no_grad():
        B, K = sources_bk3hw.shape[:2]
        out = None
        for k in range(K):
            e = photometric_error(sources_bk3hw[:, k], ref_b3hw)
            if source_valid_bk is not None:
                e = torch.where(source_valid_bk[:, k].view(B, 1, 1, 1), e, torch.full_like(e, _UNSEEN))
            out = e if out is None else torch.minimum(out, e)
        return out


def photometric_loss(
    ref_b3hw: torch.Tensor,
    sources_bk3hw: torch.Tensor,
    depth_b1hw: torch.Tensor,
    K_b44: torch.Tensor,
    src_K_bk44: torch.Tensor,
    src_T_ref_bk44: torch.Tensor,
    *,
    automask: bool | torch.Tensor = True,
    brightness: bool = True,
    source_valid_bk: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Minimum-reprojection photometric loss of a reference and K sources (scalar) and its parts.

    ``depth_b1hw`` (metres) at the image resolution; ``K_b44`` / ``src_K_bk44`` at that resolution;
    ``source_valid_bk`` (bool) marks padded source slots to ignore. ``automask``: True, False, or the
    :func:`identity_error` map when the caller computed it already. Returns the loss and a dict with
    ``error_b1hw`` (the per-pixel minimum), ``mask_b1hw`` (pixels counted) and ``masked_fraction``.
    """
    B, K = sources_bk3hw.shape[:2]
    invK = torch.linalg.inv(K_b44.float())
    err = None
    for k in range(K):
        warped, inside = warp_to_reference(
            sources_bk3hw[:, k], depth_b1hw, invK, src_K_bk44[:, k], src_T_ref_bk44[:, k]
        )
        if brightness:
            warped = match_brightness(warped, ref_b3hw, inside)
        if source_valid_bk is not None:
            inside = inside & source_valid_bk[:, k].view(B, 1, 1, 1)
        e = torch.where(inside, photometric_error(warped, ref_b3hw), torch.full_like(depth_b1hw, _UNSEEN))
        err = e if err is None else torch.minimum(err, e)
    mask = err < _UNSEEN
    if isinstance(automask, torch.Tensor) or automask:
        ident = (
            automask if isinstance(automask, torch.Tensor) else identity_error(ref_b3hw, sources_bk3hw, source_valid_bk)
        )
        # tiny noise breaks ties of identical images (Monodepth2)
        mask = mask & (err < ident + 1e-5 * torch.randn_like(err))
    loss = torch.where(mask, err, torch.zeros_like(err)).sum() / mask.sum().clamp(min=1)
    parts = {"error_b1hw": err.detach(), "mask_b1hw": mask, "masked_fraction": 1 - mask.float().mean()}
    return loss, parts


def smoothness_loss(depth_b1hw: torch.Tensor, image_b3hw: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness (Monodepth2) of inverse depth divided by its mean (scale free). Scalar.

    ``image_b3hw`` is resized to the depth's resolution when they differ."""
    if image_b3hw.shape[-2:] != depth_b1hw.shape[-2:]:
        image_b3hw = F.interpolate(image_b3hw, size=depth_b1hw.shape[-2:], mode="area")
    disp = 1.0 / depth_b1hw.clamp(min=1e-3)
    disp = disp / disp.mean((2, 3), keepdim=True).clamp(min=1e-6)
    dx = (disp[..., :, 1:] - disp[..., :, :-1]).abs()
    dy = (disp[..., 1:, :] - disp[..., :-1, :]).abs()
    ix = (image_b3hw[..., :, 1:] - image_b3hw[..., :, :-1]).abs().mean(1, keepdim=True)
    iy = (image_b3hw[..., 1:, :] - image_b3hw[..., :-1, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def consistency_loss(
    depth_a_b1hw: torch.Tensor,
    depth_b_b1hw: torch.Tensor,
    K_a_b44: torch.Tensor,
    K_b_b44: torch.Tensor,
    b_T_a_b44: torch.Tensor,
    max_log_diff: float = 0.2,
) -> torch.Tensor:
    """Multi-view depth consistency (scalar): keyframe A's depth moved into keyframe B against B's depth
    sampled there, |log z_a→b - log d_b|, over pixels that land inside B and differ by less than
    ``max_log_diff`` (larger differences are occlusions or the other view's error, not a signal).
    Both depths carry gradients; ``b_T_a`` = cam_b_T_cam_a; intrinsics at each depth's resolution."""
    B, _, H, W = depth_a_b1hw.shape
    pts = b_T_a_b44[:, :3, :] @ backproject_depth(depth_a_b1hw, torch.linalg.inv(K_a_b44.float()))
    z = pts[:, 2:3]
    uv = (K_b_b44[:, :3, :3] @ pts)[:, :2] / z.clamp(min=1e-3)
    Hb, Wb = depth_b_b1hw.shape[-2:]
    grid = torch.stack([2 * uv[:, 0] / Wb - 1, 2 * uv[:, 1] / Hb - 1], -1).view(B, H, W, 2)
    d_b = F.grid_sample(depth_b_b1hw, grid, mode="bilinear", padding_mode="border", align_corners=False)
    z = z.view(B, 1, H, W)
    inside = (grid.abs() <= 1).all(-1)[:, None] & (z > 1e-3) & (d_b > 1e-3)
    diff = (torch.log(z.clamp(min=1e-3)) - torch.log(d_b.clamp(min=1e-3))).abs()
    ok = inside & (diff.detach() < max_log_diff)
    return torch.where(ok, diff, torch.zeros_like(diff)).sum() / ok.sum().clamp(min=1)


def depth_from_log(log_depth: torch.Tensor, min_depth: float = 1e-2, max_depth: float = 1e3) -> torch.Tensor:
    """Metres from the network's log depth, clamped first: an early or diverging network's log depth can
    exceed what ``exp`` holds, and a clamp after ``exp`` would give ``0 · inf`` = NaN gradients."""
    return torch.exp(log_depth.float().clamp(math.log(min_depth), math.log(max_depth)))


def tuple_terms(
    images_bv3hw: torch.Tensor,
    K_bv44: torch.Tensor,
    world_T_cam_bv44: torch.Tensor,
    depth_b1hw: torch.Tensor,
    *,
    brightness: bool = True,
) -> dict[str, torch.Tensor]:
    """Photometric and smoothness terms of multi-view tuples (view 0 the reference, views 1.. its sources),
    as training batches hold them: the sources warped into the reference through ``depth_b1hw`` (metres).

    ``images_bv3hw`` float RGB in [0, 1] with ``K_bv44`` at their resolution (pixels) and camera-to-world
    ``world_T_cam_bv44``; the depth may be coarser (images and intrinsics are resized to it). Repeated
    sources (short tuples padded by repetition) are harmless: the loss takes a per-pixel minimum.
    """
    B, V, _, H, W = images_bv3hw.shape
    h, w = depth_b1hw.shape[-2:]
    with torch.autocast(device_type=depth_b1hw.device.type, enabled=False):
        imgs = images_bv3hw.float().flatten(0, 1)
        if (h, w) != (H, W):
            imgs = F.interpolate(imgs, size=(h, w), mode="bilinear", antialias=True, align_corners=False)
        imgs = imgs.view(B, V, 3, h, w)
        K = K_bv44.float().clone()
        K[:, :, 0] *= w / W  # pixel centres at +0.5: intrinsics scale exactly with the image
        K[:, :, 1] *= h / H
        poses = world_T_cam_bv44.float()
        src_T_ref = torch.linalg.inv(poses[:, 1:]) @ poses[:, :1]
        depth = depth_b1hw.float()
        photo, _ = photometric_loss(imgs[:, 0], imgs[:, 1:], depth, K[:, 0], K[:, 1:], src_T_ref, brightness=brightness)
        return {"photometric": photo, "smoothness": smoothness_loss(depth, imgs[:, 0])}


def self_supervised_loss(terms: Mapping[str, torch.Tensor], weights: Mapping[str, float]) -> torch.Tensor:
    """Weighted sum of the named loss terms (terms without a weight count 0)."""
    total = None
    for name, value in terms.items():
        w = float(weights.get(name, 0.0))
        if w:
            total = value * w if total is None else total + value * w
    if total is None:
        raise ValueError(f"no loss term has a weight: terms {sorted(terms)}, weights {dict(weights)}")
    return total
