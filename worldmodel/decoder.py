"""The top-down decoder: latent blocks from 1×1 up to the grid, each with a prior p(z_k | z_>k), the oracle
posterior q_θ(z_k | z_>k, x_target) and the posterior-matching head q_ψ(z_k | z_>k, x_past).

Training draws z from q_θ and scores KL(q_θ ‖ p) and KL(q_θ ‖ q_ψ) per block; sampling draws z from q_ψ.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from worldmodel.blocks import Block, conv, match_width, residual_scale
from worldmodel.gaussian import draw, gaussian_kl
from worldmodel.layer_strings import DecoderLayer
from worldmodel.presets import ModelConfig

# (start, stop, features): decoder output for samples start..stop-1 of a sampling call.
Group = tuple[int, int, torch.Tensor]


@dataclass
class BlockKL:
    """Per-sample KL sums of one decoder block, in nats: (B,) tensors."""

    prior: torch.Tensor
    match: torch.Tensor


@dataclass(frozen=True)
class _SampleInputs:
    """What every block of one sampling pass reads: the encoder's activations of the partial states, which state
    each sample is conditioned on, the noise of each block, the temperatures, and the group size bound."""

    acts_partial: dict[int, torch.Tensor]
    index: torch.Tensor
    eps: list[torch.Tensor]
    temperature: torch.Tensor
    group_bytes: int | None


class DecoderBlock(nn.Module):
    """One latent layer at ``layer.resolution``."""

    def __init__(self, config: ModelConfig, layer: DecoderLayer, n_blocks: int) -> None:
        super().__init__()
        self.resolution = layer.resolution
        self.mixin = layer.mixin
        self.zdim = config.zdim
        width = config.width_map[layer.resolution]
        self.width = width
        mid = int(width * config.bottleneck)
        use_3x3 = layer.resolution > 2
        scale = residual_scale(n_blocks)
        self.oracle = Block(2 * width, mid, 2 * self.zdim, residual=False, use_3x3=use_3x3)
        self.partial = Block(2 * width, mid, 2 * self.zdim, residual=False, use_3x3=use_3x3)
        # The prior starts at N(0, 1) and adds nothing to the state (zero last layer), as in VDVAE.
        self.prior = Block(width, mid, 2 * self.zdim + width, residual=False, use_3x3=use_3x3, zero_last=True)
        self.z_proj = conv(self.zdim, width, 1, scale=scale)
        self.resnet = Block(width, mid, width, residual=True, use_3x3=use_3x3, out_scale=scale)

    def group_size(self, group_bytes: int | None, element_size: int) -> int | None:
        """Most samples whose state at this block fits ``group_bytes`` (at least 1); None when unbounded."""
        if group_bytes is None:
            return None
        return max(1, group_bytes // (self.width * self.resolution**2 * element_size))

    def _inputs(self, states: dict[int, torch.Tensor], batch: int, like: torch.Tensor) -> torch.Tensor:
        x = states.get(self.resolution)
        if x is None:
            x = like.new_zeros(batch, self.width, self.resolution, self.resolution)
        elif x.shape[0] != batch:
            x = x.expand(batch, -1, -1, -1)
        if self.mixin is not None:
            low = match_width(states[self.mixin], self.width)
            x = x + F.interpolate(low, scale_factor=self.resolution // self.mixin, mode="nearest")
        return x

    def _prior(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        feats = self.prior(x)
        z = self.zdim
        return feats[:, :z], feats[:, z : 2 * z], feats[:, 2 * z :]

    def forward_train(
        self,
        states: dict[int, torch.Tensor],
        acts_oracle: torch.Tensor,
        acts_partial: torch.Tensor,
        eps: torch.Tensor,
        detach_oracle: bool,
    ) -> BlockKL:
        """Advance ``states`` with z ~ q_θ; returns this block's per-sample KL terms."""
        batch = acts_oracle.shape[0]
        x = self._inputs(states, batch, acts_oracle)
        q_mu, q_logsigma = self.oracle(torch.cat([x, acts_oracle], dim=1)).chunk(2, dim=1)
        m_mu, m_logsigma = self.partial(torch.cat([x, acts_partial], dim=1)).chunk(2, dim=1)
        p_mu, p_logsigma, x_prior = self._prior(x)
        kl_prior = gaussian_kl(q_mu, q_logsigma, p_mu, p_logsigma).sum(dim=(1, 2, 3))
        if detach_oracle:
            kl_match = gaussian_kl(q_mu.detach(), q_logsigma.detach(), m_mu, m_logsigma)
        else:
            kl_match = gaussian_kl(q_mu, q_logsigma, m_mu, m_logsigma)
        z = draw(q_mu, q_logsigma, eps)
        x = self.resnet(x + x_prior + self.z_proj(z))
        states[self.resolution] = x
        return BlockKL(prior=kl_prior, match=kl_match.sum(dim=(1, 2, 3)))

    def forward_sample(
        self,
        states: dict[int, torch.Tensor],
        acts_partial: torch.Tensor,
        index: torch.Tensor,
        eps: torch.Tensor,
        temperature: torch.Tensor,
    ) -> None:
        """Advance ``states`` with z ~ q_ψ(z | z_>k, x_past), its spread scaled by ``temperature`` (B, 1, 1, 1).

        ``acts_partial`` holds one row per conditioning state and ``index`` says which row each sample reads.
        Equal to the training path's blocks, regrouped so that no work is repeated per sample: the q_ψ head's
        first 1×1 convolution is linear, so its half over the encoder activations is computed once per state
        and broadcast; GELU(x) is shared by the q_ψ and prior heads; the prior's mean and scale, unused here,
        are not computed. It equals the plain blocks (``tests/worldmodel/test_architecture.py`` checks it) and
        samples markedly faster on the CPU (``docs/measurements.md``).
        """
        batch = eps.shape[0]
        x = self._inputs(states, batch, eps)
        gelu_x = F.gelu(x)
        per_state = self.partial.first_rest(acts_partial, self.width)
        if per_state.shape[0] > 1:  # a merged request: each sample reads its own state's row
            per_state = per_state.index_select(0, index)
        per_sample = self.partial.first_split(gelu_x, self.width) + per_state  # one state: broadcast, no copy
        m_mu, m_logsigma = self.partial.after_first(per_sample).chunk(2, dim=1)
        x_prior = self.prior.after_first(self.prior.c1(gelu_x), first_output=2 * self.zdim)
        z = draw(m_mu, m_logsigma, eps, temperature)
        states[self.resolution] = self.resnet(x + x_prior + self.z_proj(z))


