"""Tiny road worlds built in code for the stage-1 tests: a vertical road with a bright centre line, an
optional crossing road, observed as discs around the ego path (past: behind the ego, full: also ahead)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from tests.worldmodel.roads import seen_state
from worldmodel.pseudo_gt import Stage1Batch

ROAD_SEEN = 0.9
NOT_ROAD_SEEN = 0.1


def true_world(size: int, rng: np.random.Generator) -> tuple[NDArray[np.bool_], NDArray[np.float32]]:
    """A road raster and its intensity: base asphalt ~0.05, centre line 1.0 on every other 4-cell dash."""
    road = np.zeros((size, size), dtype=bool)
    half_w = max(2, size // 16)
    centre = size // 2 + int(rng.integers(-2, 3))
    road[:, centre - half_w : centre + half_w] = True
    intensity = np.where(road, 0.05, 0.0).astype(np.float32)
    dash = (np.arange(size) // 4) % 2 == 0
    intensity[dash, centre] = 1.0
    if rng.random() < 0.7:
        row = int(rng.integers(size // 8, size // 3))
        road[row - half_w : row + half_w, :] = True
        intensity[row - half_w : row + half_w, :] = np.where(
            intensity[row - half_w : row + half_w, :] > 0, intensity[row - half_w : row + half_w, :], 0.05
        )
    return road, intensity


def observe(road: NDArray[np.bool_], intensity: NDArray[np.float32], rows: range, radius: float) -> NDArray[np.float32]:
    """A partial state seen from ego positions at ``rows`` on the centre column, out to ``radius`` cells."""
    size = road.shape[0]  # any power-of-two size, not only GridSpec's
    rr, cc = np.mgrid[0:size, 0:size]
    seen = np.zeros((size, size), dtype=bool)
    for r in rows:
        seen |= (rr - r) ** 2 + (cc - size // 2) ** 2 <= radius**2
    return seen_state(seen, np.where(road, ROAD_SEEN, NOT_ROAD_SEEN), np.where(road, intensity, 0.0))


def toy_pairs(
    n: int, size: int = 64, seed: int = 0
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.bool_]]:
    """``n`` (x_past, x_full, true road) triples, stacked."""
    rng = np.random.default_rng(seed)
    pasts, fulls, truths = [], [], []
    for _ in range(n):
        road, intensity = true_world(size, rng)
        radius = size * float(rng.uniform(0.15, 0.22))
        pasts.append(observe(road, intensity, range(size // 2, size, 4), radius))
        fulls.append(observe(road, intensity, range(size // 4, size, 4), radius))
        truths.append(road)
    return np.stack(pasts), np.stack(fulls), np.stack(truths)


class ToySource:
    """A Stage1Source over fixed arrays, cycling through them in a seeded random order."""

    def __init__(self, x_past: NDArray[np.float32], x_full: NDArray[np.float32], seed: int = 0) -> None:
        self.x_past, self.x_full = x_past, x_full
        self.rng = np.random.default_rng(seed)

    def next_batch(self, batch_size: int) -> Stage1Batch:
        idx = self.rng.integers(0, len(self.x_full), batch_size)
        return Stage1Batch(self.x_past[idx], self.x_full[idx])
