"""Choosing the texture generator snapshot that serves: the one whose inpainted road looks most like observed road.

A GAN's samples keep drifting around the target distribution rather than settling on it. Measured on the pseudo-GT
benchmark's data, one 400- or 800-step run of the same recipe put its weight average's inpainted intensity mean, std
and bright fraction anywhere from 0.67x to 1.52x those of observed road (the raw generator's up to 2.67x), while the
average over four runs sat within 6 % of it. So training scores the serving generator every few steps on a fixed set
of holdout states and keeps the best snapshot, the way image GANs keep the checkpoint with the best validation FID.
The score needs no ground truth: it compares the inpainted intensities with the observed road intensities of the
same states.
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

TAIL_QUANTILE = 0.9  # the bright tail: above this quantile of observed road (lane paint, on simulated roads)


def statistics_distance(inpainted: NDArray[np.floating], observed: NDArray[np.floating]) -> float:
    """How far inpainted intensities are from observed road's: the largest |log ratio| of mean, std and the share
    above observed road's 90th percentile (which is 0.1 for observed road itself).

    An earth mover's distance was tried first. It ranks by the bulk of the distribution, and its best snapshot
    still painted 0.60x the bright cells of observed road in one of two runs; the tail needs its own term.
    """
    if inpainted.size == 0 or observed.size == 0:
        return float("inf")
    tail = float(np.quantile(observed, TAIL_QUANTILE))
    above_inpainted, above_observed = float(np.mean(inpainted > tail)), float(np.mean(observed > tail))
    if above_observed == 0:  # the top decile is one repeated value (saturated paint): count it in
        above_inpainted, above_observed = float(np.mean(inpainted >= tail)), float(np.mean(observed >= tail))
    pairs = (
        (float(inpainted.mean()), float(observed.mean())),
        (float(inpainted.std()), float(observed.std())),
        (above_inpainted, above_observed),
    )
    if any(b <= 1e-9 for _, b in pairs):
        return float("inf")  # a degenerate reference (constant intensity) cannot rank anything
    return max(abs(float(np.log(max(a, 1e-6) / b))) for a, b in pairs)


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
        distance = statistics_distance(inpainted_intensity(self.x_full, x_star), self.reference)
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
