"""The network: oracle encoder, posterior-matching encoder, top-down decoder and output likelihood.

Training loss per sample, in nats per grid cell (the ELBO divided by H·W):
``(Σ_cells mask · NLL(target) + Σ_k KL(q_θ ‖ p) + w · Σ_k KL(q_θ ‖ q_ψ)) / (H · W)``.
The mask removes target cells nobody observed (when the target is x_full rather than x_star), so the model is
never taught that unseen cells are "0.5"; KL is normalised by the same H·W so the bound stays a bound.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from worldmodel.decoder import Decoder
from worldmodel.encoder import Encoder
from worldmodel.likelihood import build_head
from worldmodel.noise import SampleNoise
from worldmodel.presets import ModelConfig


@dataclass
class LossTerms:
    """Per-sample terms (B,), nats per cell; ``loss`` is what is minimised."""

    loss: torch.Tensor
    nll: torch.Tensor
    kl_prior: torch.Tensor
    kl_match: torch.Tensor


class HierarchicalVAE(nn.Module):
    """VDVAE with a second, partial-observation encoder trained by posterior matching (PAPER_NOTES §4)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.oracle_encoder = Encoder(config)
        self.partial_encoder = Encoder(config)
        self.decoder = Decoder(config)
        self.head = build_head(config.likelihood, self.decoder.out_width, config.n_mixtures, config.stem)

    def latent_shapes(self) -> list[tuple[int, int, int]]:
        return self.decoder.latent_shapes()

    @property
    def n_uniforms(self) -> int:
        return int(self.head.n_uniforms)

    def forward(
        self,
        x_partial: torch.Tensor,
        x_target: torch.Tensor,
        eps: list[torch.Tensor],
        match_weight: float = 1.0,
        detach_oracle: bool = False,
    ) -> LossTerms:
        """Inputs (B, 3, H, W) in [-1, 1]: (road, intensity, observed) and (road, intensity, target mask)."""
        acts_oracle = self.oracle_encoder(x_target)
        acts_partial = self.partial_encoder(x_partial)
        features, kls = self.decoder.forward_train(acts_oracle, acts_partial, eps, detach_oracle)
        params = self.head(features)
        mask = (x_target[:, 2] > 0).to(params.dtype)
        cells = float(x_target.shape[-1] * x_target.shape[-2])
        nll = (self.head.nll(params, x_target[:, :2]) * mask).sum(dim=(1, 2)) / cells
        kl_prior = torch.stack([k.prior for k in kls]).sum(dim=0) / cells
        kl_match = torch.stack([k.match for k in kls]).sum(dim=0) / cells
        return LossTerms(loss=nll + kl_prior + match_weight * kl_match, nll=nll, kl_prior=kl_prior, kl_match=kl_match)

    def encode_partial(self, x_partial: torch.Tensor) -> dict[int, torch.Tensor]:
        return dict(self.partial_encoder(x_partial))

    def decode_samples(
        self,
        acts_partial: dict[int, torch.Tensor],
        index: torch.Tensor,
        noise: SampleNoise,
        temperature: torch.Tensor,
        group_bytes: int | None = None,
    ) -> torch.Tensor:
        """(n, 2, H, W) in [0, 1], sample j conditioned on row ``index[j]`` of the encoded partial states.

        ``group_bytes`` bounds the decoder state of one group of samples (see :meth:`Decoder.forward_sample`);
        the output head runs per group too, so the full-resolution features of all samples never coexist.
        """
        grid = self.config.grid_size
        out = temperature.new_empty(int(index.shape[0]), 2, grid, grid)
        groups = self.decoder.forward_sample(acts_partial, index, noise.latents, temperature, group_bytes)
        for start, stop, features in groups:
            uniforms = noise.uniforms[start:stop] if noise.uniforms is not None else None
            out[start:stop] = self.head.sample(self.head(features), uniforms)
        return out
