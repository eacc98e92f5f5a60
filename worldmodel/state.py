"""World states at the model boundary: validation, and the mapping from probability space to model inputs.

Two input layouts are accepted: the perception layout (6, H, W) (``perception.grid.Channel``) and the compact
(3, H, W) layout (road, intensity, observed). Both keep road, intensity and observed as their first three
channels, so the compact layout is the perception layout's first three channels. Values are in [0, 1]; cells
with observed < 0.5 count as unseen and reach the model as road 0.5, intensity 0, mask 0 whatever they hold.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from perception.grid import N_CHANNELS, UNSEEN_ROAD, Channel
from worldmodel.errors import InvalidStateError

ACCEPTED_CHANNELS = (3, N_CHANNELS)


def validate_state(state: object, grid_size: int, what: str = "state") -> NDArray[np.float32]:
    """Check one (C, H, W) state and return it as float32; :class:`InvalidStateError` says what is wrong."""
    if not isinstance(state, np.ndarray):
        raise InvalidStateError(f"{what} must be a numpy array, got {type(state).__name__}")
    if state.dtype.kind not in "fiu":
        raise InvalidStateError(f"{what} must hold numbers, got dtype {state.dtype}")
    if state.ndim != 3:
        raise InvalidStateError(f"{what} must have shape (C, H, W), got {state.shape}")
    channels, height, width = state.shape
    if channels not in ACCEPTED_CHANNELS:
        raise InvalidStateError(
            f"{what} has {channels} channels; expected 6 (perception layout) or 3 (road, intensity, observed)"
        )
    if height != grid_size or width != grid_size:
        raise InvalidStateError(f"{what} is {height}x{width}; this model's grid is {grid_size}x{grid_size}")
    out = np.asarray(state, dtype=np.float32)
    if not np.isfinite(out).all():
        raise InvalidStateError(f"{what} holds NaN or infinite values")
    low, high = float(out.min()), float(out.max())
    if low < 0.0 or high > 1.0:
        raise InvalidStateError(f"{what} values must lie in [0, 1] (probability space); got [{low:.3g}, {high:.3g}]")
    return out


def observed_mask(states: NDArray[np.floating]) -> NDArray[np.bool_]:
    """(…, C, H, W) → (…, H, W) booleans: cells that were observed."""
    return np.asarray(states[..., Channel.OBSERVED, :, :] > 0.5)


def partial_input(states: NDArray[np.floating]) -> NDArray[np.float32]:
    """(B, C, H, W) probability-space states → (B, 3, H, W) model input in [-1, 1]: road, intensity, mask."""
    seen = observed_mask(states)
    road = np.where(seen, states[:, Channel.ROAD], UNSEEN_ROAD)
    intensity = np.where(seen, states[:, Channel.INTENSITY], 0.0)
    stacked = np.stack([road, intensity, seen.astype(np.float32)], axis=1)
    return (2.0 * stacked - 1.0).astype(np.float32)


def target_input(targets: NDArray[np.floating], mask: NDArray[np.bool_]) -> NDArray[np.float32]:
    """Training targets (B, C≥2, H, W) and the cells that carry loss (B, H, W) → (B, 3, H, W) in [-1, 1]."""
    road = np.where(mask, targets[:, Channel.ROAD], UNSEEN_ROAD)
    intensity = np.where(mask, targets[:, Channel.INTENSITY], 0.0)
    stacked = np.stack([road, intensity, mask.astype(np.float32)], axis=1)
    return (2.0 * stacked - 1.0).astype(np.float32)
