"""The exponential moving average of the weights: the copy that serves and gets evaluated."""

from __future__ import annotations

import copy

import torch
from torch import nn


def make_ema(model: nn.Module) -> nn.Module:
    """A frozen copy of ``model`` to average into."""
    ema = copy.deepcopy(model)
    ema.requires_grad_(False)
    ema.eval()
    return ema


def ema_rate(target_rate: float, updates: int) -> float:
    """The rate for the next update after ``updates`` applied ones.

    A fixed 0.999 would leave a fresh 300-step run's EMA three-quarters at its random initialisation, so the
    rate warms up as (1 + n) / (10 + n) until it reaches ``target_rate`` (about 1000 updates for 0.999).
    """
    return min(target_rate, (1.0 + updates) / (10.0 + updates))


@torch.no_grad()
def update_ema(ema: nn.Module, model: nn.Module, rate: float) -> None:
    """ema ← rate · ema + (1 − rate) · model, over all parameters."""
    ema_params: list[torch.Tensor] = list(ema.parameters())
    params: list[torch.Tensor] = [p.detach() for p in model.parameters()]
    torch._foreach_lerp_(ema_params, params, 1.0 - rate)
