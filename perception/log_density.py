"""How typical a log is among others: the representativeness (information-density) term of the where-next ranking
(Settles & Craven 2008: an uncertain example counts more when it is like the rest of the pool).

A log's descriptor is the histogram of the lidar intensity of its observed road cells (``HISTOGRAM_BINS`` bins over
[0, 1]), summed over the stored states the map job samples. It reads only what was observed, not what a model
predicts: a model trained on one kind of world paints its own kind of road into the cells it must guess, so a
descriptor of its predictions would make an unfamiliar world look familiar. Road intensity is what told the
simulator's worlds apart: the ego-frame layout of observed road (mean road per cell, pooled) gave every drive of
the where-next benchmark's pool nearly the same descriptor (mean cosine 0.80-0.94 whatever its world), while the
intensity histogram puts the industrial ``random-holdout`` worlds (bright road surface) at about 0.27 and the others
at 0.6-0.8. It does not separate road layouts (a rural drive looks like a grid drive by it).

Two logs' similarity is the cosine of their histograms, in [0, 1] as both are non-negative; a log's density is its
mean similarity to every other log. A log with no observed road cell has nothing to compare and counts as unlike
every other (density 0); a single log has nothing to be unlike (density 1).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from perception.grid import Channel

HISTOGRAM_BINS = 8


def road_intensity_histogram(past: NDArray[np.floating]) -> NDArray[np.float64]:
    """The ``HISTOGRAM_BINS`` counts of observed road cells of one stored past (C, H, W) by lidar intensity."""
    observed = past[Channel.OBSERVED] > 0.5
    road = observed & (past[Channel.ROAD] > 0.5)
    counts, _ = np.histogram(past[Channel.INTENSITY][road], bins=HISTOGRAM_BINS, range=(0.0, 1.0))
    return counts.astype(np.float64)


def densities(descriptors: Sequence[NDArray[np.floating]]) -> NDArray[np.float64]:
    """Each descriptor's mean cosine similarity to the others (0 for an all-zero descriptor; 1 when alone)."""
    if len(descriptors) == 0:
        return np.zeros(0, dtype=np.float64)
    if len(descriptors) == 1:
        return np.ones(1, dtype=np.float64)
    x = np.stack([np.asarray(d, dtype=np.float64) for d in descriptors])
    norms = np.linalg.norm(x, axis=1, keepdims=True)
    unit = np.divide(x, norms, out=np.zeros_like(x), where=norms > 0)
    similarity = np.clip(unit @ unit.T, 0.0, 1.0)
    np.fill_diagonal(similarity, 0.0)
    return similarity.sum(axis=1) / (len(descriptors) - 1)


def density_factor(density: float, weight: float) -> float:
    """``density ** weight``, the factor a log's scores are multiplied by; 1 at weight 0 whatever the density."""
    if weight == 0.0:
        return 1.0
    return float(max(density, 0.0) ** weight)
