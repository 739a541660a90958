"""The SimpleRecon depth network: low-level forward contract and the ``predict`` user API.

Low-level forward (see docs/DESIGN.md)::

    out = model(images_bv3hw, K_bv44, world_T_cam_bv44)

* ``images_bv3hw`` float [B, V, 3, H, W], ImageNet-normalised RGB at the model's image size;
  view 0 is the reference, views 1..V-1 the sources in the order the model expects
  (ascending DVMVS pose distance to the reference, see :func:`order_sources`).
* ``K_bv44`` float [B, V, 4, 4] (or [B, V, 3, 3]) intrinsics at the image resolution, pixel
  centres at (u + 0.5, v + 0.5).
* ``world_T_cam_bv44`` float [B, V, 4, 4] camera-to-world poses (X_w = world_T_cam @ X_c).

Returns ``log_depth_s0..s3`` ([B, 1, H/2, W/2] ... [B, 1, H/16, W/16], natural log of metres),
``depth_s0..s3`` (exp of those), ``argmax_depth`` [B, H/4, W/4] (depth of the best plane, metres)
and ``mask`` [B, H/4, W/4] bool (``None`` for the dot-product volume or ``return_mask=False``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from simplerecon.core import geometry
from simplerecon.core.cache import LRUCache
from simplerecon.core.errors import UserError
from simplerecon.core.runtime import tune_cpu_allocator  # (re-exported: it lived here before)
from simplerecon.model.cost_volume import (
    BackprojectBuffer,
    DotProductVolume,
    FeatureVolume,
    ProjectBuffer,
    matching_contrast,
)
from simplerecon.model.decoder import CVEncoder, DepthDecoderPP
from simplerecon.model.encoders import MatchingEncoder, build_image_encoder
from simplerecon.model.precision import PrecisionChoice, choose_precision, run_part
from simplerecon.model.presets import ModelConfig

__all__ = [
    "DepthModel",
    "DepthPrediction",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "normalize_images",
    "prepare_image",
    "order_sources",
    "MatchingFeatureCache",
    "tune_cpu_allocator",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

ImageLike = np.ndarray | torch.Tensor


class _LossBuffers(nn.Module):
    """Holder of the official loss-module buffers (``backproject.pix_coords_13N``, ``project.eps``)."""

    def __init__(self, height: int, width: int, with_project: bool):
        super().__init__()
        self.backproject = BackprojectBuffer(height, width)
        if with_project:
            self.project = ProjectBuffer()


def normalize_images(images_bchw_01: torch.Tensor) -> torch.Tensor:
    """ImageNet normalisation of float RGB in [0, 1] with channels at dim -3 (float32 math)."""
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32, device=images_bchw_01.device).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float32, device=images_bchw_01.device).view(3, 1, 1)
    return (images_bchw_01.float() - mean) / std


def denormalize_images(images_bchw: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`normalize_images`: ImageNet-normalised images back to RGB in [0, 1] (float32)."""
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32, device=images_bchw.device).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float32, device=images_bchw.device).view(3, 1, 1)
    return (images_bchw.float() * std + mean).clamp(0, 1)


def prepare_image(image: ImageLike, size: tuple[int, int], device: str | torch.device | None = None) -> torch.Tensor:
    """Any RGB image -> ImageNet-normalised float32 [3, h, w] at ``size`` = (w, h).

    Accepts uint8 [H, W, 3] (NumPy or torch), uint8 [3, H, W] tensors, or float tensors
    [3, H, W] / [H, W, 3] in [0, 1]. Resizing is bilinear with antialiasing (like PIL's bilinear
    resize used by the official loader); no resize when the size already matches.
    """
    if isinstance(image, np.ndarray):  # read-only arrays (np.asarray of a PIL image) are copied
        image = np.ascontiguousarray(image) if image.flags.writeable else np.array(image)
    t = torch.as_tensor(image)
    if t.dim() != 3:
        raise UserError(f"an image must be [H, W, 3] or [3, H, W], got shape {tuple(t.shape)}")
    if t.shape[-1] == 3 and t.shape[0] != 3:
        t = t.permute(2, 0, 1)
    elif t.shape[0] != 3:
        raise UserError(f"an image must have 3 colour channels, got shape {tuple(t.shape)}")
    if device is not None:
        t = t.to(device)
    if t.dtype == torch.uint8:
        x = t.float() / 255.0
    elif t.is_floating_point():
        x = t.float()
    else:
        raise UserError(f"images must be uint8 or float in [0, 1], got {t.dtype}")
    w, h = size
    if tuple(x.shape[-2:]) != (h, w):
        x = F.interpolate(
            x[None],
            size=(h, w),
            mode="bilinear",
            align_corners=False,
            antialias=bool(x.shape[-2] > h or x.shape[-1] > w),
        )[0]
    return normalize_images(x)


