"""Toy road worlds built in code for the world-model tests: straight roads through the ego, a past view of a
small disc around the ego and a full view of a larger one (what driving on would have added)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from perception.grid import N_CHANNELS, Channel


def road_world(rng: np.random.Generator, size: int = 64) -> NDArray[np.float32]:
    """A complete true state: 1–3 straight roads of 4–8 cells, one through the centre; markings on the axes."""
    rows, cols = np.mgrid[0:size, 0:size].astype(np.float32)
    road = np.zeros((size, size), dtype=bool)
    marking = np.zeros((size, size), dtype=bool)
    for k in range(int(rng.integers(1, 4))):
        angle = rng.uniform(0, np.pi)
        centre = np.array([size / 2, size / 2]) if k == 0 else rng.uniform(0.2 * size, 0.8 * size, 2)
        dist = np.abs((rows - centre[0]) * np.sin(angle) - (cols - centre[1]) * np.cos(angle))
        half = rng.uniform(2.0, 4.0)
        road |= dist <= half
        marking |= dist <= 0.5
    state = np.zeros((N_CHANNELS, size, size), dtype=np.float32)
    state[Channel.ROAD] = road.astype(np.float32)
    state[Channel.INTENSITY] = np.where(road, np.where(marking, 1.0, 0.3), 0.0)
    state[Channel.OBSERVED] = 1.0
    return state


def observe(truth: NDArray[np.float32], radius: float, hits: int = 8) -> NDArray[np.float32]:
    """What a sensor sees of ``truth`` within ``radius`` cells of the centre (Beta means, 0.5 where unseen)."""
    size = truth.shape[-1]
    rows, cols = np.mgrid[0:size, 0:size]
    seen = (rows - size / 2) ** 2 + (cols - size / 2) ** 2 <= radius**2
    road = truth[Channel.ROAD] > 0.5
    beta = np.where(road, (hits + 1) / (hits + 2), 1 / (hits + 2))
    return seen_state(seen, beta, truth[Channel.INTENSITY])


def seen_state(
    seen: NDArray[np.bool_], road: NDArray[np.floating], intensity: NDArray[np.floating]
) -> NDArray[np.float32]:
    """A partial state of the cells ``seen``: their road belief and intensity; elsewhere unseen (road 0.5, no
    intensity). The other channels stay 0."""
    state = np.zeros((N_CHANNELS, *seen.shape), dtype=np.float32)
    state[Channel.ROAD] = np.where(seen, road, 0.5)
    state[Channel.INTENSITY] = np.where(seen, intensity, 0.0)
    state[Channel.OBSERVED] = seen.astype(np.float32)
    return state


def road_dataset(
    n: int, seed: int = 0, size: int = 64
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """(x_past, x_full, truth), each (n, 6, size, size)."""
    rng = np.random.default_rng(seed)
    truths = np.stack([road_world(rng, size) for _ in range(n)])
    past = np.stack([observe(t, radius=size * 0.22) for t in truths])
    full = np.stack([observe(t, radius=size * 0.42) for t in truths])
    return past, full, truths
