"""The bottom-up encoder: a stack of residual blocks giving one activation per resolution.

The world model holds two of the same shape: the oracle encoder over the training target and the
posterior-matching encoder over the partial observation (road, intensity, observed mask).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from worldmodel.blocks import Block, conv, match_width, residual_scale
from worldmodel.presets import ModelConfig

IN_CHANNELS = 3  # road, intensity, mask — all mapped to [-1, 1]


class Encoder(nn.Module):
    """Input (B, 3, H, W) in [-1, 1] to ``{resolution: activation}`` (the last activation at each resolution)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        layers = config.encoder_layers
        self.widths = config.width_map
        self.stem = config.stem
        self.in_conv = conv(IN_CHANNELS * self.stem**2, self.widths[config.network_grid], 3)
        scale = residual_scale(len(layers))
        self.blocks = nn.ModuleList(
            Block(
                self.widths[layer.resolution],
                int(self.widths[layer.resolution] * config.bottleneck),
                self.widths[layer.resolution],
                residual=True,
                use_3x3=layer.resolution > 2,
                down_rate=layer.down_rate,
                out_scale=scale,
            )
            for layer in layers
        )

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        """The first activation: the space-to-depth fold (when the stem is over 1), then the input convolution."""
        if self.stem > 1:
            x = F.pixel_unshuffle(x, self.stem)
        return self.in_conv(x)

    def forward(self, x: torch.Tensor) -> dict[int, torch.Tensor]:
        h = self.embed(x)
        activations = {h.shape[-1]: h}
        for block in self.blocks:
            h = block(h)
            res = h.shape[-1]
            h = match_width(h, self.widths[res])
            activations[res] = h
        return activations
