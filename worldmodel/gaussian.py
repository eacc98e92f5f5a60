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


def draw(
    mu: torch.Tensor, logsigma: torch.Tensor, eps: torch.Tensor, temperature: torch.Tensor | float = 1.0
) -> torch.Tensor:
    """``mu + temperature · sigma · eps`` with ``eps`` drawn by the caller (so draws are seeded per sample)."""
    return mu + torch.exp(logsigma) * eps * temperature
