"""What one lidar sweep says about each ground cell around the sensor: the input of the learned road labeller.

A sweep (sensor-frame points) is binned into square cells of ``cell_m`` out to ``range_m``; each cell gets the
channels of ``FEATURES``: how many returns it holds, its lowest return relative to the local ground level, how
tall and how rough it is, how bright its ground returns are, where it lies relative to the sensor and to the path
driven so far, and what the geometric classifier (``perception.ground``) made of it. A cell's *ground band* is
its returns within ``band_m`` of its lowest one: road points are band points of road cells, the same rule as the
geometric classifier, so the two labellers differ only in which cells they call road.

``road_targets`` turns per-point classes (from a labelled log) into per-cell training targets.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from perception.ground import GroundRules, classify_geometric
from perception.labels import PointClass

FEATURES: tuple[str, ...] = (
    "occupied",  # 1 where any return fell
    "density",  # log1p(returns) / 5
    "ground_height",  # lowest return minus the local ground level (m, clipped to [-1, 2])
    "height_span",  # highest minus lowest return (m, clipped to [0, 3]) / 3
    "roughness",  # std of the ground-band heights (cm / 10, clipped to 1)
    "flatness",  # share of the cell's returns in its ground band
    "intensity",  # mean intensity of the ground band (clipped to [0, 1])
    "intensity_std",  # its spread
    "forward",  # cell centre x / range_m (heading up)
    "lateral",  # cell centre y / range_m
    "path_distance",  # distance to the path driven so far (m, clipped to 20) / 20
    "geometric_road",  # share of the cell's returns the geometric classifier calls road
)


@dataclass(frozen=True)
class FeatureSpec:
    """The cell grid of the features. Changing any value changes what a trained labeller expects."""

    cell_m: float = 0.5
    range_m: float = 40.0
    band_m: float = 0.15

    def __post_init__(self) -> None:
        if not (self.cell_m > 0 and self.range_m > 4 * self.cell_m and self.band_m > 0):
            raise ValueError("feature spec needs a positive cell and band and a range over four cells")

    @property
    def side(self) -> int:
        return 2 * int(np.ceil(self.range_m / self.cell_m))


@dataclass(frozen=True)
class SweepCells:
    """One sweep binned into the feature grid: ``features`` (C, side, side) float32, and per point its flat cell
    index (-1 beyond range) and whether it lies in its cell's ground band."""

    features: NDArray[np.float32]
    cell: NDArray[np.int64]
    in_band: NDArray[np.bool_]
    flat: NDArray[np.bool_]  # per cell (flattened): most returns in the band, as the geometric rule reads it


