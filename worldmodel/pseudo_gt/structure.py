"""The structure model: a stochastic latent-variable predictor of road where even past + future saw nothing.

A shared conv encoder (BN + LeakyReLU, stride 2 down to 2x2, dense to a 128-d code) reads a partial state and,
through separate heads, gives ``h_past`` (for the decoder and the prior) or the oracle posterior q(z | x_full).
A learned prior with ``n_modes`` one-hot modes is trained by winner-takes-all KL; the decoder maps
[h_past, z] back to a road probability by bilinear upsampling and conv blocks.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from perception.grid import Channel
from worldmodel.pseudo_gt.config import StructureConfig
from worldmodel.pseudo_gt.targets import model_input, per_cell_loss, road_target, structure_loss


def conv_block(c_in: int, c_out: int, stride: int, slope: float) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.LeakyReLU(slope),
    )


def gaussian_kl(mu_q: Tensor, logvar_q: Tensor, mu_p: Tensor, logvar_p: Tensor) -> Tensor:
    """KL(q || p) of diagonal Gaussians, summed over the last dimension."""
    return 0.5 * (logvar_p - logvar_q + (logvar_q.exp() + (mu_q - mu_p) ** 2) / logvar_p.exp() - 1.0).sum(-1)


def winner_takes_all_kl(mu_q: Tensor, logvar_q: Tensor, mu_p: Tensor, logvar_p: Tensor) -> tuple[Tensor, Tensor]:
    """Per-sample KL to the closest prior mode, and that mode's index.

    ``mu_q``/``logvar_q`` are ``(B, Z)``, ``mu_p``/``logvar_p`` ``(B, K, Z)``. The winner is chosen without a
    gradient, and only the gathered KL enters the loss, so the other modes get exactly zero gradient.
    """
    kl_all = gaussian_kl(mu_q.unsqueeze(1), logvar_q.unsqueeze(1), mu_p, logvar_p)  # (B, K)
    winner = kl_all.detach().argmin(dim=1)
    return kl_all.gather(1, winner.unsqueeze(1)).squeeze(1), winner


class SharedEncoder(nn.Module):
    """Conv trunk to 2x2 and a dense layer to the code; also returns the feature map of every level."""

    def __init__(self, cfg: StructureConfig) -> None:
        super().__init__()
        self.stem = conv_block(cfg.in_channels, cfg.width(0), 1, cfg.leaky_slope)
        self.down = nn.ModuleList(
            nn.Sequential(
                conv_block(cfg.width(i), cfg.width(i + 1), 2, cfg.leaky_slope),
                conv_block(cfg.width(i + 1), cfg.width(i + 1), 1, cfg.leaky_slope),
            )
            for i in range(cfg.levels)
        )
        self.dense = nn.Sequential(nn.Linear(cfg.width(cfg.levels) * 4, cfg.code_dim), nn.LeakyReLU(cfg.leaky_slope))

    def forward(self, x: Tensor) -> tuple[Tensor, list[Tensor]]:
        h = self.stem(x)
        feats = [h]
        for block in self.down:
            h = block(h)
            feats.append(h)
        return self.dense(h.flatten(1)), feats


class StructureDecoder(nn.Module):
    """[h_past, z] -> 2x2 map -> (bilinear x2, two conv blocks) per level -> sigmoid road probability."""

    def __init__(self, cfg: StructureConfig) -> None:
        super().__init__()
        self.cfg = cfg
        top = cfg.width(cfg.levels)
        self.dense = nn.Sequential(nn.Linear(cfg.code_dim + cfg.z_dim, top * 4), nn.LeakyReLU(cfg.leaky_slope))
        self.up = nn.ModuleList()
        for level in range(cfg.levels - 1, -1, -1):
            c_in = cfg.width(level + 1) + (cfg.width(level) if cfg.skips else 0)
            self.up.append(
                nn.Sequential(
                    conv_block(c_in, cfg.width(level), 1, cfg.leaky_slope),
                    conv_block(cfg.width(level), cfg.width(level), 1, cfg.leaky_slope),
                )
            )
        self.out = nn.Conv2d(cfg.width(0), 1, 1)

    def forward(self, h_past: Tensor, z: Tensor, feats: list[Tensor]) -> Tensor:
        top = self.cfg.width(self.cfg.levels)
        x = self.dense(torch.cat([h_past, z], dim=1)).view(-1, top, 2, 2)
        for i, block in enumerate(self.up):
            x = nn.functional.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
            if self.cfg.skips:
                x = torch.cat([x, feats[self.cfg.levels - 1 - i]], dim=1)
            x = block(x)
        return torch.sigmoid(self.out(x)).squeeze(1)


@dataclass
class StructureLosses:
    """One training step's terms (tensors, so the total can be back-propagated)."""

    total: Tensor
    reconstruction: Tensor
    kl: Tensor
    winners: Tensor  # (B,) index of the prior mode that won each sample


