"""The texture model: a U-Net that inpaints road intensity and an element-wise U-Net discriminator.

The generator fills intensity on road that was never observed; the discriminator gives one real/fake logit per
cell (as in U-Net GAN), trained to tell observed road from generated road. Only the generator runs at inference.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor, nn

from worldmodel.pseudo_gt.config import TextureConfig
from worldmodel.pseudo_gt.targets import masked_mean


def _block(c_in: int, c_out: int, stride: int, slope: float, norm: bool) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=not norm)]
    if norm:
        layers.append(nn.BatchNorm2d(c_out))
    layers.append(nn.LeakyReLU(slope))
    return nn.Sequential(*layers)


class UNet(nn.Module):
    """Encoder-decoder with skip connections at every level; ``depth`` stride-2 levels."""

    def __init__(self, c_in: int, c_out: int, width: int, depth: int, max_width: int, slope: float, norm: bool):
        super().__init__()
        widths = [min(width * 2**i, max_width) for i in range(depth + 1)]
        self.stem = nn.Sequential(_block(c_in, widths[0], 1, slope, norm), _block(widths[0], widths[0], 1, slope, norm))
        self.down = nn.ModuleList(
            nn.Sequential(
                _block(widths[i], widths[i + 1], 2, slope, norm), _block(widths[i + 1], widths[i + 1], 1, slope, norm)
            )
            for i in range(depth)
        )
        self.up = nn.ModuleList(
            nn.Sequential(
                _block(widths[i + 1] + widths[i], widths[i], 1, slope, norm),
                _block(widths[i], widths[i], 1, slope, norm),
            )
            for i in range(depth - 1, -1, -1)
        )
        self.out = nn.Conv2d(widths[0], c_out, 1)

    def forward(self, x: Tensor) -> Tensor:
        h = self.stem(x)
        skips = [h]
        for block in self.down:
            h = block(h)
            skips.append(h)
        skips.pop()  # the bottleneck itself is not a skip
        for block in self.up:
            h = nn.functional.interpolate(h, scale_factor=2, mode="bilinear", align_corners=False)
            h = block(torch.cat([h, skips.pop()], dim=1))
        out: Tensor = self.out(h)
        return out


@dataclass
class TextureInputs:
    """One batch prepared for the texture model, all ``(B, H, W)`` float tensors."""

    road: Tensor  # completed structure, 0/1
    intensity: Tensor  # observed intensity on m_real, 0 elsewhere
    m_real: Tensor  # road and observed: intensity is known
    m_fake: Tensor  # road and never observed: intensity is to be inpainted
    noise: Tensor | None = None  # (B, noise_channels, H, W) N(0, 1), when the generator takes noise


def sample_noise(t: TextureInputs, channels: int, generator: torch.Generator | None = None) -> TextureInputs:
    """``t`` with fresh N(0, 1) noise planes drawn from ``generator`` (no-op for a noise-free generator)."""
    if channels == 0:
        return t
    b, h, w = t.road.shape
    # Drawn on the CPU (the trainer's generator lives there), then moved.
    noise = torch.randn((b, channels, h, w), generator=generator).to(device=t.road.device, dtype=t.road.dtype)
    return replace(t, noise=noise)


def seeded_noise(t: TextureInputs, channels: int, seeds: list[int]) -> TextureInputs:
    """``t`` with noise planes drawn per sample from its own seed: the same sample gets the same noise whatever
    batch it is in, which keeps regeneration reproducible."""
    if channels == 0:
        return t
    _, h, w = t.road.shape
    planes = [torch.randn((channels, h, w), generator=torch.Generator().manual_seed(s)) for s in seeds]
    return replace(t, noise=torch.stack(planes).to(device=t.road.device, dtype=t.road.dtype))


class TextureGenerator(nn.Module):
    """Inpaints intensity: reads [road, intensity, m_real, m_fake] (road and intensity in [-1, 1]) and, when
    configured, ``noise_channels`` planes of noise."""

    def __init__(self, cfg: TextureConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c_in = 4 + cfg.noise_channels
        self.net = UNet(c_in, 1, cfg.gen_width, cfg.gen_depth, cfg.max_width, cfg.leaky_slope, norm=True)

    def forward(self, t: TextureInputs) -> Tensor:
        """Raw generated intensity in [0, 1] at every cell, ``(B, H, W)``."""
        planes = [t.road * 2 - 1, t.intensity * 2 - 1, t.m_real, t.m_fake]
        x = torch.stack(planes, dim=1)
        if self.cfg.noise_channels:
            if t.noise is None or t.noise.shape[1] != self.cfg.noise_channels:
                raise ValueError(f"this generator takes {self.cfg.noise_channels} noise planes (see sample_noise)")
            x = torch.cat([x, t.noise], dim=1)
        return torch.sigmoid(self.net(x)).squeeze(1)

    @staticmethod
    def compose(t: TextureInputs, generated: Tensor) -> Tensor:
        """Observed intensity where known, generated where inpainted, 0 off-road."""
        return t.m_real * t.intensity + t.m_fake * generated


class CellDiscriminator(nn.Module):
    """Element-wise discriminator: one real/fake logit per cell from [road, intensity] (both in [-1, 1]).

    No observed mask goes in: it would tell the discriminator the answer.
    """

    def __init__(self, cfg: TextureConfig) -> None:
        super().__init__()
        self.net = UNet(2, 1, cfg.disc_width, cfg.disc_depth, cfg.max_width, cfg.leaky_slope, norm=False)

    def forward(self, road: Tensor, intensity: Tensor) -> Tensor:
        out: Tensor = self.net(torch.stack([road * 2 - 1, intensity * 2 - 1], dim=1)).squeeze(1)
        return out


def discriminator_loss(disc: CellDiscriminator, t: TextureInputs, composed: Tensor) -> Tensor:
    """BCE of D's per-cell logit against m_real, over predicted road cells."""
    logits = disc(t.road, composed.detach())
    bce = nn.functional.binary_cross_entropy_with_logits(logits, t.m_real, reduction="none")
    return masked_mean(bce, t.road)


@dataclass
class GeneratorLosses:
    total: Tensor
    mse: Tensor
    adversarial: Tensor
    hole: Tensor


def generator_loss(
    disc: CellDiscriminator,
    t: TextureInputs,
    generated: Tensor,
    adv_weight: float,
    hole_truth: Tensor | None = None,
    hole_mask: Tensor | None = None,
    hole_weight: float = 0.0,
) -> GeneratorLosses:
    """Masked MSE on observed road + BCE(D, real) on inpainted road (+ MSE on hidden observed road, optional)."""
    mse = masked_mean((generated - t.intensity) ** 2, t.m_real)
    logits = disc(t.road, TextureGenerator.compose(t, generated))
    fooled = nn.functional.binary_cross_entropy_with_logits(logits, torch.ones_like(logits), reduction="none")
    adversarial = masked_mean(fooled, t.m_fake)
    hole = generated.new_zeros(())
    if hole_truth is not None and hole_mask is not None and hole_weight > 0:
        hole = masked_mean((generated - hole_truth) ** 2, hole_mask)
    return GeneratorLosses(mse + adv_weight * adversarial + hole_weight * hole, mse, adversarial, hole)