def sweep_cells(
    points: NDArray[np.float64],
    intensity: NDArray[np.float32] | None,
    path_xy: NDArray[np.float64] | None = None,
    spec: FeatureSpec = FeatureSpec(),
    rules: GroundRules = GroundRules(),
    geometric: bool = True,
) -> SweepCells:
    """Bin ``points`` (N, 3, sensor frame) and compute the feature channels. ``path_xy`` (M, 2) is the path driven
    so far in the same frame (the sensor's own position is always part of it). ``geometric=False`` leaves the
    ``geometric_road`` channel at zero instead of running the geometric classifier, the costliest channel, for a
    consumer that does not read it."""
    side, n = spec.side, len(points)
    half = side // 2
    ix = np.floor(points[:, 0] / spec.cell_m).astype(np.int64) + half
    iy = np.floor(points[:, 1] / spec.cell_m).astype(np.int64) + half
    near = (ix >= 0) & (ix < side) & (iy >= 0) & (iy < side)
    near &= np.hypot(points[:, 0], points[:, 1]) <= spec.range_m
    cell = np.where(near, ix * side + iy, -1)
    idx = np.flatnonzero(near)
    c = cell[idx]
    z = points[idx, 2]
    cells = side * side

    total = np.bincount(c, minlength=cells).astype(np.float64)
    occupied = total > 0
    lowest = np.full(cells, np.inf)
    np.minimum.at(lowest, c, z)
    highest = np.full(cells, -np.inf)
    np.maximum.at(highest, c, z)
    band = z <= lowest[c] + spec.band_m
    in_band = np.zeros(n, dtype=bool)
    in_band[idx] = band
    banded = np.bincount(c, weights=band, minlength=cells)
    safe = np.maximum(banded, 1.0)
    zb = np.where(band, z - lowest[c], 0.0)
    z_mean = np.bincount(c, weights=zb, minlength=cells) / safe
    z_sq = np.bincount(c, weights=zb * zb, minlength=cells) / safe
    roughness = np.sqrt(np.maximum(z_sq - z_mean**2, 0.0))
    if intensity is not None:
        inten = np.clip(np.nan_to_num(intensity[idx].astype(np.float64)), 0.0, 1.0)
        ib = np.where(band, inten, 0.0)
        i_mean = np.bincount(c, weights=ib, minlength=cells) / safe
        i_sq = np.bincount(c, weights=ib * ib, minlength=cells) / safe
        i_std = np.sqrt(np.maximum(i_sq - i_mean**2, 0.0))
    else:
        i_mean = i_std = np.zeros(cells)
    flatness = banded / np.maximum(total, 1.0)
    flat = occupied & (flatness >= rules.min_flat_fraction)

    # The local ground level: the lower half of flat nearby cells' heights, as the geometric classifier seeds.
    centres = (np.arange(side) - half + 0.5) * spec.cell_m
    radius = np.hypot(centres[:, None], centres[None, :]).reshape(-1)
    nearby = flat & (radius <= rules.seed_radius_m)
    if nearby.any():
        local = lowest[nearby]
        level = float(np.median(local[local <= np.median(local)]))
    else:
        level = float(np.median(lowest[occupied])) if occupied.any() else 0.0
    ground_height = np.where(occupied, np.clip(lowest - level, -1.0, 2.0), 0.0)
    span = np.where(occupied, np.clip(highest - lowest, 0.0, 3.0) / 3.0, 0.0)

    if geometric:
        geo_classes, _ = classify_geometric(points, intensity, rules)
        on_road = geo_classes[idx] == PointClass.ROAD
        geo_road = np.bincount(c, weights=on_road, minlength=cells) / np.maximum(total, 1.0)
    else:
        geo_road = np.zeros(cells)

    path = np.zeros((side, side), dtype=bool)
    path[half, half] = True
    if path_xy is not None and len(path_xy):
        px = np.floor(path_xy[:, 0] / spec.cell_m).astype(np.int64) + half
        py = np.floor(path_xy[:, 1] / spec.cell_m).astype(np.int64) + half
        inside = (px >= 0) & (px < side) & (py >= 0) & (py < side)
        path[px[inside], py[inside]] = True
    from scipy import ndimage  # here, not at the top: every `pwm` command imports this module through the settings

    path_m = ndimage.distance_transform_edt(~path) * spec.cell_m

    grid = np.broadcast_to(centres / spec.range_m, (side, side))
    features = np.stack(
        [
            occupied.astype(np.float64),
            np.log1p(total) / 5.0,
            ground_height,
            span,
            np.minimum(roughness * 10.0, 1.0),
            flatness,
            i_mean,
            i_std,
            grid.T.reshape(-1),  # forward: x grows with the row index
            grid.reshape(-1),  # lateral: y grows with the column index
            np.minimum(path_m.reshape(-1), 20.0) / 20.0,
            geo_road,
        ]
    ).reshape(len(FEATURES), side, side)
    return SweepCells(features=features.astype(np.float32), cell=cell, in_band=in_band, flat=flat)


def road_targets(cells: SweepCells, classes: NDArray[np.uint8]) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Per-cell road target and mask from per-point classes: a cell is road when most of its labelled ground-band
    returns are road; cells whose band holds no labelled return (dropped classes only) are masked out."""
    side = cells.features.shape[-1]
    keep = (cells.cell >= 0) & cells.in_band & (classes != PointClass.DROPPED)
    c = cells.cell[keep]
    labelled = np.bincount(c, minlength=side * side)
    road = np.bincount(c, weights=classes[keep] == PointClass.ROAD, minlength=side * side)
    target = (road > 0.5 * labelled).astype(np.float32).reshape(side, side)
    return target, (labelled > 0).reshape(side, side)


def point_classes(
    cells: SweepCells, road_cells: NDArray[np.bool_], n_points: int
) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """(``PointClass`` per point, ground flag per point) from per-cell road decisions ((side, side) bool): band
    points of road cells are road, other points within range are static not-road, points beyond are dropped."""
    classes = np.full(n_points, PointClass.DROPPED, dtype=np.uint8)
    ground = np.zeros(n_points, dtype=bool)
    inside = cells.cell >= 0
    classes[inside] = PointClass.OTHER
    road = road_cells.reshape(-1)
    idx = np.flatnonzero(inside)
    c = cells.cell[idx]
    band = cells.in_band[idx]
    classes[idx[band & road[c]]] = PointClass.ROAD
    ground[idx[band & cells.flat[c]]] = True
    return classes, ground


class RoadLabeller(Protocol):
    """Labels an unlabelled sweep: what ingestion calls when a log has no label field. ``source`` and ``version``
    are recorded with every sample it labelled."""

    source: str
    version: str | None

    def classify(
        self, points: NDArray[np.float64], intensity: NDArray[np.float32] | None, path_xy: NDArray[np.float64]
    ) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
        """(``PointClass`` per point, ground flag per point) for one sensor-frame sweep."""
        ...
