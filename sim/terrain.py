"""Smooth random fields (height undulation, asphalt wear, grass patches) on the world raster, by seed."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def _bspline_weights(count: int, step: float, nodes: int) -> NDArray[np.float32]:
    """(count, nodes) cubic B-spline weights placing ``count`` samples ``1/step`` lattice units apart."""
    u = np.arange(count) / step + 1.0  # lattice coordinate, one node of margin before the first sample
    base = np.floor(u).astype(np.int64)
    f = u - base
    weights = np.stack(
        [(1 - f) ** 3 / 6, (3 * f**3 - 6 * f**2 + 4) / 6, (-3 * f**3 + 3 * f**2 + 3 * f + 1) / 6, f**3 / 6],
        axis=1,
    )
    out = np.zeros((count, nodes), dtype=np.float32)
    rows = np.repeat(np.arange(count), 4)
    cols = (base[:, None] + np.arange(-1, 3)[None, :]).ravel()
    np.add.at(out, (rows, np.clip(cols, 0, nodes - 1)), weights.ravel())
    return out


def smooth_noise(
    rng: np.random.Generator, shape: tuple[int, int], cell_m: float, wavelength_m: float
) -> NDArray[np.float32]:
    """A field of unit standard deviation varying over about ``wavelength_m``, sampled on ``shape`` cells.

    White noise on a coarse lattice (one node per wavelength) smoothed by a separable cubic B-spline, computed as
    two small matrix products: cheap for millions of cells, and C2-smooth so that a ground ray's fixed-point
    iteration converges on it.
    """
    step = max(wavelength_m / cell_m, 1.0)
    nodes = (int(np.ceil(shape[0] / step)) + 4, int(np.ceil(shape[1] / step)) + 4)
    lattice = rng.standard_normal(nodes).astype(np.float32)
    rows = _bspline_weights(shape[0], step, nodes[0])
    cols = _bspline_weights(shape[1], step, nodes[1])
    field = rows @ lattice @ cols.T
    std = float(field.std()) or 1.0
    return np.ascontiguousarray((field - field.mean()) / std, dtype=np.float32)