class StructureModel(nn.Module):
    """Encoder with past/full heads, multimodal learned prior, decoder. Inputs are probability-space states."""

    def __init__(self, cfg: StructureConfig) -> None:
        super().__init__()
        self.cfg = cfg
        slope = cfg.leaky_slope
        self.encoder = SharedEncoder(cfg)
        self.past_head = nn.Sequential(nn.Linear(cfg.code_dim, cfg.code_dim), nn.LeakyReLU(slope))
        self.full_head = nn.Linear(cfg.code_dim, 2 * cfg.z_dim)  # oracle posterior q(z | x_full)
        self.prior = nn.Sequential(
            nn.Linear(cfg.code_dim + cfg.n_modes, cfg.prior_hidden),
            nn.LeakyReLU(slope),
            nn.Linear(cfg.prior_hidden, 2 * cfg.z_dim),
        )
        self.decoder = StructureDecoder(cfg)
        # How often each prior mode won during training: inference uses the most used mode, since with
        # winner-takes-all a fixed mode 0 may be one that never won and so never learned.
        self.register_buffer("mode_wins", torch.zeros(cfg.n_modes, dtype=torch.int64))

    def encode_past(self, states: Tensor) -> tuple[Tensor, list[Tensor]]:
        code, feats = self.encoder(model_input(states))
        return self.past_head(code), feats

    def posterior(self, x_full: Tensor) -> tuple[Tensor, Tensor]:
        code, _ = self.encoder(model_input(x_full))
        mu, logvar = self.full_head(code).chunk(2, dim=1)
        return mu, logvar.clamp(-10.0, 10.0)

    def prior_modes(self, h_past: Tensor) -> tuple[Tensor, Tensor]:
        """Prior parameters of every mode, ``(B, K, Z)`` each: the prior MLP on [h_past, one-hot y]."""
        b, k = h_past.shape[0], self.cfg.n_modes
        onehot = torch.eye(k, device=h_past.device, dtype=h_past.dtype).expand(b, k, k)
        inp = torch.cat([h_past.unsqueeze(1).expand(b, k, -1), onehot], dim=2)
        mu, logvar = self.prior(inp).chunk(2, dim=2)
        return mu, logvar.clamp(-10.0, 10.0)

    def losses(self, x_in: Tensor, x_full: Tensor, generator: torch.Generator | None = None) -> StructureLosses:
        """Reconstruct x_full's thresholded road from partial ``x_in`` with z from the oracle; WTA-KL the prior.

        ``x_in`` is ``(k * B, 6, H, W)``: k partial views (stacked batch-major) of the ``B`` states in ``x_full``.
        """
        if x_in.shape[0] % x_full.shape[0]:
            raise ValueError("x_in must hold a whole number of copies of the x_full batch")
        repeats = x_in.shape[0] // x_full.shape[0]
        h_past, feats = self.encode_past(x_in)
        # Several partial inputs may share one full state: encode it once, repeat its posterior.
        mu_q, logvar_q = (t.repeat(repeats, 1) for t in self.posterior(x_full))
        x_full = x_full.repeat(repeats, 1, 1, 1)
        eps = torch.randn(mu_q.shape, generator=generator, device=mu_q.device, dtype=mu_q.dtype)
        z = mu_q + eps * (0.5 * logvar_q).exp()
        pred = self.decoder(h_past, z, feats)
        reconstruction = structure_loss(pred, x_full[:, Channel.ROAD], self.cfg.loss)
        mu_p, logvar_p = self.prior_modes(h_past)
        kl, winners = winner_takes_all_kl(mu_q, logvar_q, mu_p, logvar_p)
        kl_mean = kl.mean()
        if self.training:
            wins: Tensor = self.mode_wins  # type: ignore[assignment]
            wins += torch.bincount(winners, minlength=self.cfg.n_modes)
        return StructureLosses(reconstruction + self.cfg.kl_weight * kl_mean, reconstruction, kl_mean, winners)

    def default_mode(self) -> int:
        """The mode inference decodes: the most used one in training (0 before any training).

        Measured on the pseudo-GT benchmark (3 seeds), picking instead the mode with the lowest
        :meth:`mode_losses` gave x_star IoU 0.481 / 0.144 / 0.348 against 0.469 / 0.144 / 0.438 for this rule.
        """
        wins: Tensor = self.mode_wins  # type: ignore[assignment]
        return int(wins.argmax()) if int(wins.sum()) > 0 else 0

    @torch.no_grad()
    def mode_losses(self, x_past: Tensor, x_full: Tensor) -> tuple[Tensor, Tensor]:
        """Summed loss of every prior mode, ``(K,)``, and the number of cells it is summed over.

        The task at inference is to predict road where the input saw nothing. Its stand-in on data without a
        ground truth: predict ``x_full``'s confident road on the cells ``x_full`` observed and ``x_past`` did
        not, from ``x_past`` alone, decoding each mode's prior mean.
        """
        h_past, feats = self.encode_past(x_past)
        mu_p, _ = self.prior_modes(h_past)
        target, confident = road_target(x_full[:, Channel.ROAD])
        hidden = (x_full[:, Channel.OBSERVED] > 0.5) & (x_past[:, Channel.OBSERVED] <= 0.5)
        mask = confident * hidden.to(confident.dtype)
        sums = []
        for k in range(self.cfg.n_modes):
            pred = self.decoder(h_past, mu_p[:, k], feats)
            sums.append((per_cell_loss(pred, target, self.cfg.loss) * mask).sum())
        return torch.stack(sums), mask.sum()

    @torch.no_grad()
    def predict(self, states: Tensor, mode: int | None = None) -> Tensor:
        """Road probability ``(B, H, W)`` for partial ``states``, decoded at the mean of one prior mode."""
        mode = self.default_mode() if mode is None else mode
        if not 0 <= mode < self.cfg.n_modes:
            raise ValueError(f"prior mode must be in [0, {self.cfg.n_modes}), got {mode}")
        h_past, feats = self.encode_past(states)
        mu_p, _ = self.prior_modes(h_past)
        out: Tensor = self.decoder(h_past, mu_p[:, mode], feats)
        return out
