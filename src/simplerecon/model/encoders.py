"""Image encoders of SimpleRecon.

* :func:`build_image_encoder` – the image prior, a timm ``features_only`` backbone
  (``tf_efficientnetv2_s`` for the official models, ``efficientnet_lite0`` for the ``lite``
  preset). Never downloads weights (``pretrained=False``).
* :class:`MatchingEncoder` – the antialiased ResNet-18 stem + layer1 + 2-conv head producing
  ``matching_dim`` channels at 1/4 of the input resolution. Module names follow the official
  ``matching_model.net.{0..9}`` layout so official state dicts load unchanged.
"""

from __future__ import annotations

import timm
import torch
import torch.nn as nn
import torch.nn.functional as F

from simplerecon.core.errors import ConfigError
from simplerecon.model.decoder import _can_fuse

__all__ = ["BlurPool", "ResNetBasicBlock", "MatchingEncoder", "build_image_encoder"]


class BlurPool(nn.Module):
    """Anti-aliased downsampling (Zhang, ICML 2019): blur with a binomial filter, then subsample.

    ``filt_size`` 4 gives the separable filter [1, 3, 3, 1] ⊗ [1, 3, 3, 1] / 64, applied
    depthwise after reflect padding (left/top ``(k-1)//2``, right/bottom ``ceil((k-1)/2)``).
    Buffer ``filt`` is [C, 1, k, k] (the official state-dict entry).
    """

    _BINOMIAL = {1: [1.0], 2: [1.0, 1.0], 3: [1.0, 2.0, 1.0], 4: [1.0, 3.0, 3.0, 1.0], 5: [1.0, 4.0, 6.0, 4.0, 1.0]}

    def __init__(self, channels: int, filt_size: int = 4, stride: int = 2):
        super().__init__()
        if filt_size not in self._BINOMIAL:
            raise ConfigError(f"BlurPool filt_size must be one of {sorted(self._BINOMIAL)}, got {filt_size}")
        self.channels = channels
        self.stride = stride
        a = torch.tensor(self._BINOMIAL[filt_size])
        filt = a[:, None] * a[None, :]
        filt = filt / filt.sum()
        self.register_buffer("filt", filt[None, None].repeat(channels, 1, 1, 1))
        lo = (filt_size - 1) // 2
        hi = filt_size - 1 - lo
        self.pad = (lo, hi, lo, hi)

    def forward(self, x_bchw: torch.Tensor) -> torch.Tensor:
        """Blurred, ``stride``-subsampled [B, C, H / stride, W / stride] (reflect padding)."""
        x = F.pad(x_bchw, self.pad, mode="reflect")
        return F.conv2d(x, self.filt.to(x.dtype), stride=self.stride, groups=x.shape[1])


