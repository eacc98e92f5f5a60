"""Calibration of the samples' mean road probability: reliability bins, expected calibration error, a fitted
temperature, and where a model keeps it.

A model is calibrated when, of the cells it gives road probability p, a share p is road. The reliability diagram
bins the predicted probabilities into equal-width bins and sets each bin's mean prediction beside its share of
road; the expected calibration error (ECE) is the gap averaged over the bins, weighted by how many cells fall in
each. Temperature scaling (``worldmodel.uncertainty.calibrated_probability``) divides the logit of the mean by one
number, fitted on held-out drives whose truth is known (least ECE by default); it moves no probability
across 0.5, so the road the samples draw is unchanged.

The fitted temperature travels with the checkpoint folder: ``state.json`` holds ``{"calibration": {"temperature":
T, ...}}`` (``benchmarks/bench_calibration.py`` fits it; ``docs/uncertainty.md`` says how). A checkpoint without
one reads as temperature 1.0, the probability as the samples give it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from worldmodel.uncertainty import calibrated_probability

CALIBRATION_KEY = "calibration"
DEFAULT_BINS = 10
# The temperatures the fit searches, log-spaced: far wider than any fit measured (docs/uncertainty.md).
_TEMPERATURE_GRID = np.exp(np.linspace(np.log(0.2), np.log(8.0), 241))
_EPS = 1e-6


@dataclass(frozen=True)
class Reliability:
    """Equal-width bins of predicted probability: per bin the cells, their mean prediction and share of road."""

    edges: NDArray[np.float64]  # (bins + 1,)
    counts: NDArray[np.int64]  # (bins,)
    mean_predicted: NDArray[np.float64]  # NaN for an empty bin
    share_true: NDArray[np.float64]  # NaN for an empty bin

    @property
    def ece(self) -> float:
        """Expected calibration error: sum over bins of (cells in bin / all cells) * |share true - mean predicted|."""
        total = int(self.counts.sum())
        if total == 0:
            return float("nan")
        filled = self.counts > 0
        gaps = np.abs(self.share_true[filled] - self.mean_predicted[filled])
        return float(np.sum(self.counts[filled] * gaps) / total)


def reliability(predicted: NDArray[np.floating], truth: NDArray[np.bool_], bins: int = DEFAULT_BINS) -> Reliability:
    """``predicted`` probabilities and ``truth`` booleans of the same cells (any shape) in ``bins`` equal-width bins
    over [0, 1] (a prediction of exactly 1 falls in the last bin)."""
    if bins < 1:
        raise ValueError(f"bins must be at least 1, got {bins}")
    p = np.asarray(predicted, dtype=np.float64).ravel()
    t = np.asarray(truth, dtype=bool).ravel()
    if p.shape != t.shape:
        raise ValueError(f"predicted and truth differ in size: {p.size} and {t.size}")
    edges = np.linspace(0.0, 1.0, bins + 1)
    index = np.clip((p * bins).astype(np.int64), 0, bins - 1)
    counts = np.bincount(index, minlength=bins).astype(np.int64)
    sums = np.bincount(index, weights=p, minlength=bins)
    trues = np.bincount(index, weights=t.astype(np.float64), minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_predicted = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
        share_true = np.where(counts > 0, trues / np.maximum(counts, 1), np.nan)
    return Reliability(edges, counts, mean_predicted, share_true)


def log_loss(predicted: NDArray[np.floating], truth: NDArray[np.bool_]) -> float:
    """Mean binary cross-entropy in nats of ``predicted`` probabilities against ``truth``."""
    q = np.clip(np.asarray(predicted, dtype=np.float64), _EPS, 1.0 - _EPS)
    t = np.asarray(truth, dtype=bool)
    return float(-np.mean(np.where(t, np.log(q), np.log1p(-q))))


def brier(predicted: NDArray[np.floating], truth: NDArray[np.bool_]) -> float:
    """Mean squared difference between ``predicted`` probabilities and ``truth`` (0 or 1)."""
    p = np.asarray(predicted, dtype=np.float64)
    return float(np.mean((p - np.asarray(truth, dtype=np.float64)) ** 2))


def _ece(predicted: NDArray[np.floating], truth: NDArray[np.bool_]) -> float:
    return reliability(predicted, truth).ece


FitObjective = Literal["log_loss", "brier", "ece"]
_OBJECTIVES: dict[str, Callable[[NDArray[np.floating], NDArray[np.bool_]], float]] = {
    "log_loss": log_loss,
    "brier": brier,
    "ece": _ece,
}


def fit_temperature(
    mean_road: NDArray[np.floating], truth: NDArray[np.bool_], objective: FitObjective = "ece"
) -> float:
    """The temperature in [0.2, 8] whose calibrated probabilities score best against ``truth`` by ``objective``.

    ECE by default, the figure the fit is for: on held-out drives (docs/uncertainty.md, N = 64) the ECE fit on one
    set (T = 1.35) gave 0.044 on another, the log-loss fit (T = 1.17) 0.050 and the Brier fit (T = 1.02) 0.055,
    against 0.056 at T = 1. The log loss is ruled by the few cells the samples are sure of and wrong about (on a
    smaller run it fitted T ~ 2 and raised the ECE five-fold). A grid search rather than gradient steps: one
    number, and an answer that depends on no starting point or learning rate.
    """
    p = np.asarray(mean_road, dtype=np.float64).ravel()
    t = np.asarray(truth, dtype=bool).ravel()
    if p.size == 0:
        raise ValueError("no cells to fit a temperature on")
    score = _OBJECTIVES[objective]
    losses = [score(calibrated_probability(p, float(temp)), t) for temp in _TEMPERATURE_GRID]
    return float(_TEMPERATURE_GRID[int(np.argmin(losses))])


def near_road(true_road: NDArray[np.bool_], cell_m: float, within_m: float) -> NDArray[np.bool_]:
    """Cells (H, W) whose centre lies within ``within_m`` of a true road cell's centre (road cells included)."""
    road = np.asarray(true_road, dtype=bool)
    if not road.any():
        return np.zeros_like(road)
    distance_m = ndimage.distance_transform_edt(~road) * float(cell_m)
    return np.asarray(distance_m <= within_m)


def read_temperature(state: dict[str, Any]) -> float:
    """The road temperature a checkpoint's ``state.json`` records (1.0 when it records none)."""
    calibration = state.get(CALIBRATION_KEY)
    if not isinstance(calibration, dict):
        return 1.0
    value = calibration.get("temperature")
    if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value) or value <= 0:
        return 1.0
    return float(value)