class Decoder(nn.Module):
    """The stack of :class:`DecoderBlock` with learned start states, ending in the grid-resolution features."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        layers = config.decoder_layers
        widths = config.width_map
        self.grid_size = config.network_grid  # the finest resolution; the head unfolds the stem
        self.zdim = config.zdim
        self.blocks = nn.ModuleList(DecoderBlock(config, layer, len(layers)) for layer in layers)
        # The same blocks, typed (ModuleList items are plain Modules to the type checker).
        self._typed_blocks: list[DecoderBlock] = list(self.blocks)  # type: ignore[arg-type]
        resolutions = sorted({layer.resolution for layer in layers})
        self.bias = nn.ParameterDict(
            {str(r): nn.Parameter(torch.zeros(1, widths[r], r, r)) for r in resolutions if r <= config.no_bias_above}
        )
        self.out_width = widths[config.network_grid]

    def latent_shapes(self) -> list[tuple[int, int, int]]:
        """Shape (zdim, res, res) of each block's latent, in decoding order."""
        return [(self.zdim, b.resolution, b.resolution) for b in self._typed_blocks]

    def _start(self) -> dict[int, torch.Tensor]:
        return {int(r): p for r, p in self.bias.items()}

    def forward_train(
        self,
        acts_oracle: dict[int, torch.Tensor],
        acts_partial: dict[int, torch.Tensor],
        eps: list[torch.Tensor],
        detach_oracle: bool = False,
    ) -> tuple[torch.Tensor, list[BlockKL]]:
        states = self._start()
        kls = []
        for block, e in zip(self._typed_blocks, eps, strict=True):
            res = block.resolution
            kls.append(block.forward_train(states, acts_oracle[res], acts_partial[res], e, detach_oracle))
        return states[self.grid_size], kls

    def forward_sample(
        self,
        acts_partial: dict[int, torch.Tensor],
        index: torch.Tensor,
        eps: list[torch.Tensor],
        temperature: torch.Tensor,
        group_bytes: int | None = None,
    ) -> Iterator[Group]:
        """Decode one sample per entry of ``index`` (which row of ``acts_partial`` it is conditioned on).

        Yields ``(start, stop, features)`` for consecutive groups of samples. Without ``group_bytes`` there is one
        group. With it, the samples are split, depth first, before any block whose state for the current group
        would exceed that many bytes: the coarse blocks, whose tiny maps leave per-operation overhead dominant,
        run over all samples at once, and the fine ones in groups whose maps stay in the CPU's cache through the
        block's chain of convolutions and element-wise passes.
        """
        inputs = _SampleInputs(acts_partial, index, eps, temperature, group_bytes)
        yield from self._decode(inputs, self._start(), 0, int(index.shape[0]), 0)

    def _decode(
        self, inputs: _SampleInputs, states: dict[int, torch.Tensor], start: int, stop: int, first: int
    ) -> Iterator[Group]:
        """Samples ``start:stop`` from block ``first`` on, splitting into groups where ``group_bytes`` says.

        A method, not a closure in ``forward_sample``: a nested function that calls itself holds itself in its own
        closure cell, a reference cycle that kept every call's activations and the model (through ``self``) alive
        until the next full garbage collection; on a serving API that was minutes and a model per hot swap."""
        blocks = self._typed_blocks
        count = stop - start
        for i in range(first, len(blocks)):
            block = blocks[i]
            size = block.group_size(inputs.group_bytes, inputs.eps[i].element_size())
            if size is not None and count > size:
                for s in range(start, stop, size):
                    e = min(s + size, stop)
                    # Per-sample states are sliced; the learned start states (batch 1) broadcast as they are.
                    sub = {r: t[s - start : e - start] if t.shape[0] == count else t for r, t in states.items()}
                    yield from self._decode(inputs, sub, s, e, i)
                return
            a = inputs.acts_partial[block.resolution]
            index, eps, temperature = inputs.index, inputs.eps[i], inputs.temperature
            block.forward_sample(states, a, index[start:stop], eps[start:stop], temperature[start:stop])
        yield start, stop, states[self.grid_size]
