"""Diagonal Gaussians parameterised by mean and log standard deviation: analytic KL and reparameterised draws."""

from __future__ import annotations

import torch


def gaussian_kl(
    mu_q: torch.Tensor, logsigma_q: torch.Tensor, mu_p: torch.Tensor, logsigma_p: torch.Tensor
) -> torch.Tensor:
    """Element-wise KL(q ‖ p) for diagonal Gaussians; ≥ 0, and exactly 0 where q and p coincide."""
    # KL = ½(σq²/σp² − 1 − ln σq²/σp²) + ½(μq − μp)²/σp². Written with expm1 so the variance part, which is
    # ≥ 0 in exact arithmetic, does not round to a negative value when σq ≈ σp.
    two_d = 2.0 * (logsigma_q - logsigma_p)
    mean_term = (mu_q - mu_p) ** 2 * torch.exp(-2.0 * logsigma_p)
    return 0.5 * (torch.expm1(two_d) - two_d) + 0.5 * mean_term


# The largest log standard deviation a draw uses. The priors are near unit scale and a trained posterior is
# tighter still, so a sane network never comes near it; a fine-tuned one shown a world unlike its data can
# answer with a huge one (sigma of 1e3-1e6 in a layer), and the draw, amplified through the layers below,
# reached inf and NaN in the sampled worlds. Capping the scale at ~20 prior sigmas keeps every draw finite.
LOGSIGMA_MAX = 3.0


def draw(
    mu: torch.Tensor, logsigma: torch.Tensor, eps: torch.Tensor, temperature: torch.Tensor | float = 1.0
) -> torch.Tensor:
    """``mu + temperature · sigma · eps`` with ``eps`` drawn by the caller (so draws are seeded per sample); sigma
    at most ``exp(LOGSIGMA_MAX)``."""
    return mu + torch.exp(logsigma.clamp(max=LOGSIGMA_MAX)) * eps * temperature
