"""Composition of the pseudo ground truth x_star from x_full, the structure prediction and the inpainted texture.

Rules (PAPER_NOTES.md section 3):
- a cell observed with a confident road value (> 0.75 or < 0.25) keeps its observation, every channel;
- every other cell takes the thresholded structure prediction (road 1 where p > 0.5, else 0);
- intensity: the observation where the cell was observed, the inpainted texture only on road never observed,
  0 off road; the other channels keep x_full (0 where never observed);
- OBSERVED of x_star is 1 wherever the cell now carries a confident value, which after thresholding is every
  cell: x_star is a complete world, so a model trained on it is supervised everywhere.
"""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from perception.grid import N_CHANNELS, Channel
from worldmodel.errors import InvalidStateError
from worldmodel.pseudo_gt.config import NOT_ROAD_CONFIDENT, ROAD_CONFIDENT
from worldmodel.pseudo_gt.targets import confident_observed
from worldmodel.pseudo_gt.texture import TextureInputs

STRUCTURE_THRESHOLD = 0.5


def completed_structure(x_full: Tensor, structure_prob: Tensor) -> TextureInputs:
    """Binary completed road and the texture masks for ``(B, 6, H, W)`` states and ``(B, H, W)`` predictions."""
    road_full = x_full[:, Channel.ROAD]
    observed = x_full[:, Channel.OBSERVED] > 0.5
    confident = confident_observed(x_full)
    road = torch.where(confident, road_full > ROAD_CONFIDENT, structure_prob > STRUCTURE_THRESHOLD)
    dtype = x_full.dtype
    m_real = (road & observed).to(dtype)
    m_fake = (road & ~observed).to(dtype)
    return TextureInputs(road.to(dtype), x_full[:, Channel.INTENSITY] * m_real, m_real, m_fake)


def compose_x_star(
    x_full: NDArray[np.float32], structure_prob: NDArray[np.float32], texture: NDArray[np.float32]
) -> NDArray[np.float32]:
    """x_star ``(6, H, W)`` (or ``(B, 6, H, W)``) from x_full, road probability and inpainted intensity.

    ``structure_prob`` and ``texture`` have x_full's shape without the channel axis; values in [0, 1].
    """
    x_full = np.asarray(x_full, dtype=np.float32)
    if x_full.ndim not in (3, 4) or x_full.shape[-3] != N_CHANNELS:
        raise InvalidStateError(f"x_full must be (6, H, W) or (B, 6, H, W), got {x_full.shape}")
    plane = x_full.shape[:-3] + x_full.shape[-2:]
    if np.shape(structure_prob) != plane or np.shape(texture) != plane:
        raise InvalidStateError(
            f"structure {np.shape(structure_prob)} and texture {np.shape(texture)} must both be {plane}"
        )
    road = x_full[..., Channel.ROAD, :, :]
    observed = x_full[..., Channel.OBSERVED, :, :] > 0.5
    confident = observed & ((road > ROAD_CONFIDENT) | (road < NOT_ROAD_CONFIDENT))
    road_pred = (np.asarray(structure_prob) > STRUCTURE_THRESHOLD).astype(np.float32)
    intensity = np.where(observed, x_full[..., Channel.INTENSITY, :, :], np.asarray(texture, np.float32)) * road_pred

    x_star = x_full.copy()
    x_star[..., Channel.ROAD, :, :] = np.where(confident, road, road_pred)
    x_star[..., Channel.INTENSITY, :, :] = np.where(confident, x_full[..., Channel.INTENSITY, :, :], intensity)
    x_star[..., Channel.OBSERVED, :, :] = 1.0
    return x_star