class ResNetBasicBlock(nn.Module):
    """torchvision-style ResNet basic block (conv-BN-ReLU-conv-BN + identity, ReLU), stride 1."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """relu(x + bn2(conv2(relu(bn1(conv1(x)))))), same shape as ``x`` [B, C, H, W]."""
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + x)


class MatchingEncoder(nn.Module):
    """Antialiased ResNet-18 matching encoder (official ``ResnetMatchingEncoder(18, 16)``).

    Input: ImageNet-normalised images [N, 3, H, W]; output: features [N, matching_dim, H/4, W/4],
    each channel instance-normalised (zero mean, unit variance per image).
    Layout ``net``: 0 conv7×7 s2, 1 BN, 2 ReLU, 3 (MaxPool k2 s1, BlurPool s2), 4 layer1
    (2 basic blocks), 5 conv1×1 64→128, 6 InstanceNorm, 7 LeakyReLU(0.2),
    8 conv3×3 128→dim (replicate padding), 9 InstanceNorm.
    """

    def __init__(self, matching_dim: int = 16):
        super().__init__()
        self.matching_dim = matching_dim
        self.net = nn.Sequential(
            nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False),
            nn.BatchNorm2d(64),
            nn.ReLU(inplace=True),
            nn.Sequential(nn.MaxPool2d(kernel_size=2, stride=1), BlurPool(64, 4, 2)),
            nn.Sequential(ResNetBasicBlock(64), ResNetBasicBlock(64)),
            nn.Conv2d(64, 128, 1),
            nn.InstanceNorm2d(128),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(128, matching_dim, 3, padding=1, padding_mode="replicate"),
            nn.InstanceNorm2d(matching_dim),
        )

    def forward(self, images_b3hw: torch.Tensor, fast: bool = False) -> torch.Tensor:
        """Features [N, matching_dim, H/4, W/4]. ``fast=True`` (eval mode, no autograd): the same
        function with BatchNorm folded into the convolutions, fused activations, max-pool by shifted
        maxima and a cheaper instance norm (float32 results within rounding of the module path)."""
        if fast and not self.training and not torch.is_grad_enabled():
            return self._forward_fast(images_b3hw)
        return self.net(images_b3hw)

    # ---------------------------------------------------------------- fast inference path
    def _folded(self) -> dict:
        """Conv weights with the eval-mode BatchNorm folded in (recomputed when any parameter changes)."""
        # Inference tensors (weights loaded under torch.inference_mode) carry no version counter.
        key = tuple(
            (t.data_ptr(), -1 if t.is_inference() else t._version)
            for t in list(self.parameters()) + list(self.buffers())
        )
        cache = getattr(self, "_fold_cache", None)
        if cache is not None and cache[0] == key:
            return cache[1]

        def fold(conv: nn.Conv2d, bn: nn.BatchNorm2d):
            scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
            w = (conv.weight * scale.view(-1, 1, 1, 1)).contiguous(memory_format=torch.channels_last)
            b = bn.bias - bn.running_mean * scale
            if conv.bias is not None:
                b = b + conv.bias * scale
            return w.detach(), b.detach()

        n = self.net
        out = {"stem": fold(n[0], n[1])}
        for name, conv in (("proj", n[5]), ("head", n[8])):
            b = conv.bias if conv.bias is not None else torch.zeros(conv.out_channels, device=conv.weight.device)
            out[name] = (conv.weight.detach().contiguous(memory_format=torch.channels_last), b.detach())
        for i, blk in enumerate(n[4]):
            out[f"b{i}_1"] = fold(blk.conv1, blk.bn1)
            out[f"b{i}_2"] = fold(blk.conv2, blk.bn2)
        self._fold_cache = (key, out)
        return out

    @staticmethod
    def _instance_norm(x: torch.Tensor, eps: float, inplace: bool = False) -> torch.Tensor:
        """Instance norm (no affine) of [N, C, H, W], any memory format: two-pass (centred) float32
        statistics; ``inplace`` overwrites a float32 ``x``."""
        n = x.shape[2] * x.shape[3]
        x = x.float()  # statistics in float32 also under reduced-precision autocast
        m = x.mean((2, 3), keepdim=True)
        d = x.sub_(m) if inplace else x - m
        var = (d * d).sum((2, 3), keepdim=True).div_(n)
        return d.mul_(var.add_(eps).rsqrt_())

    def _forward_fast(self, x: torch.Tensor) -> torch.Tensor:
        n = self.net
        fw = self._folded()
        if x.device.type == "cpu":
            x = x.contiguous(memory_format=torch.channels_last)
        fused = _can_fuse(x)  # oneDNN convolutions with the ReLU / residual add fused in
        op = torch.ops.mkldnn._convolution_pointwise
        cl = torch.channels_last if x.is_contiguous(memory_format=torch.channels_last) else torch.contiguous_format

        def conv(x, wb, stride, pad, act):
            w, b = wb[0].to(x.dtype), wb[1].to(x.dtype)
            if fused:
                return op(x, w, b, [pad, pad], [stride, stride], [1, 1], 1, act, [], "")
            y = F.conv2d(x, w, b, stride=stride, padding=pad)
            return F.relu_(y) if act == "relu" else y

        def conv_add_relu(x, wb, res):
            w, b = wb[0].to(x.dtype), wb[1].to(x.dtype)
            if fused:
                return op.binary(x, res, w, b, [1, 1], [1, 1], [1, 1], 1, "add", 1.0, "relu", [], None)
            return F.relu_(F.conv2d(x, w, b, padding=1).add_(res))

        x = conv(x, fw["stem"], 2, 3, "relu")
        # MaxPool2d(2, stride 1) by shifted maxima (columns, then rows) written straight into the
        # interior of BlurPool's reflect-padded buffer; the borders are then filled by copies.
        blur = n[3][1]
        lo, hi = blur.pad[0], blur.pad[1]
        N, C, Hs, Ws = x.shape
        Hm, Wm = Hs - 1, Ws - 1
        if lo <= 1 and hi <= 2 and Hm > hi + 1 and Wm > hi + 1:
            buf = torch.empty(N, C, Hm + lo + hi, Wm + lo + hi, dtype=x.dtype, device=x.device, memory_format=cl)
            cols = torch.maximum(x[..., :-1], x[..., 1:])  # columns first: the strided write below is faster
            torch.maximum(cols[:, :, :-1], cols[:, :, 1:], out=buf[:, :, lo : lo + Hm, lo : lo + Wm])
            del cols
            _reflect_borders(buf, lo, hi)
            x = F.conv2d(buf, blur.filt.to(buf.dtype), stride=blur.stride, groups=C)
        else:
            x = torch.maximum(x[:, :, :-1], x[:, :, 1:])
            x = torch.maximum(x[..., :-1], x[..., 1:])
            x = blur(x)
        for i in range(len(n[4])):
            y = conv(x, fw[f"b{i}_1"], 1, 1, "relu")
            x = conv_add_relu(y, fw[f"b{i}_2"], x)
        x = conv(x, fw["proj"], 1, 0, "none")  # 1x1 conv 64 -> 128
        # instance norm + LeakyReLU written into the interior of the replicate-padded input of net.8
        N, C, H, W = x.shape
        pad8 = n[8].padding[0]
        padded = torch.empty(N, C, H + 2 * pad8, W + 2 * pad8, dtype=torch.float32, device=x.device, memory_format=cl)
        inner = padded[:, :, pad8 : pad8 + H, pad8 : pad8 + W]
        y = self._instance_norm(x, n[6].eps, inplace=x.dtype == torch.float32)
        del x
        torch.ops.aten.leaky_relu.out(y, n[7].negative_slope, out=inner)
        del y
        _replicate_borders(padded, pad8)
        x = conv(padded.to(fw["head"][0].dtype), fw["head"], 1, 0, "none")
        return self._instance_norm(x, n[9].eps, inplace=x.dtype == torch.float32).contiguous()


def _reflect_borders(buf: torch.Tensor, lo: int, hi: int) -> None:
    """Fill the ``lo``/``hi`` border rows and columns of ``buf`` [N, C, H, W] by reflection of its interior
    (as F.pad(mode="reflect"); lo <= 1, hi <= 2)."""
    H, W = buf.shape[2] - lo - hi, buf.shape[3] - lo - hi
    for axis, size in ((2, H), (3, W)):
        for k in range(1, lo + 1):  # before: index lo - k <- lo + k
            buf.narrow(axis, lo - k, 1).copy_(buf.narrow(axis, lo + k, 1))
        for k in range(1, hi + 1):  # after: index lo + size - 1 + k <- lo + size - 1 - k
            buf.narrow(axis, lo + size - 1 + k, 1).copy_(buf.narrow(axis, lo + size - 1 - k, 1))


def _replicate_borders(buf: torch.Tensor, pad: int) -> None:
    """Fill a ``pad``-wide border of ``buf`` [N, C, H, W] by replicating the edge of its interior."""
    if pad == 0:
        return
    H, W = buf.shape[2], buf.shape[3]
    for axis, size in ((2, H), (3, W)):
        for k in range(pad):
            buf.narrow(axis, k, 1).copy_(buf.narrow(axis, pad, 1))
            buf.narrow(axis, size - 1 - k, 1).copy_(buf.narrow(axis, size - 1 - pad, 1))


def build_image_encoder(name: str = "tf_efficientnetv2_s") -> nn.Module:
    """timm backbone with ``features_only=True`` and random weights (no download).

    The returned module has ``num_ch_enc`` (list of 5 channel counts at strides 2..32) and
    returns a list of 5 feature maps for an image batch [B, 3, H, W].
    """
    try:
        enc = timm.create_model(name, pretrained=False, features_only=True)
    except Exception as exc:  # unknown name, old timm
        raise ConfigError(f"cannot build timm image encoder {name!r}: {exc}") from exc
    reductions = list(enc.feature_info.reduction())
    if reductions != [2, 4, 8, 16, 32]:
        raise ConfigError(f"image encoder {name!r} must give features at strides 2..32, got {reductions}")
    enc.num_ch_enc = list(enc.feature_info.channels())
    return enc
