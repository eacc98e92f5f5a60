"""Output likelihoods p(x | z) over (road, intensity) in the model's [-1, 1] space.

Two are implemented; compare them with ``python benchmarks/bench_quality.py --likelihood dmol``:

* ``bernoulli-logistic`` (the default): road is a Bernoulli probability trained by cross-entropy against the
  soft Beta-mean target; intensity is a discretised logistic scored only on road cells (off road it is 0 by
  definition, so scoring it there would only teach the model the road mask twice). Sampling returns the road
  probability and the intensity mean: diversity comes from the latents, and the output is a real probability.
* ``dmol``: the paper's discretised mixture of logistics with intensity conditioned on road (PixelCNN++ style,
  mean_i += tanh(c) · road). Sampling draws every cell from the mixture, so road comes out as a sampled value.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from worldmodel.blocks import conv

_BINS = 255.0  # 8-bit discretisation of [-1, 1], as in PixelCNN++ / VDVAE


def discretised_logistic_logp(x: torch.Tensor, mean: torch.Tensor, log_scale: torch.Tensor) -> torch.Tensor:
    """log P(x) of a logistic discretised to 256 bins over [-1, 1]; the edge bins take the tails."""
    log_scale = log_scale.clamp(min=-7.0)
    centred = x - mean
    inv_s = torch.exp(-log_scale)
    plus_in = inv_s * (centred + 1.0 / _BINS)
    min_in = inv_s * (centred - 1.0 / _BINS)
    log_cdf_plus = plus_in - F.softplus(plus_in)
    log_one_minus_cdf_min = -F.softplus(min_in)
    cdf_delta = torch.sigmoid(plus_in) - torch.sigmoid(min_in)
    mid_in = inv_s * centred
    log_pdf_mid = mid_in - log_scale - 2.0 * F.softplus(mid_in)
    inner = torch.where(
        cdf_delta > 1e-5,
        torch.log(cdf_delta.clamp(min=1e-12)),
        log_pdf_mid - math.log(_BINS / 2),
    )
    return torch.where(x < -0.999, log_cdf_plus, torch.where(x > 0.999, log_one_minus_cdf_min, inner))


def _logistic(mean: torch.Tensor, log_scale: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    u = u.clamp(1e-5, 1.0 - 1e-5)
    return mean + torch.exp(log_scale) * (torch.log(u) - torch.log1p(-u))


class BernoulliLogisticHead(nn.Module):
    """Road: Bernoulli logit. Intensity: discretised logistic on road cells. 3 parameter channels."""

    n_uniforms = 0  # sampling is deterministic given the latents

    def __init__(self, width: int, stem: int = 1) -> None:
        super().__init__()
        self.stem = stem
        self.proj = conv(width, 3 * stem**2, 1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return _unfold(self.proj(features), self.stem)

    def nll(self, params: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Per-cell NLL (B, H, W) of ``target`` (B, 2, H, W) in [-1, 1]."""
        road_p = (target[:, 0] + 1.0) * 0.5
        road = F.binary_cross_entropy_with_logits(params[:, 0], road_p, reduction="none")
        on_road = (road_p > 0.5).to(params.dtype)
        intensity = -discretised_logistic_logp(target[:, 1], params[:, 1], params[:, 2])
        return road + on_road * intensity

    def sample(self, params: torch.Tensor, uniforms: torch.Tensor | None) -> torch.Tensor:
        """(B, 2, H, W) in [0, 1]: road probability and intensity."""
        road = torch.sigmoid(params[:, 0])
        intensity = ((params[:, 1].clamp(-1.0, 1.0) + 1.0) * 0.5).clamp(0.0, 1.0)
        return torch.stack([road, intensity], dim=1)


class LogisticMixtureHead(nn.Module):
    """Discretised mixture of ``k`` logistics over (road, intensity), intensity conditioned on road."""

    n_uniforms = 3  # component choice, road draw, intensity draw

    def __init__(self, width: int, k: int, stem: int = 1) -> None:
        super().__init__()
        self.k = k
        self.stem = stem
        self.proj = conv(width, 6 * k * stem**2, 1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return _unfold(self.proj(features), self.stem)

    def _split(self, params: torch.Tensor) -> tuple[torch.Tensor, ...]:
        b, _, h, w = params.shape
        p = params.view(b, 6, self.k, h, w)
        return p[:, 0], p[:, 1], p[:, 2], p[:, 3], p[:, 4], torch.tanh(p[:, 5])

    def nll(self, params: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        logits, mu_r, ls_r, mu_i, ls_i, coeff = self._split(params)
        road = target[:, 0:1]  # broadcast over the k components
        intensity = target[:, 1:2]
        lp_road = discretised_logistic_logp(road, mu_r, ls_r)
        lp_int = discretised_logistic_logp(intensity, mu_i + coeff * road, ls_i)
        log_mix = F.log_softmax(logits, dim=1)
        return -torch.logsumexp(log_mix + lp_road + lp_int, dim=1)

    def sample(self, params: torch.Tensor, uniforms: torch.Tensor | None) -> torch.Tensor:
        if uniforms is None:
            raise ValueError("the mixture head needs uniform noise to sample")
        logits, mu_r, ls_r, mu_i, ls_i, coeff = self._split(params)
        # Inverse-CDF choice of the component per cell.
        cdf = torch.softmax(logits, dim=1).cumsum(dim=1)
        choice = (cdf < uniforms[:, 0:1]).sum(dim=1, keepdim=True).clamp(max=self.k - 1)

        def pick(t: torch.Tensor) -> torch.Tensor:
            return t.gather(1, choice).squeeze(1)

        road = _logistic(pick(mu_r), pick(ls_r).clamp(min=-7.0), uniforms[:, 1]).clamp(-1.0, 1.0)
        mean_i = pick(mu_i) + pick(coeff) * road
        intensity = _logistic(mean_i, pick(ls_i).clamp(min=-7.0), uniforms[:, 2]).clamp(-1.0, 1.0)
        return (torch.stack([road, intensity], dim=1) + 1.0) * 0.5


OutputHead = BernoulliLogisticHead | LogisticMixtureHead


def _unfold(params: torch.Tensor, stem: int) -> torch.Tensor:
    """Per-cell parameters at the grid: the network's coarser map unfolded depth-to-space (pixel shuffle)."""
    return F.pixel_shuffle(params, stem) if stem > 1 else params


def build_head(likelihood: str, width: int, n_mixtures: int, stem: int = 1) -> OutputHead:
    if likelihood == "bernoulli-logistic":
        return BernoulliLogisticHead(width, stem)
    if likelihood == "dmol":
        return LogisticMixtureHead(width, n_mixtures, stem)
    raise ValueError(f"unknown likelihood {likelihood!r}")
