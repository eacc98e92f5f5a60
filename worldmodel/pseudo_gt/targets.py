"""What stage 1 learns from: thresholded road targets and their masks, the masked loss, and the model inputs.

States arrive in probability space, ``(B, 6, H, W)`` (see ``perception.grid.Channel``); networks see road and
intensity mapped to [-1, 1] plus the observed mask, as the paper's encoders do.
"""

from __future__ import annotations

import torch
from torch import Tensor

from perception.grid import UNSEEN_ROAD, Channel
from worldmodel.errors import InvalidStateError
from worldmodel.pseudo_gt.config import NOT_ROAD_CONFIDENT, ROAD_CONFIDENT


def road_target(road: Tensor) -> tuple[Tensor, Tensor]:
    """Thresholded road target and its mask: > 0.75 -> 1, < 0.25 -> 0, everything between (unseen 0.5) masked."""
    confident_road = road > ROAD_CONFIDENT
    confident_not_road = road < NOT_ROAD_CONFIDENT
    target = confident_road.to(road.dtype)
    mask = (confident_road | confident_not_road).to(road.dtype)
    return target, mask


def confident_observed(state: Tensor) -> Tensor:
    """Cells observed with a confident road value (bool, ``(..., H, W)``): these keep their observation."""
    road = state[..., Channel.ROAD, :, :]
    observed = state[..., Channel.OBSERVED, :, :] > 0.5
    return observed & ((road > ROAD_CONFIDENT) | (road < NOT_ROAD_CONFIDENT))


def masked_mean(loss: Tensor, mask: Tensor) -> Tensor:
    """Sum(m * l) / (Sum(m) + 1): the reference's masked reduction; +1 keeps an all-masked batch finite (0)."""
    return (loss * mask).sum() / (mask.sum() + 1.0)


def per_cell_loss(pred: Tensor, target: Tensor, kind: str = "bce") -> Tensor:
    """Unreduced loss of road probability ``pred`` against a 0/1 ``target``: BCE or squared error."""
    if kind == "bce":
        return torch.nn.functional.binary_cross_entropy(pred.clamp(1e-6, 1 - 1e-6), target, reduction="none")
    if kind == "l2":
        return (pred - target) ** 2
    raise ValueError(f"unknown structure loss {kind!r}")


def structure_loss(pred: Tensor, road: Tensor, kind: str = "bce") -> Tensor:
    """Masked, thresholded loss of predicted road probability ``pred`` against observed ``road`` (same shape)."""
    target, mask = road_target(road)
    return masked_mean(per_cell_loss(pred, target, kind), mask)


def model_input(states: Tensor) -> Tensor:
    """``(B, 6, H, W)`` probability-space states to ``(B, 3, H, W)``: road and intensity in [-1, 1], observed."""
    road = states[:, Channel.ROAD] * 2 - 1
    intensity = states[:, Channel.INTENSITY] * 2 - 1
    observed = (states[:, Channel.OBSERVED] > 0.5).to(states.dtype)
    return torch.stack([road, intensity, observed], dim=1)


def future_half_state(x_past: Tensor, x_full: Tensor) -> Tensor:
    """What the future added: ``x_full`` with every cell the past observed reset to unseen.

    The buffer keeps past and full, not a future-only integration; the cells seen only after the present are
    the part of the future half-state that is known to differ from the past one, so they stand in for it.
    """
    seen_before = (x_past[:, Channel.OBSERVED] > 0.5).unsqueeze(1)
    unseen = torch.zeros_like(x_full)
    unseen[:, Channel.ROAD] = UNSEEN_ROAD
    return torch.where(seen_before, unseen, x_full)


def check_states(states: Tensor, grid_size: int, what: str) -> None:
    """Refuse states of the wrong shape, non-finite values or values outside [0, 1] (typed error)."""
    if states.ndim != 4 or states.shape[1] < 3 or states.shape[2:] != (grid_size, grid_size):
        raise InvalidStateError(f"{what}: expected (B, 6, {grid_size}, {grid_size}), got {tuple(states.shape)}")
    if not torch.isfinite(states).all():
        raise InvalidStateError(f"{what}: non-finite values")
    if states.min() < 0 or states.max() > 1:
        raise InvalidStateError(f"{what}: values outside [0, 1]")


def random_dihedral(states: list[Tensor], generator: torch.Generator) -> list[Tensor]:
    """One random 90-degree rotation and flip per batch, the same on every tensor and channel."""
    k = int(torch.randint(0, 4, (1,), generator=generator))
    flip = bool(torch.randint(0, 2, (1,), generator=generator))
    out = []
    for s in states:
        t = torch.rot90(s, k, dims=(-2, -1))
        out.append(torch.flip(t, dims=(-1,)) if flip else t)
    return out
