"""Image encoders of SimpleRecon.

* :func:`build_image_encoder` – the image prior, a timm ``features_only`` backbone
  (``tf_efficientnetv2_s`` for the official models, ``efficientnet_lite0`` for the ``lite``
  preset). Never downloads weights (``pretrained=False``).
* :class:`MatchingEncoder` – the antialiased ResNet-18 stem + layer1 + 2-conv head producing
  ``matching_dim`` channels at 1/4 of the input resolution. Module names follow the official
  ``matching_model.net.{0..9}`` layout so official state dicts load unchanged.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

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
            raise ValueError(f"BlurPool filt_size must be one of {sorted(self._BINOMIAL)}, got {filt_size}")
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

    def forward(self, images_b3hw: torch.Tensor) -> torch.Tensor:
        return self.net(images_b3hw)


def build_image_encoder(name: str = "tf_efficientnetv2_s") -> nn.Module:
    """timm backbone with ``features_only=True`` and random weights (no download).

    The returned module has ``num_ch_enc`` (list of 5 channel counts at strides 2..32) and
    returns a list of 5 feature maps for an image batch [B, 3, H, W].
    """
    import timm

    try:
        enc = timm.create_model(name, pretrained=False, features_only=True)
    except Exception as exc:  # unknown name, old timm
        raise ValueError(f"cannot build timm image encoder {name!r}: {exc}") from exc
    reductions = list(enc.feature_info.reduction())
    if reductions != [2, 4, 8, 16, 32]:
        raise ValueError(f"image encoder {name!r} must give features at strides 2..32, got {reductions}")
    enc.num_ch_enc = list(enc.feature_info.channels())
    return enc
