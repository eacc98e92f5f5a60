"""The VDVAE bottleneck block (GELU → 1×1 → 3×3 → 3×3 → 1×1) and channel matching between resolutions."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def conv(in_ch: int, out_ch: int, kernel: int, zero: bool = False, scale: float = 1.0) -> nn.Conv2d:
    """A same-padded convolution; ``zero`` starts it at zero, ``scale`` shrinks its initial weights."""
    layer = nn.Conv2d(in_ch, out_ch, kernel, padding=kernel // 2)
    with torch.no_grad():
        if zero:
            layer.weight.zero_()
            assert layer.bias is not None
            layer.bias.zero_()
        elif scale != 1.0:
            layer.weight.mul_(scale)
    return layer


class Block(nn.Module):
    """Bottleneck block: ``out_ch`` channels from ``in_ch`` via ``mid_ch``, optionally residual and pooled.

    ``out_scale`` multiplies the last convolution's initial weights: sqrt(1 / n_blocks) for residual blocks, so the
    variance of a deep stack stays bounded at initialisation (VDVAE). 3×3 kernels only above 2×2 resolution.
    """

    def __init__(
        self,
        in_ch: int,
        mid_ch: int,
        out_ch: int,
        *,
        residual: bool,
        use_3x3: bool,
        down_rate: int | None = None,
        zero_last: bool = False,
        out_scale: float = 1.0,
    ) -> None:
        super().__init__()
        if residual and in_ch != out_ch:
            raise ValueError("a residual block needs equal input and output widths")
        k = 3 if use_3x3 else 1
        self.residual = residual
        self.down_rate = down_rate
        self.c1 = conv(in_ch, mid_ch, 1)
        self.c2 = conv(mid_ch, mid_ch, k)
        self.c3 = conv(mid_ch, mid_ch, k)
        self.c4 = conv(mid_ch, out_ch, 1, zero=zero_last, scale=out_scale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.after_first(self.c1(F.gelu(x)))
        out = x + h if self.residual else h
        if self.down_rate is not None:
            out = F.avg_pool2d(out, kernel_size=self.down_rate, stride=self.down_rate)
        return out

    def after_first(self, h: torch.Tensor, first_output: int = 0) -> torch.Tensor:
        """The block from the first convolution's output on (no residual, no pooling).

        ``first_output`` > 0 computes only the last convolution's output channels from that index on: sampling
        needs the prior block's state update, not its mean and scale.
        """
        h = self.c2(F.gelu(h))
        h = self.c3(F.gelu(h))
        if first_output == 0:
            return self.c4(F.gelu(h))
        bias = self.c4.bias[first_output:] if self.c4.bias is not None else None
        return F.conv2d(F.gelu(h), self.c4.weight[first_output:], bias)

    def first_split(self, gelu_x: torch.Tensor, split: int) -> torch.Tensor:
        """The first convolution over input channels ``[:split]`` only, given their GELU, without the bias.

        With :meth:`first_rest` this splits ``c1(gelu(cat([x, a])))`` into a part per sample and a part per
        conditioning state, which sampling computes once and broadcasts (the convolution is linear).
        """
        return F.conv2d(gelu_x, self.c1.weight[:, :split])

    def first_rest(self, a: torch.Tensor, split: int) -> torch.Tensor:
        """The first convolution over input channels ``[split:]`` (from their pre-GELU values), plus the bias."""
        return F.conv2d(F.gelu(a), self.c1.weight[:, split:], self.c1.bias)


def match_width(x: torch.Tensor, width: int) -> torch.Tensor:
    """Zero-pad or truncate channels to ``width`` (parameter-free, as VDVAE does between resolutions)."""
    channels = x.shape[1]
    if channels == width:
        return x
    if channels > width:
        return x[:, :width]
    return F.pad(x, (0, 0, 0, 0, 0, width - channels))


def residual_scale(n_blocks: int) -> float:
    return math.sqrt(1.0 / max(n_blocks, 1))
