"""Cost-volume encoder and UNet++-like depth decoder of SimpleRecon (the official architecture).

No normalisation layers; every block is the official ``BasicBlock`` with LeakyReLU(0.2).
Module names follow the official state dict (``convs.ds_conv_0``, ``convs.in_conv_31``, ...).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from simplerecon.core.errors import ConfigError

__all__ = ["BasicBlock", "double_basic_block", "CVEncoder", "DepthDecoderPP", "upsample2x"]


def upsample2x(x_bchw: torch.Tensor) -> torch.Tensor:
    """Bilinear ×2 upsampling (align_corners=False)."""
    return F.interpolate(x_bchw, scale_factor=2, mode="bilinear", align_corners=False)


class BasicBlock(nn.Module):
    """conv3×3(stride) → LeakyReLU(0.2) → conv3×3 → + shortcut → LeakyReLU(0.2); convs with bias.

    The shortcut is the identity when in == out and stride == 1, else ``downsample.0``: a 1×1 conv
    (stride 1) or a 3×3 conv with padding 1 (stride 2).
    """

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, padding=1)
        self.act = nn.LeakyReLU(0.2, inplace=True)
        if in_ch != out_ch or stride != 1:
            conv = nn.Conv2d(in_ch, out_ch, 1) if stride == 1 else nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1)
            self.downsample = nn.Sequential(conv, nn.Identity())
        else:
            self.downsample = None

    def forward(self, x: torch.Tensor, fused: bool = False) -> torch.Tensor:
        """``fused=True`` (inference on CPU, float32, channels-last): oneDNN convolutions with the
        LeakyReLU and the residual add fused in (same values; used by the fast path)."""
        if fused and _can_fuse(x):
            return self._forward_fused(x)
        identity = x if self.downsample is None else self.downsample(x)
        out = self.act(self.conv1(x))
        out = self.conv2(out)
        return self.act(out + identity)

    def _forward_fused(self, x: torch.Tensor) -> torch.Tensor:
        op = torch.ops.mkldnn._convolution_pointwise
        c1, c2 = self.conv1, self.conv2
        identity = x if self.downsample is None else _conv_fused(self.downsample[0], x)
        out = op(
            x,
            c1.weight,
            c1.bias,
            list(c1.padding),
            list(c1.stride),
            list(c1.dilation),
            1,
            "leaky_relu",
            [self.act.negative_slope],
            "",
        )
        out = op.binary(
            out,
            identity,
            c2.weight,
            c2.bias,
            list(c2.padding),
            list(c2.stride),
            list(c2.dilation),
            1,
            "add",
            1.0,
            None,
            [],
            None,
        )
        return F.leaky_relu_(out, self.act.negative_slope)


def _can_fuse(x: torch.Tensor) -> bool:
    """Fused oneDNN convolutions apply: CPU float32 channels-last inference, no autocast."""
    return (
        _HAS_FUSED_CONV
        and x.device.type == "cpu"
        and x.dtype == torch.float32
        and not torch.is_grad_enabled()
        and not torch.is_autocast_enabled("cpu")
        and x.dim() == 4
        and x.is_contiguous(memory_format=torch.channels_last)
    )


def _conv_fused(conv: nn.Conv2d, x: torch.Tensor) -> torch.Tensor:
    return torch.ops.mkldnn._convolution_pointwise(
        x,
        conv.weight,
        conv.bias,
        list(conv.padding),
        list(conv.stride),
        list(conv.dilation),
        conv.groups,
        "none",
        [],
        "",
    )


def _probe_fused_conv() -> bool:
    try:
        x = torch.ones(1, 2, 3, 3).contiguous(memory_format=torch.channels_last)
        w = torch.ones(2, 2, 1, 1).contiguous(memory_format=torch.channels_last)
        with torch.no_grad():
            y = torch.ops.mkldnn._convolution_pointwise.binary(
                x, x, w, None, [0, 0], [1, 1], [1, 1], 1, "add", 1.0, None, [], None
            )
        return bool(torch.allclose(y, torch.full_like(y, 3.0)))
    except Exception:  # no oneDNN build / op signature changed
        return False


_HAS_FUSED_CONV = torch.backends.mkldnn.is_available() and _probe_fused_conv()


def _run_seq(seq: nn.Module, x: torch.Tensor, fused: bool) -> torch.Tensor:
    """Run an nn.Sequential whose BasicBlocks take the ``fused`` flag."""
    for m in seq:
        x = m(x, fused=fused) if isinstance(m, BasicBlock) else m(x)
    return x


def double_basic_block(in_ch: int, out_ch: int) -> nn.Sequential:
    """Two basic blocks, keys ``0.*`` and ``conv_0.*`` (official layout)."""
    seq = nn.Sequential()
    seq.add_module("0", BasicBlock(in_ch, out_ch))
    seq.add_module("conv_0", BasicBlock(out_ch, out_ch))
    return seq


class CVEncoder(nn.Module):
    """Encodes the cost volume [B, D, H/4, W/4] jointly with image features f1..f4.

    Level i: ``ds_conv_i`` (stride 1 for i = 0, else 2) → concat image feature f_{i+1} → ``conv_i``
    (two basic blocks, keys ``0.*``/``1.*``). Returns the 4 maps e1..e4 with channels ``out_channels`` at strides 4..32.
    """

    def __init__(
        self, num_planes: int, image_channels: Sequence[int], out_channels: Sequence[int] = (64, 128, 256, 384)
    ):
        super().__init__()
        if len(image_channels) != 4 or len(out_channels) != 4:
            raise ConfigError("CVEncoder needs 4 image feature widths and 4 output widths")
        self.out_channels = list(out_channels)
        self.convs = nn.ModuleDict()
        prev = num_planes
        for i in range(4):
            self.convs[f"ds_conv_{i}"] = BasicBlock(prev, out_channels[i], stride=1 if i == 0 else 2)
            self.convs[f"conv_{i}"] = nn.Sequential(
                BasicBlock(out_channels[i] + image_channels[i], out_channels[i]),
                BasicBlock(out_channels[i], out_channels[i]),
            )
            prev = out_channels[i]

    def forward(
        self, cost_volume_bdhw: torch.Tensor, image_feats: Sequence[torch.Tensor], fused: bool = False
    ) -> list[torch.Tensor]:
        """Cost-volume features at 1/4, 1/8, 1/16, 1/32 of the image from the cost volume [B, D, H/4, W/4]
        and the image features at those strides (concatenated after each downsampling stage)."""
        x = cost_volume_bdhw
        outs = []
        for i in range(4):
            x = self.convs[f"ds_conv_{i}"](x, fused=fused)
            x = torch.cat([x, image_feats[i]], 1)
            x = _run_seq(self.convs[f"conv_{i}"], x, fused)
            outs.append(x)
        return outs


class DepthDecoderPP(nn.Module):
    """UNet++-like decoder producing log depth (metres) at 4 scales (official ``DepthDecoderPP``).

    Inputs X_{i,0}, i = 0..4 with channels ``enc_channels`` (stride 2..32); node
    X_{i,j} = in_conv_ij(cat[right_conv_i(j-1)(X_{i,j-1}), up(diag_conv_(i+1)(j-1)(X_{i+1,j-1})),
    up(up_conv_(i+1)j(X_{i+1,j}))]) (the last term only if i + j != 4). Heads ``output_i`` are shared
    per row; the outputs are those of the last node of each row: s3 ← X31, s2 ← X22, s1 ← X13, s0 ← X04.
    With ``all_heads=True`` (the official behaviour) the heads of earlier columns are also evaluated
    (their results are discarded); the default skips them.
    """

    def __init__(self, enc_channels: Sequence[int], dec_channels: Sequence[int] = (64, 64, 128, 256)):
        super().__init__()
        enc, dec = list(enc_channels), list(dec_channels)
        if len(enc) != 5 or len(dec) != 4:
            raise ConfigError("DepthDecoderPP needs 5 encoder widths and 4 decoder widths")
        self.enc, self.dec = enc, dec
        self.convs = nn.ModuleDict()
        for j in range(1, 5):
            for i in range(4 - j, -1, -1):
                n_in = 2  # creation order = official state-dict order
                diag_in = enc[i + 1] if j == 1 else dec[i + 1]
                self.convs[f"diag_conv_{i + 1}{j - 1}"] = BasicBlock(diag_in, dec[i])
                right_in = enc[i] if j == 1 else dec[i]
                self.convs[f"right_conv_{i}{j - 1}"] = BasicBlock(right_in, dec[i])
                if i + j != 4:
                    self.convs[f"up_conv_{i + 1}{j}"] = BasicBlock(dec[i + 1], dec[i])
                    n_in = 3
                self.convs[f"in_conv_{i}{j}"] = double_basic_block(n_in * dec[i], dec[i])
                if f"output_{i}" not in self.convs:
                    head = nn.Sequential()
                    head.add_module("0", BasicBlock(dec[i], dec[i]) if i > 0 else nn.Identity())
                    head.add_module("1", nn.Conv2d(dec[i], 1, 1))
                    self.convs[f"output_{i}"] = head

    def forward(
        self, feats: Sequence[torch.Tensor], all_heads: bool = False, fused: bool = False, fp32_heads: bool = False
    ) -> dict[str, torch.Tensor]:
        """``feats`` = [X00..X40]; returns {"log_depth_s{i}": [B, 1, H_i, W_i]} for i = 3, 2, 1, 0.

        ``fused``: oneDNN convolutions with fused LeakyReLU / residual add where possible (CPU
        float32 channels-last inference; same values). ``fp32_heads``: under autocast, the log-depth heads
        run in float32 (their output is depth itself, which bf16 would round to 8 mantissa bits)."""
        X = {(i, 0): f for i, f in enumerate(feats)}
        out: dict[str, torch.Tensor] = {}
        for j in range(1, 5):
            for i in range(4 - j, -1, -1):
                parts = [
                    self.convs[f"right_conv_{i}{j - 1}"](X[(i, j - 1)], fused=fused),
                    upsample2x(self.convs[f"diag_conv_{i + 1}{j - 1}"](X[(i + 1, j - 1)], fused=fused)),
                ]
                if i + j != 4:
                    parts.append(upsample2x(self.convs[f"up_conv_{i + 1}{j}"](X[(i + 1, j)], fused=fused)))
                X[(i, j)] = _run_seq(self.convs[f"in_conv_{i}{j}"], torch.cat(parts, 1), fused)
                if all_heads or i + j == 4:
                    out[f"log_depth_s{i}"] = self._head(i, X[(i, j)], fused, fp32_heads)
            # free nodes no longer needed (column j-1 is consumed)
            for i in range(0, 5 - j + 1):
                X.pop((i, j - 1), None)
        return {f"log_depth_s{i}": out[f"log_depth_s{i}"] for i in (3, 2, 1, 0)}

    def _head(self, i: int, x: torch.Tensor, fused: bool, fp32: bool) -> torch.Tensor:
        if fp32 and torch.is_autocast_enabled(x.device.type):
            with torch.autocast(device_type=x.device.type, enabled=False):
                return _run_seq(self.convs[f"output_{i}"], x.float(), fused)
        return _run_seq(self.convs[f"output_{i}"], x, fused)