def _K44(K: Any) -> torch.Tensor:
    """[..., 3, 3] or [..., 4, 4] -> float64 [..., 4, 4]."""
    K = torch.as_tensor(np.asarray(K) if not isinstance(K, torch.Tensor) else K).double()
    if K.shape[-2:] == (4, 4):
        return K.clone()
    if K.shape[-2:] != (3, 3):
        raise UserError(f"intrinsics must be 3x3 or 4x4, got shape {tuple(K.shape)}")
    out = torch.zeros(*K.shape[:-2], 4, 4, dtype=torch.float64, device=K.device)
    out[..., :3, :3] = K
    out[..., 3, 3] = 1
    return out


def _pose44(T: Any, what: str) -> torch.Tensor:
    T = torch.as_tensor(np.asarray(T) if not isinstance(T, torch.Tensor) else T).double()
    if T.shape[-2:] != (4, 4):
        raise UserError(f"{what} must be 4x4 world_T_cam matrices, got shape {tuple(T.shape)}")
    if not torch.isfinite(T).all():
        raise UserError(f"{what} contains non-finite values")
    return T


def order_sources(ref_world_T_cam_44: Any, src_world_T_cam_m44: Any, num_sources: int) -> list[int]:
    """Source indices in the order the model expects, padded to ``num_sources``.

    Sources are sorted by ascending DVMVS pose distance (``geometry.pose_distance`` of
    ``relative_pose(ref, src)``). With fewer than ``num_sources`` the best ones are repeated
    (cyclically, then re-sorted so repeats sit next to each other), as the official loader fills
    short tuples with repeats of chosen sources. Raises UserError (a ValueError) with no or too many sources.
    """
    ref = _pose44(ref_world_T_cam_44, "reference pose")
    src = _pose44(src_world_T_cam_m44, "source poses")
    m = src.shape[0]
    if m < 1:
        raise UserError("predict needs at least one source frame")
    if m > num_sources:
        raise UserError(
            f"got {m} source frames but the model takes {num_sources}; choose them first "
            "(e.g. with simplerecon.data.tuples / keyframes)"
        )
    dist = geometry.pose_distance(geometry.relative_pose(ref[None], src))[0]
    order = sorted(range(m), key=lambda i: (float(dist[i]), i))
    filled = [order[i % m] for i in range(num_sources)]
    return sorted(filled, key=lambda i: (float(dist[i]), order.index(i)))


@dataclass
class DepthPrediction:
    """Result of :meth:`DepthModel.predict` (CPU tensors; batched fields have a leading B).

    * ``depth``: metric z-depth [B, h, w] (float32, metres) at the output resolution (model image / 2).
    * ``K``: float64 [B, 3, 3] intrinsics of ``depth`` (pixel centres at +0.5).
    * ``argmax_depth``: [B, h/2, w/2] depth of the best cost-volume plane; ``K_argmax`` its intrinsics.
    * ``mask``: [B, h/2, w/2] bool cost-volume validity, or ``None`` (dot-product model).
    * ``confidence``: [B, h, w] float32 matching contrast of the cost volume
      (:func:`~simplerecon.model.cost_volume.matching_contrast`, cost units, higher = more matching
      evidence), brought to the depth resolution (nearest); None where no cost volume was kept.
    * ``source_order``: per batch element, the input source indices fed to the network.
    * ``outputs``: the raw forward dict (device tensors).
    """

    depth: torch.Tensor
    K: torch.Tensor
    argmax_depth: torch.Tensor
    K_argmax: torch.Tensor
    mask: torch.Tensor | None
    source_order: list
    outputs: dict = field(repr=False, default_factory=dict)
    confidence: torch.Tensor | None = None

    def squeeze(self) -> DepthPrediction:
        """Drop the batch dimension of a batch of one."""
        return DepthPrediction(
            self.depth[0],
            self.K[0],
            self.argmax_depth[0],
            self.K_argmax[0],
            None if self.mask is None else self.mask[0],
            self.source_order[0],
            self.outputs,
            None if self.confidence is None else self.confidence[0],
        )


