"""Robust trends of a noisy series, for memory figures: the Theil–Sen slope (the median of the slopes between every
pair of points), so that a few outliers or where a sawtooth happens to stop do not decide it, and the minimum of
each window, so that a slope can be fitted to the troughs of a sawtooth (a worker's RSS after each job) rather than
to its teeth."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def theil_sen_slope(x: Sequence[float], y: Sequence[float]) -> float:
    """The median of ``(y[j] - y[i]) / (x[j] - x[i])`` over all pairs with ``x[i] < x[j]``; NaN with fewer than two
    distinct ``x``. Robust to up to ~29 % of the points being outliers."""
    xs, ys = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    i, j = np.triu_indices(len(xs), k=1)
    dx = xs[j] - xs[i]
    keep = dx != 0
    if not keep.any():
        return float("nan")
    return float(np.median((ys[j] - ys[i])[keep] / dx[keep]))


def window_minima(t: Sequence[float], y: Sequence[float], windows: int) -> tuple[list[float], list[float]]:
    """``t`` split into ``windows`` consecutive windows of equal point counts (fewer when there are fewer points):
    each window's lowest ``y`` and the ``t`` it was seen at."""
    ts, ys = np.asarray(t, dtype=float), np.asarray(y, dtype=float)
    out_t: list[float] = []
    out_y: list[float] = []
    for chunk in np.array_split(np.arange(len(ts)), min(windows, len(ts))):
        if len(chunk):
            k = chunk[int(np.argmin(ys[chunk]))]
            out_t.append(float(ts[k]))
            out_y.append(float(ys[k]))
    return out_t, out_y
