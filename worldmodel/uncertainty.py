"""What N sampled worlds say about what the model does not know, per cell and per state.

Each sample's road channel is a probability in [0, 1]. Three per-cell quantities follow from a stack of them:

- ``std``: the spread of the samples (the layer ``pwm predict`` has published since the start); 0 when all
  samples agree, at most 0.5.
- ``entropy``: the binary entropy, in bits, of the samples' mean road probability. It is 0 where the mean is 0 or
  1 and 1 where it is 0.5, so it is high both where the samples disagree and where each sample is unsure.
- ``probability``: the mean road probability after temperature scaling (``calibrated_probability``), the number a
  planner can read as a chance once the temperature has been fitted on held-out drives whose truth is known.
- ``mutual_information`` (BALD, Houlsby et al. 2011): the entropy of the mean minus the mean of each sample's own
  entropy, in bits. It is high only where the samples disagree (the model's latents, i.e. what it does not know),
  not where every sample alike says 0.5 (a place that is ambiguous whatever the model learns). It needs each
  sample to be a per-cell probability, which the default ``bernoulli-logistic`` head gives; the ``dmol`` head
  samples road values instead, whose "entropy" is near 0 for values near 0 or 1, so there it is close to the
  entropy of the mean.

A state's uncertainty is the mean entropy over its unobserved cells: the observed cells are given, so their
entropy says nothing about what another drive there would teach.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

# Keeps log() finite at probabilities of exactly 0 or 1; far below any difference that matters for a map.
_EPS = 1e-6


@dataclass(frozen=True)
class CellUncertainty:
    """Per-cell summaries of N road samples, each (H, W) float32."""

    mean: NDArray[np.float32]
    std: NDArray[np.float32]
    entropy: NDArray[np.float32]


def binary_entropy(p: NDArray[np.floating]) -> NDArray[np.float32]:
    """Entropy in bits of a Bernoulli with probability ``p`` (any shape): 0 at 0 and 1, 1 at 0.5."""
    q = np.clip(np.asarray(p, dtype=np.float64), _EPS, 1.0 - _EPS)
    h = -(q * np.log2(q) + (1.0 - q) * np.log2(1.0 - q))
    # Clipping leaves ~3e-5 bits at p = 0 or 1; exact zeros keep "all samples agree and are sure" exactly 0.
    h[(np.asarray(p) <= 0.0) | (np.asarray(p) >= 1.0)] = 0.0
    return h.astype(np.float32)


def cell_uncertainty(road_samples: NDArray[np.floating]) -> CellUncertainty:
    """Mean, std and entropy-of-the-mean of ``road_samples`` (N, H, W), road probabilities in [0, 1]."""
    road = np.asarray(road_samples, dtype=np.float32)
    if road.ndim != 3 or road.shape[0] < 1:
        raise ValueError(f"road samples must be (N, H, W) with N >= 1, got shape {road.shape}")
    mean = road.mean(axis=0)
    return CellUncertainty(mean=mean, std=road.std(axis=0), entropy=binary_entropy(mean))


def mutual_information(road_samples: NDArray[np.floating]) -> NDArray[np.float32]:
    """Per-cell ``H[mean_i p_i] - mean_i H[p_i]`` in bits of ``road_samples`` (N, H, W), road probabilities in
    [0, 1]: 0 where the samples agree (however unsure each is), at most 1 (half the samples sure of road, half
    sure of none)."""
    road = np.asarray(road_samples, dtype=np.float32)
    if road.ndim != 3 or road.shape[0] < 1:
        raise ValueError(f"road samples must be (N, H, W) with N >= 1, got shape {road.shape}")
    each = binary_entropy(road).astype(np.float64).mean(axis=0)
    # Entropy is concave, so the difference is >= 0 up to float rounding; clip that rounding away.
    return np.maximum(binary_entropy(road.mean(axis=0)) - each, 0.0).astype(np.float32)


def calibrated_probability(mean_road: NDArray[np.floating], temperature: float = 1.0) -> NDArray[np.float32]:
    """``sigmoid(logit(p) / temperature)``: temperature 1 leaves ``p`` as it is, above 1 pulls it towards 0.5."""
    if not np.isfinite(temperature) or temperature <= 0.0:
        raise ValueError(f"temperature must be a positive finite number, got {temperature}")
    q = np.clip(np.asarray(mean_road, dtype=np.float64), _EPS, 1.0 - _EPS)
    logit = np.log(q) - np.log1p(-q)
    return (1.0 / (1.0 + np.exp(-logit / temperature))).astype(np.float32)


def state_uncertainty(entropy: NDArray[np.floating], observed: NDArray[np.bool_]) -> float:
    """Mean entropy over the unobserved cells of one state (0 when every cell was observed)."""
    unobserved = ~np.asarray(observed, dtype=bool)
    if not unobserved.any():
        return 0.0
    return float(np.asarray(entropy, dtype=np.float64)[unobserved].mean())