class MatchingFeatureCache(LRUCache[torch.Tensor]):
    """Per-frame matching features for streaming reuse (a frame is encoded once, reused as a source).

    ``cache.get(key)`` (None when absent) / ``cache.put(key, feats_chw)``; keeps the ``capacity`` most
    recently used keys (a :class:`~simplerecon.core.cache.LRUCache`).
    """

    def __init__(self, capacity: int = 64):
        super().__init__(capacity)


class DepthModel(nn.Module):
    """SimpleRecon: image prior + matching encoder + cost volume + CV encoder + UNet++ decoder.

    Build with :func:`simplerecon.model.build_model` or load with :func:`simplerecon.load_model`.
    ``fast`` (default True) selects the fast inference path (batched matching encoder, chunked
    cost volume, no discarded decoder heads); ``fast=False`` is the straightforward path that
    mirrors the official computation plane by plane.
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        config.validate()
        self.config = config
        W, H = config.image_width, config.image_height
        self.encoder = build_image_encoder(config.image_encoder)
        enc_ch = list(self.encoder.num_ch_enc)
        self.cost_volume_net = CVEncoder(config.num_planes, enc_ch[1:], config.cv_channels)
        self.depth_decoder = DepthDecoderPP([enc_ch[0], *config.cv_channels], config.dec_channels)
        self.mv_depth_loss = _LossBuffers(H // 2, W // 2, with_project=True)
        self.compute_normals = _LossBuffers(H // 2, W // 2, with_project=False)
        mh, mw = H // 4, W // 4
        if config.volume == "mlp":
            self.cost_volume = FeatureVolume(
                mh,
                mw,
                config.num_planes,
                config.min_depth,
                config.max_depth,
                config.num_sources,
                config.matching_dim,
                config.mlp_hidden,
            )
        else:
            self.cost_volume = DotProductVolume(mh, mw, config.num_planes, config.min_depth, config.max_depth)
        self.matching_model = MatchingEncoder(config.matching_dim)
        self.fast = True
        # Set by the loader when the weights file records a bf16 accuracy check that held
        # (``precision="auto"`` may then pick bf16 on a CPU with native bf16).
        self.bf16_validated = False
        # Runs however the model is loaded: directly, or as a submodule (Lightning resume, averaging).
        self.register_load_state_dict_pre_hook(DepthModel._keep_constant_buffers)

    # ------------------------------------------------------------------ configuration
    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) of the network input."""
        return self.config.image_width, self.config.image_height

    @property
    def device(self) -> torch.device:
        """Device of the parameters."""
        return next(self.parameters()).device

    def set_image_size(self, width: int, height: int) -> None:
        """Run at another input size (multiples of 32): regenerates the resolution-dependent buffers."""
        self.config = self.config.replace(image_width=int(width), image_height=int(height))
        self.cost_volume.set_resolution(height // 4, width // 4)
        self.mv_depth_loss.backproject.set_resolution(height // 2, width // 2)
        self.compute_normals.backproject.set_resolution(height // 2, width // 2)

    # Buffers that follow from the config alone (pixel grids, plane ramp, projection epsilon, blur filter):
    # never learned, so loaded copies are replaced by this model's float32 ones.
    CONSTANT_BUFFERS = ("pix_coords_13N", "linear_ramp_1d11", "eps", "filt")

    @staticmethod
    def _keep_constant_buffers(module: DepthModel, state_dict, prefix: str, *_args) -> None:
        """Load-state-dict pre-hook: a checkpoint of another image size (``pix_coords_13N`` of another
        shape) loads into a model of any size, and a file whose constants went through float16 (the
        1e-8 epsilon becomes 0, the plane ramp moves by up to ~0.07 % of the depth) gets exact ones.
        Keys must still all be present for a strict load."""
        for name, buf in module.named_buffers():
            key = prefix + name
            if key in state_dict and name.rsplit(".", 1)[-1] in DepthModel.CONSTANT_BUFFERS:
                state_dict[key] = buf.detach().clone()

    def optimize_for_inference(self) -> DepthModel:
        """Store convolution weights channels-last (faster oneDNN convolutions on CPU; values unchanged)
        and switch to eval mode; returns the model.

        Touches this model only: process-wide CPU tuning (glibc allocator, thread count) is opt-in,
        see :func:`simplerecon.core.runtime.tune_cpu_allocator` and
        :func:`~simplerecon.core.runtime.configure_threads`.
        """
        if not getattr(self, "_channels_last", False):
            for mod in (self.encoder, self.matching_model, self.cost_volume_net, self.depth_decoder):
                mod.to(memory_format=torch.channels_last)
            self._channels_last = True
        return self.eval()

    # ------------------------------------------------------------------ building blocks
    def matching_features(self, images_b3hw: torch.Tensor, batched: bool = True) -> torch.Tensor:
        """Matching features [N, C, H/4, W/4] of ImageNet-normalised images [N, 3, H, W].

        Compute once per frame and pass to ``forward(matching_feats_bvchw=...)`` for reuse.
        """
        if batched:
            x = images_b3hw
            if x.device.type == "cpu":
                x = x.contiguous(memory_format=torch.channels_last)  # faster oneDNN convolutions
                # sub-batches of 2 images: the same speed of the convolutions, a quarter of the peak
                # memory of the stem activations (8 x 64 x H/2 x W/2 floats each), and below glibc's
                # mmap threshold (32 MB) at 512x384, so freed buffers are reused (no fresh page faults)
                if x.shape[0] > 2 and not torch.is_grad_enabled():
                    return torch.cat(
                        [self.matching_model(x[i : i + 2], fast=True).contiguous() for i in range(0, x.shape[0], 2)], 0
                    )
            return self.matching_model(x, fast=True).contiguous()
        return torch.cat([self.matching_model(images_b3hw[i : i + 1]) for i in range(images_b3hw.shape[0])], 0)

    def _check_inputs(self, images_bv3hw, K_bv44, world_T_cam_bv44):
        if images_bv3hw.dim() != 5 or images_bv3hw.shape[2] != 3:
            raise UserError(f"images must be [B, V, 3, H, W], got {tuple(images_bv3hw.shape)}")
        B, V, _, H, W = images_bv3hw.shape
        if (W, H) != self.image_size:
            raise UserError(
                f"images are {W}x{H} but the model runs at {self.image_size[0]}x{self.image_size[1]}; resize them "
                "(model.predict does) or call model.set_image_size(W, H)"
            )
        if V != self.config.num_views and isinstance(self.cost_volume, FeatureVolume):
            raise UserError(f"the {self.config.name} model takes {self.config.num_views} views, got {V}")
        if V < 2:
            raise UserError("need a reference and at least one source view")
        if K_bv44.shape[:2] != (B, V) or K_bv44.shape[-2:] not in ((4, 4), (3, 3)):
            raise UserError(f"K must be [B, V, 4, 4] matching images [B={B}, V={V}], got {tuple(K_bv44.shape)}")
        if tuple(world_T_cam_bv44.shape) != (B, V, 4, 4):
            raise UserError(f"world_T_cam must be [B, V, 4, 4] = [{B}, {V}, 4, 4], got {tuple(world_T_cam_bv44.shape)}")

    def prepare_geometry(
        self,
        K_bv44: torch.Tensor,
        world_T_cam_bv44: torch.Tensor,
        cam_T_world_bv44: torch.Tensor | None = None,
        ref_invK_s1_b44: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Cost-volume geometry (float32, autocast off) from intrinsics at the image size and poses.

        Returns ``K_s1_bv44`` (intrinsics at the matching grid, image/4), ``ref_invK_s1_b44``,
        ``src_T_ref_bm44`` = src_cam_T_ref_cam and ``ref_T_src_bm44`` = ref_cam_T_src_cam (source
        poses in the reference camera frame), M = V - 1.
        """
        W, H = self.image_size
        dev = K_bv44.device
        with torch.autocast(device_type=dev.type, enabled=False):
            K = K_bv44.float()
            if K.shape[-1] == 3:
                K = _K44(K).to(dev).float()
            world_T_cam = world_T_cam_bv44.float()
            if cam_T_world_bv44 is None:
                cam_T_world = geometry.invert_pose(world_T_cam_bv44.double()).float()
            else:
                cam_T_world = cam_T_world_bv44.float()
            K_s1 = geometry.scale_intrinsics(K, (W, H), (W // 4, H // 4))
            if ref_invK_s1_b44 is None:
                ref_invK = torch.linalg.inv(K_s1[:, 0].double()).float()
            else:
                ref_invK = ref_invK_s1_b44.float()
            src_T_ref = cam_T_world[:, 1:] @ world_T_cam[:, :1]  # src_cam_T_ref_cam [B,M,4,4]
            ref_T_src = cam_T_world[:, :1] @ world_T_cam[:, 1:]  # ref_cam_T_src_cam [B,M,4,4]
        return {
            "K_s1_bv44": K_s1,
            "ref_invK_s1_b44": ref_invK,
            "src_T_ref_bm44": src_T_ref,
            "ref_T_src_bm44": ref_T_src,
        }

    def forward(
        self,
        images_bv3hw: torch.Tensor,
        K_bv44: torch.Tensor,
        world_T_cam_bv44: torch.Tensor,
        *,
        cam_T_world_bv44: torch.Tensor | None = None,
        ref_invK_s1_b44: torch.Tensor | None = None,
        matching_feats_bvchw: torch.Tensor | None = None,
        fast: bool | None = None,
        return_mask: bool = True,
        flip_prior: bool = False,
        return_cost_volume: bool = False,
        fp32_parts: frozenset[str] | None = None,
    ) -> dict[str, torch.Tensor | None]:
        """Low-level forward (module docstring). Optional inputs:

        * ``cam_T_world_bv44``: world-to-camera [B, V, 4, 4] (default: rigid inverse of the poses).
        * ``ref_invK_s1_b44``: inverse of the reference K at the matching grid (image/4) (default:
          float64 inverse).
        * ``matching_feats_bvchw``: precomputed :meth:`matching_features` of all V views
          [B, V, C, H/4, W/4] (streaming reuse); the images are then only used for the image prior.
        * ``flip_prior``: training augmentation (official in-model flip): the image-prior path sees
          horizontally flipped images; outputs are flipped back.
        * ``fp32_parts``: under autocast, the parts (:data:`simplerecon.model.precision.PARTS`) that run in
          float32 (default none: everything follows the caller's autocast, as in training; ``predict`` passes
          :data:`~simplerecon.model.precision.BF16_FP32_PARTS` for bf16); no effect without autocast.
        """
        fast = self.fast if fast is None else fast
        keep = frozenset() if fp32_parts is None else fp32_parts
        self._check_inputs(images_bv3hw, K_bv44, world_T_cam_bv44)
        geo = self.prepare_geometry(K_bv44, world_T_cam_bv44, cam_T_world_bv44, ref_invK_s1_b44)
        K_s1, ref_invK, src_T_ref, ref_T_src = (
            geo["K_s1_bv44"],
            geo["ref_invK_s1_b44"],
            geo["src_T_ref_bm44"],
            geo["ref_T_src_bm44"],
        )

        images = images_bv3hw
        if flip_prior:
            images = torch.flip(images, dims=[-1])
        feats = self._view_features(images, matching_feats_bvchw, fast, flip_prior, keep)

        cv_args = (feats[:, 0], feats[:, 1:], src_T_ref, ref_T_src, K_s1[:, 1:], ref_invK)
        cost, argmax_depth, mask = run_part(
            "cost_volume", keep, self.cost_volume, *cv_args, return_mask=return_mask, fast=fast
        )
        log_depths = self.decode_cost_volume(
            images[:, 0], torch.flip(cost, dims=[-1]) if flip_prior else cost, fast=fast, fp32_parts=keep
        )

        out: dict[str, torch.Tensor | None] = {}
        for i in (3, 2, 1, 0):
            ld = log_depths[f"log_depth_s{i}"].float()
            out[f"log_depth_s{i}"] = torch.flip(ld, dims=[-1]) if flip_prior else ld
        for i in (3, 2, 1, 0):
            out[f"depth_s{i}"] = torch.exp(out[f"log_depth_s{i}"])
        out["argmax_depth"] = argmax_depth
        out["mask"] = mask if (return_mask and mask is not None) else None
        if return_cost_volume:
            out["cost_volume"] = cost
        return out

    def decode_cost_volume(
        self,
        ref_image_b3hw: torch.Tensor,
        cost_bdhw: torch.Tensor,
        *,
        fast: bool | None = None,
        fp32_parts: frozenset[str] | None = None,
    ) -> dict[str, torch.Tensor]:
        """The image prior, cost-volume encoder and decoder: ``log_depth_s0..s3`` (natural log of metres,
        [B, 1, H/2, W/2] ... [B, 1, H/16, W/16]) from the ImageNet-normalised reference image [B, 3, H, W]
        and its cost volume [B, D, H/4, W/4] (``forward(return_cost_volume=True)``).

        The part of the network that does not look at the source frames: self-supervised adaptation
        trains it over cost volumes computed once (:mod:`simplerecon.selfsup`). ``fast=False`` keeps
        autograd working (all heads, no fused kernels)."""
        fast = self.fast if fast is None else fast
        keep = frozenset() if fp32_parts is None else fp32_parts
        ref_image = ref_image_b3hw
        if fast and ref_image.device.type == "cpu":
            ref_image = ref_image.contiguous(memory_format=torch.channels_last)  # faster oneDNN convolutions
        cur_feats = run_part("image_encoder", keep, self.encoder, ref_image)
        cost_in = cost_bdhw.to(cur_feats[1].dtype) if not torch.is_autocast_enabled() else cost_bdhw
        if fast and cost_in.device.type == "cpu":
            cost_in = cost_in.contiguous(memory_format=torch.channels_last)
        cv_feats = run_part("cv_encoder", keep, self.cost_volume_net, cost_in, cur_feats[1:], fused=fast)
        dec_in = [cur_feats[0], *cv_feats]
        opts = {"all_heads": not fast, "fused": fast, "fp32_heads": "heads" in keep}
        return run_part("decoder", keep, self.depth_decoder, dec_in, **opts)

    def _view_features(self, images_bv3hw, matching_feats_bvchw, fast: bool, flip_prior: bool, keep) -> torch.Tensor:
        """Matching features [B, V, C, H/4, W/4] of all views: computed, or the given precomputed ones."""
        B, V, _, H, W = images_bv3hw.shape
        if matching_feats_bvchw is not None:
            feats = matching_feats_bvchw
            if feats.dim() != 5 or feats.shape[:2] != (B, V):
                raise UserError(f"matching_feats_bvchw must be [B={B}, V={V}, C, h, w], got {tuple(feats.shape)}")
            return feats
        flat = images_bv3hw.reshape(B * V, 3, H, W)
        feats = run_part("matching", keep, self.matching_features, flat, batched=fast)
        feats = feats.view(B, V, *feats.shape[1:])
        return torch.flip(feats, dims=[-1]) if flip_prior else feats

    # ------------------------------------------------------------------ user API
    def resolve_precision(self, precision: str | None = "auto") -> PrecisionChoice:
        """The precision ``predict`` runs for ``precision`` on this model's device (``auto``: bf16 only on a
        CPU with native bf16 and weights whose bf16 accuracy was validated; see
        :mod:`simplerecon.model.precision`)."""
        return choose_precision(precision, self.device, self.bf16_validated)

    def predict(
        self,
        ref_image: ImageLike,
        ref_K: Any,
        ref_world_T_cam: Any,
        src_images: Sequence[ImageLike],
        src_Ks: Any,
        src_world_T_cams: Any,
        *,
        precision: str = "auto",
        fast: bool = True,
        feature_cache: MatchingFeatureCache | None = None,
        frame_ids: Sequence[Any] | None = None,
        flip_average: bool = False,
    ) -> DepthPrediction:
        """Depth for one reference frame from 1..V-1 source frames (unbatched result).

        Images: uint8 [H, W, 3] (or tensors, see :func:`prepare_image`) at any resolution, each with its
        intrinsics (3x3 or 4x4, pixels, at that image's resolution) and ``world_T_cam`` pose (4x4,
        camera-to-world, metres). Returns depth [h, w] at the output resolution (model image / 2) with
        its K [3, 3], argmax depth, mask and the source order used. ``frame_ids`` (reference first, then
        sources) with a ``feature_cache`` reuse matching features of frames seen before.
        ``flip_average``: test-time augmentation, see :meth:`predict_batch`.
        """
        ids = None if frame_ids is None else [list(frame_ids)]
        res = self.predict_batch(
            [ref_image],
            [ref_K],
            [ref_world_T_cam],
            [list(src_images)],
            [src_Ks],
            [src_world_T_cams],
            precision=precision,
            fast=fast,
            feature_cache=feature_cache,
            frame_ids=ids,
            flip_average=flip_average,
        )
        return res.squeeze()

    def predict_batch(
        self,
        ref_images: Sequence[ImageLike],
        ref_Ks: Any,
        ref_world_T_cams: Any,
        src_images: Sequence[Sequence[ImageLike]],
        src_Ks: Any,
        src_world_T_cams: Any,
        *,
        precision: str = "auto",
        fast: bool = True,
        feature_cache: MatchingFeatureCache | None = None,
        frame_ids: Sequence[Sequence[Any]] | None = None,
        flip_average: bool = False,
    ) -> DepthPrediction:
        """Batched :meth:`predict`: B references, each with its own list of sources (B results, leading B).

        ``flip_average``: also run every tuple mirrored left-right (images flipped, ``cx`` and the poses
        mirrored with :func:`~simplerecon.core.geometry.flip_K` / :func:`~simplerecon.core.geometry.flip_pose`, the
        geometry the training flip uses), flip that depth back and return the geometric mean of the two
        depths (the network regresses log depth). Twice the compute. ``argmax_depth`` and ``mask`` are the
        unflipped pass's; ``outputs`` holds both passes (first B unflipped).
        ``precision``: ``auto`` (default), ``fp32``, ``bf16`` (cost volume and depth heads kept fp32),
        ``bf16-all`` or ``fp16`` (CUDA); see :meth:`resolve_precision`.
        """
        B = len(ref_images)
        if B == 0:
            raise UserError("predict_batch needs at least one reference frame")
        if not (len(ref_Ks) == len(ref_world_T_cams) == len(src_images) == len(src_Ks) == len(src_world_T_cams) == B):
            raise UserError("predict_batch: all per-reference arguments must have the same length")
        Wm, Hm = self.image_size
        views = [
            self._tuple_views(
                b,
                ref_images[b],
                ref_Ks[b],
                ref_world_T_cams[b],
                src_images[b],
                src_Ks[b],
                src_world_T_cams[b],
                None if frame_ids is None else frame_ids[b],
            )
            for b in range(B)
        ]
        images_bv3hw = torch.stack([v[0] for v in views])
        K_bv44 = torch.stack([v[1] for v in views])
        T_bv44 = torch.stack([v[2] for v in views])
        orders = [v[3] for v in views]
        ids = [v[4] for v in views] if frame_ids is not None else []
        if flip_average:
            images_bv3hw = torch.cat([images_bv3hw, images_bv3hw.flip(-1)])
            K_bv44 = torch.cat([K_bv44, geometry.flip_K(K_bv44, Wm)])
            T_bv44 = torch.cat([T_bv44, geometry.flip_pose(T_bv44)])
            if ids:
                ids = ids + [[("flipped", f) for f in row] for row in ids]
        cache = feature_cache if frame_ids is not None else None
        out = self._predict_forward(images_bv3hw, K_bv44, T_bv44, ids, cache, precision, fast)
        K_out = geometry.scale_intrinsics(K_bv44[:B, 0, :3, :3], (Wm, Hm), (Wm // 2, Hm // 2))
        K_arg = geometry.scale_intrinsics(K_bv44[:B, 0, :3, :3], (Wm, Hm), (Wm // 4, Hm // 4))
        mask = out["mask"]
        depth_bhw = out["depth_s0"][:, 0].float()
        if flip_average:
            depth_bhw = torch.exp(0.5 * (torch.log(depth_bhw[:B]) + torch.log(depth_bhw[B:].flip(-1))))
        conf = out.pop("cost_volume", None)
        if conf is not None:  # the unflipped pass's, as argmax and mask
            conf = F.interpolate(matching_contrast(conf[:B])[:, None], size=depth_bhw.shape[-2:], mode="nearest")
            conf = conf[:, 0].cpu()
        return DepthPrediction(
            depth=depth_bhw.cpu(),
            K=K_out,
            argmax_depth=out["argmax_depth"][:B].float().cpu(),
            K_argmax=K_arg,
            mask=None if mask is None else mask[:B].cpu(),
            source_order=orders,
            outputs=out,
            confidence=conf,
        )

    def _tuple_views(
        self,
        b: int,
        ref_image: ImageLike,
        ref_K: Any,
        ref_world_T_cam: Any,
        src_images: Sequence[ImageLike],
        src_Ks: Any,
        src_world_T_cams: Any,
        frame_ids: Sequence[Any] | None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[int], list[Any] | None]:
        """Network inputs of reference ``b`` and its sources: views in the model's order (reference first).

        Returns images [V, 3, h, w] (ImageNet-normalised, at the model's size, on the model's device),
        intrinsics [V, 4, 4] (float64, pixels at the model's size), world_T_cam poses [V, 4, 4]
        (float64, metres), the source order used and the frame ids in that order (None without ids).
        """
        Wm, Hm = self.image_size
        srcs = list(src_images)
        sK = _K44(src_Ks)
        sT = _pose44(src_world_T_cams, "source poses")
        if sK.dim() == 2:
            sK = sK[None]
        if sT.dim() == 2:
            sT = sT[None]
        if not (len(srcs) == sK.shape[0] == sT.shape[0]):
            raise UserError(
                f"reference {b}: {len(srcs)} source images but {sK.shape[0]} intrinsics and {sT.shape[0]} poses"
            )
        rK = _K44(ref_K)
        rT = _pose44(ref_world_T_cam, "reference pose")
        order = order_sources(rT, sT, self.config.num_sources)
        view_imgs = [ref_image] + [srcs[i] for i in order]
        view_K = [rK] + [sK[i] for i in order]
        view_T = [rT] + [sT[i] for i in order]
        ids = None
        if frame_ids is not None:
            fid = list(frame_ids)
            ids = [fid[0]] + [fid[1 + i] for i in order]
        imgs, Kb = [], []
        for img, K in zip(view_imgs, view_K):
            shape = img.shape
            h, w = (shape[0], shape[1]) if shape[-1] == 3 and shape[0] != 3 else (shape[1], shape[2])
            imgs.append(prepare_image(img, (Wm, Hm), device=self.device))
            Kb.append(geometry.scale_intrinsics(K, (w, h), (Wm, Hm)))
        return torch.stack(imgs), torch.stack(Kb), torch.stack(view_T), order, ids

    def _predict_forward(
        self,
        images_bv3hw: torch.Tensor,
        K_bv44: torch.Tensor,
        T_bv44: torch.Tensor,
        ids: list,
        feature_cache: MatchingFeatureCache | None,
        precision: str,
        fast: bool,
    ) -> dict[str, torch.Tensor | None]:
        """The forward of :meth:`predict_batch` under inference mode (and autocast for ``precision``),
        with matching features from ``feature_cache`` (keyed by ``ids``) when one is given."""
        dev = self.device
        if fast:
            self.optimize_for_inference()
        with torch.inference_mode():
            feats = None
            if feature_cache is not None:
                feats = self._cached_features(images_bv3hw, ids, feature_cache, fast)
            choice = precision if isinstance(precision, PrecisionChoice) else self.resolve_precision(precision)
            with choice.autocast(dev):
                return self.forward(
                    images_bv3hw,
                    K_bv44.float().to(dev),
                    T_bv44.float().to(dev),
                    cam_T_world_bv44=geometry.invert_pose(T_bv44).float().to(dev),
                    matching_feats_bvchw=feats,
                    fast=fast,
                    return_mask=True,
                    return_cost_volume=True,
                    fp32_parts=choice.fp32_parts,
                )

    def _cached_features(self, images_bv3hw, ids, cache: MatchingFeatureCache, fast: bool) -> torch.Tensor:
        """Matching features of every view: cached ones reused, the others computed in one batch and cached.
        Holds its own references, so an entry evicted meanwhile (a cache shared between threads) is no loss."""
        B, V = images_bv3hw.shape[:2]
        have, todo = {}, {}
        for b in range(B):
            for v in range(V):
                key = ids[b][v]
                if key in have or key in todo:
                    continue
                f = cache.get(key)
                if f is None:
                    todo[key] = images_bv3hw[b, v]
                else:
                    have[key] = f
        if todo:
            keys = list(todo)
            f = self.matching_features(torch.stack([todo[k] for k in keys]), batched=fast)
            for k, fk in zip(keys, f):
                have[k] = cache.put(k, fk)
        return torch.stack([torch.stack([have[ids[b][v]] for v in range(V)]) for b in range(B)])
