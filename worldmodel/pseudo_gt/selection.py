"""Choosing the texture generator snapshot that serves: the one whose inpainted road looks most like observed road.

A GAN's samples keep drifting around the target distribution rather than settling on it. Measured on the
pseudo-GT benchmark's data, one 400- or 800-step run of the same recipe put the inpainted intensity's mean, std
and bright fraction anywhere from 0.67x to 1.52x those of observed road, while the average over runs sat within
6 % of it. So training scores the serving generator every few steps on a fixed set of holdout states and keeps
the best snapshot, the way image GANs keep the checkpoint with the best validation FID. The score needs no
ground truth: it compares the distribution of inpainted intensities with that of the observed road intensities
of the same states.
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray

from perception.grid import Channel
from worldmodel.pseudo_gt.config import ROAD_CONFIDENT

log = logging.getLogger(__name__)

QUANTILES = np.linspace(0.0, 1.0, 101)


def wasserstein_1d(a: NDArray[np.floating], b: NDArray[np.floating]) -> float:
    """Earth mover's distance between two 1-D samples, from 101 matched quantiles (no threshold to pick)."""
    if a.size == 0 or b.size == 0:
        return float("inf")
    return float(np.mean(np.abs(np.quantile(a, QUANTILES) - np.quantile(b, QUANTILES))))


def observed_road_intensity(x_full: NDArray[np.float32]) -> NDArray[np.float32]:
    """Intensities of the cells observed as confident road: the distribution the inpainting should match."""
    seen = (x_full[:, Channel.OBSERVED] > 0.5) & (x_full[:, Channel.ROAD] > ROAD_CONFIDENT)
    values: NDArray[np.float32] = x_full[:, Channel.INTENSITY][seen]
    return values


def inpainted_intensity(x_full: NDArray[np.float32], x_star: NDArray[np.float32]) -> NDArray[np.float32]:
    """Intensities x_star painted on road x_full never observed."""
    painted = (x_full[:, Channel.OBSERVED] <= 0.5) & (x_star[:, Channel.ROAD] > 0.5)
    values: NDArray[np.float32] = x_star[:, Channel.INTENSITY][painted]
    return values


@dataclass
class Snapshot:
    step: int
    distance: float
    weights: dict[str, torch.Tensor]


class SnapshotSelector:
    """Scores generator snapshots on fixed ``x_full`` states and remembers the best one's weights."""

    def __init__(self, x_full: NDArray[np.float32]) -> None:
        self.x_full = x_full
        self.reference = observed_road_intensity(x_full)
        self.best: Snapshot | None = None
        self.history: list[tuple[int, float]] = []

    def consider(self, step: int, x_star: NDArray[np.float32], generator: torch.nn.Module) -> float:
        """Score the snapshot whose fill of ``self.x_full`` is ``x_star``; keep its weights if it is the best."""
        distance = wasserstein_1d(inpainted_intensity(self.x_full, x_star), self.reference)
        self.history.append((step, distance))
        if np.isfinite(distance) and (self.best is None or distance < self.best.distance):
            self.best = Snapshot(step, distance, copy.deepcopy(generator.state_dict()))
        return distance

    def restore_best(self, generator: torch.nn.Module) -> Snapshot | None:
        """Load the best snapshot into ``generator`` (nothing happens when none scored finite)."""
        if self.best is None:
            log.warning("no texture snapshot could be scored (no inpainted road); keeping the last weights")
            return None
        generator.load_state_dict(self.best.weights)
        log.info("texture snapshot of step %d serves (distance %.4f)", self.best.step, self.best.distance)
        return self.best
