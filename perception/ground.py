"""Road / not-road for clouds without semantic labels: ground segmentation plus height and intensity rules.

Per sweep, in the sensor frame: points fall into square cells; each cell's ground height is its lowest return and
it is *flat* when most of its points lie within a thin band above that height. Road grows from flat cells around
the vehicle (the vehicle stands on road) into 8-connected flat neighbours whose ground height steps by less than
a curb (``max_step_m``), so sidewalks behind a curb, walls, cars and vegetation stop it. A cell whose ground
returns are brighter on average than ``road_max_intensity`` (grass and painted areas are brighter than asphalt on
most lidars) is not road. Road points are the ground-band points of road cells; other flat ground feeds the
elevation channel only; everything else is static not-road. Points beyond ``max_range_m`` are dropped: too
sparse to judge.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from perception.labels import PointClass

_NO_GROUND = 1e9  # height of an empty cell: no step to it is ever small
_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


@dataclass(frozen=True)
class GroundRules:
    """Tuning of the geometric road classifier (defaults suit a car-roof lidar, intensities in [0, 1])."""

    cell_m: float = 1.0
    max_range_m: float = 40.0
    band_m: float = 0.15  # points this close above a cell's lowest return are its ground
    min_flat_fraction: float = 0.7  # share of a cell's points in the band for the cell to be flat
    max_step_m: float = 0.08  # ground height change allowed between neighbouring road cells (curbs are ~0.12)
    seed_radius_m: float = 8.0  # flat cells this close to the sensor and near the local ground level seed road
    seed_tolerance_m: float = 0.07  # below a curb height, so sidewalks next to the car never seed road
    road_max_intensity: float | None = 0.55  # mean ground intensity above which a cell is not road; None = off

    def __post_init__(self) -> None:
        if not (self.cell_m > 0 and self.max_range_m > self.cell_m and self.band_m > 0 and self.max_step_m > 0):
            raise ValueError("ground rules need positive cell, band and step sizes and a range over one cell")


def classify_geometric(
    points: NDArray[np.float64], intensity: NDArray[np.float32] | None, rules: GroundRules = GroundRules()
) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """(``PointClass`` per point, ground flag per point) for one sweep of sensor-frame points."""
    n = len(points)
    classes = np.full(n, PointClass.DROPPED, dtype=np.uint8)
    ground = np.zeros(n, dtype=bool)
    if n == 0:
        return classes, ground
    half = int(np.ceil(rules.max_range_m / rules.cell_m))
    side = 2 * half
    ix = np.floor(points[:, 0] / rules.cell_m).astype(np.int64) + half
    iy = np.floor(points[:, 1] / rules.cell_m).astype(np.int64) + half
    near = (ix >= 0) & (ix < side) & (iy >= 0) & (iy < side)
    near &= np.hypot(points[:, 0], points[:, 1]) <= rules.max_range_m
    classes[near] = PointClass.OTHER
    idx = np.flatnonzero(near)
    if len(idx) == 0:
        return classes, ground
    cell = ix[idx] * side + iy[idx]
    z = points[idx, 2]

    # 1. Ground height = lowest return per cell; flatness = share of points in the band above it.
    lowest = np.full(side * side, np.inf)
    np.minimum.at(lowest, cell, z)
    in_band = z <= lowest[cell] + rules.band_m
    total = np.bincount(cell, minlength=side * side)
    banded = np.bincount(cell, weights=in_band, minlength=side * side)
    occupied = total > 0
    flat = occupied & (banded >= rules.min_flat_fraction * np.maximum(total, 1))
    if intensity is not None and rules.road_max_intensity is not None:
        i_sum = np.bincount(cell, weights=np.where(in_band, intensity[idx], 0.0), minlength=side * side)
        bright = banded > 0
        bright[bright] = i_sum[bright] / banded[bright] > rules.road_max_intensity
    else:
        bright = np.zeros(side * side, dtype=bool)
    height = np.where(occupied, lowest, _NO_GROUND).reshape(side, side)  # finite, so differences stay defined
    flat2 = flat.reshape(side, side)

    road = _road_cells(flat2, bright.reshape(side, side), height, rules).reshape(-1)
    classes[idx[road[cell] & in_band]] = PointClass.ROAD
    ground[idx[in_band & flat[cell]]] = True
    return classes, ground


def _road_cells(
    flat: NDArray[np.bool_], bright: NDArray[np.bool_], height: NDArray[np.float64], rules: GroundRules
) -> NDArray[np.bool_]:
    """The road cells of the square grid around the sensor (all False when no flat cell near it seeds road)."""
    side = flat.shape[0]
    # 2. Seeds: flat cells near the sensor at the local ground level (the lower half of nearby cell heights).
    centres = (np.arange(side) - side // 2 + 0.5) * rules.cell_m
    radius = np.hypot(centres[:, None], centres[None, :])
    nearby = flat & (radius <= rules.seed_radius_m)
    if not nearby.any():
        return np.zeros_like(flat)
    local = height[nearby]
    level = float(np.median(local[local <= np.median(local)]))
    road = nearby & (np.abs(height - level) <= rules.seed_tolerance_m) & ~bright

    # 3. Region growing into flat neighbours across small height steps (vectorised, one ring per pass).
    candidates = flat & ~bright
    padded_h = np.pad(height, 1, constant_values=_NO_GROUND)
    while True:
        padded_r = np.pad(road, 1)
        grow = np.zeros_like(road)
        for dr, dc in _NEIGHBOURS:
            neighbour_road = padded_r[1 + dr : 1 + dr + side, 1 + dc : 1 + dc + side]
            neighbour_h = padded_h[1 + dr : 1 + dr + side, 1 + dc : 1 + dc + side]
            grow |= neighbour_road & (np.abs(neighbour_h - height) <= rules.max_step_m)
        grow &= candidates & ~road
        if not grow.any():
            return road
        road |= grow
