"""Wire channels -> perception states: what a sampling request's arrays mean, checked for shape and range.

A client sends road probability (NaN or 0.5 where unseen), optionally intensity and an observed mask, either as
named (H, W) channels or stacked (C, H, W); both become the (6, H, W) probability-space state the world model
samples from. Decoding the body's bytes into arrays is the API's (``api.npy``); deciding what those arrays may
hold is here, so the batcher (``service.serving``) only ever sees valid states.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from perception.grid import N_CHANNELS, UNSEEN_ROAD, Channel
from worldmodel.errors import InvalidStateError


def partial_state(
    road: NDArray[Any],
    intensity: NDArray[Any] | None = None,
    observed: NDArray[Any] | None = None,
) -> NDArray[np.float32]:
    """Build a (6, H, W) state from the wire channels (each (H, W)).

    Road lies in [0, 1]; NaN marks an unseen cell (observed 0). When ``observed`` is not given, a cell counts as
    observed where road is not NaN and not exactly 0.5. Unseen cells get road 0.5 and intensity 0 whatever was
    sent. Intensity defaults to 0. Raises ``InvalidStateError`` naming the problem."""
    road = np.asarray(road)
    if road.ndim != 2 or road.shape[0] != road.shape[1]:
        raise InvalidStateError(f"road must be a square (H, W) array, got shape {road.shape}")
    shape = road.shape
    road = road.astype(np.float32)
    unseen_nan = np.isnan(road)
    if np.isinf(road).any():
        raise InvalidStateError("road holds infinite values")
    finite = road[~unseen_nan]
    if finite.size and (finite.min() < 0 or finite.max() > 1):
        raise InvalidStateError(f"road must lie in [0, 1]; got [{finite.min():.3g}, {finite.max():.3g}]")
    if observed is None:
        seen = ~unseen_nan & (road != UNSEEN_ROAD)
    else:
        obs = _channel(observed, "observed", shape)
        seen = (obs >= 0.5) & ~unseen_nan
    state = np.zeros((N_CHANNELS, *shape), dtype=np.float32)
    state[Channel.ROAD] = np.where(seen, road, UNSEEN_ROAD)
    if intensity is not None:
        state[Channel.INTENSITY] = np.where(seen, _channel(intensity, "intensity", shape), 0.0)
    state[Channel.OBSERVED] = seen
    return state


def stacked_state(stack: NDArray[Any]) -> NDArray[np.float32]:
    """A (C, H, W) array: C = 1 (road), 2 (road, intensity), 3 (road, intensity, observed) or 6 (the perception
    layout, whose first three channels are the same) → a (6, H, W) state by :func:`partial_state`."""
    stack = np.asarray(stack)
    if stack.ndim != 3 or stack.shape[0] not in (1, 2, 3, N_CHANNELS):
        raise InvalidStateError(f"a stacked state must be (C, H, W) with C in 1, 2, 3 or 6; got {stack.shape}")
    road = stack[Channel.ROAD]
    intensity = stack[Channel.INTENSITY] if stack.shape[0] > 1 else None
    observed = stack[Channel.OBSERVED] if stack.shape[0] > 2 else None
    return partial_state(road, intensity, observed)


def _channel(values: NDArray[Any], name: str, shape: tuple[int, ...]) -> NDArray[np.float32]:
    arr = np.asarray(values)
    if arr.shape != shape:
        raise InvalidStateError(f"{name} has shape {arr.shape}; road has {shape}")
    out = arr.astype(np.float32)
    if not np.isfinite(out).all():
        raise InvalidStateError(f"{name} holds NaN or infinite values")
    if out.size and (out.min() < 0 or out.max() > 1):
        raise InvalidStateError(f"{name} must lie in [0, 1]; got [{out.min():.3g}, {out.max():.3g}]")
    return out
