"""Per-sample seeded noise for the latent draws.

Every sample in a batch gets its own generator, seeded from (run seed, step, global sample index) in training
and from (request seed, sample index) in sampling. So a sample's noise never depends on which batch, chunk,
process or merged request it happens to travel in: exact resume, DDP equivalence with one process, and
merged API requests equal to separate ones all follow from this.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch


def derive_seed(*parts: int) -> int:
    """A 63-bit seed mixed from integer parts (numpy's SeedSequence hashing; stable across platforms)."""
    words = np.random.SeedSequence([int(p) & 0xFFFFFFFFFFFFFFFF for p in parts]).generate_state(2, np.uint32)
    return (int(words[0]) << 31) ^ int(words[1])


@dataclass
class SampleNoise:
    """Standard normal latent noise, one (B, zdim, r, r) tensor per decoder block, plus optional uniforms."""

    latents: list[torch.Tensor]
    uniforms: torch.Tensor | None


def draw_noise(
    seeds: Sequence[int],
    latent_shapes: Sequence[tuple[int, int, int]],
    device: torch.device,
    uniform_shape: tuple[int, int, int] | None = None,
) -> SampleNoise:
    """Draw noise for ``len(seeds)`` samples; sample i's values depend on ``seeds[i]`` alone."""
    sizes = [int(np.prod(s)) for s in latent_shapes]
    total = sum(sizes)
    n = len(seeds)
    flat = torch.empty(n, total, device=device)
    uni = torch.empty(n, int(np.prod(uniform_shape)), device=device) if uniform_shape else None
    gen = torch.Generator(device=device)
    for i, seed in enumerate(seeds):
        gen.manual_seed(int(seed))
        torch.randn(total, generator=gen, device=device, out=flat[i])
        if uni is not None:
            torch.rand(uni.shape[1], generator=gen, device=device, out=uni[i])
    latents: list[torch.Tensor] = []
    offset = 0
    for shape, size in zip(latent_shapes, sizes, strict=True):
        latents.append(flat[:, offset : offset + size].view(n, *shape))
        offset += size
    uniforms = uni.view(n, *uniform_shape) if uni is not None and uniform_shape else None
    return SampleNoise(latents=latents, uniforms=uniforms)
