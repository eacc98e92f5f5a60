"""Point classes to BEV counts, and counts to world states (the channels of ``perception.grid.Channel``).

Counts are the additive part of a state: per cell, how many road / other / dynamic points fell there, the sums of
road intensity and its square, and the ground points with the sum of their heights. Counts of several frames add
up exactly, so accumulation adds count grids and only the final state is computed from them (``compose_state``).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray

from perception.grid import N_CHANNELS, UNSEEN_ROAD, Channel, GridSpec
from perception.labels import PointClass


class Count(IntEnum):
    """Planes of a count grid (float64, shape (N_COUNTS, H, W))."""

    ROAD = 0
    OTHER = 1
    DYNAMIC = 2
    INTENSITY_N = 3  # road points that carry an intensity
    INTENSITY_SUM = 4
    INTENSITY_SQ = 5
    GROUND_N = 6
    GROUND_Z_SUM = 7


N_COUNTS = len(Count)


@dataclass(frozen=True)
class BevParams:
    """How counts become a state. Squash defaults are the paper's KITTI values (s=20, k=20, m=0.5)."""

    squash_scale: float = 20.0
    squash_gain: float = 20.0
    squash_mid: float = 0.5
    elevation_offset_m: float = 5.0  # elevation channel = (z + offset) / span, clipped to [0, 1]
    elevation_span_m: float = 10.0
    path_width_cells: int = 4
    # The paper counts cars as not-road. We do not by default: vehicle points mark the cell observed and
    # dynamic but say nothing about the surface (a car stands on road and hides it), so a parked car leaves the
    # road under it open instead of carving a hole in it. On the simulator this lifts x_full road IoU against
    # the true road from 0.80-0.90 to about 0.97 (parked cars line the streets there).
    vehicles_as_not_road: bool = False


@dataclass(frozen=True)
class ClassifiedPoints:
    """One frame's points (N, 3) with what classification made of each: its ``PointClass``, whether it is ground,
    and its intensity (None: the cloud carries none)."""

    points: NDArray[np.float64]
    classes: NDArray[np.uint8]
    ground: NDArray[np.bool_]
    intensity: NDArray[np.float32] | None

    def subset(self, keep: NDArray[np.bool_]) -> ClassifiedPoints:
        intensity = None if self.intensity is None else self.intensity[keep]
        return ClassifiedPoints(self.points[keep], self.classes[keep], self.ground[keep], intensity)


def point_counts(flat_index: NDArray[np.int64], cloud: ClassifiedPoints, n_cells: int) -> NDArray[np.float64]:
    """Counts (N_COUNTS, n_cells) of points already mapped to flat cell indices in [0, n_cells)."""
    out = np.zeros((N_COUNTS, n_cells), dtype=np.float64)
    if len(flat_index) == 0:
        return out
    classes, ground, intensity, z = cloud.classes, cloud.ground, cloud.intensity, cloud.points[:, 2]
    road = classes == PointClass.ROAD
    # One integer bincount over (cell, class) pairs gives the three class counts at once.
    per_class = np.bincount(flat_index * 4 + classes, minlength=n_cells * 4).reshape(n_cells, 4).T
    out[Count.ROAD] = per_class[PointClass.ROAD]
    out[Count.OTHER] = per_class[PointClass.OTHER]
    out[Count.DYNAMIC] = per_class[PointClass.DYNAMIC]
    if intensity is not None:
        value = np.where(road, intensity.astype(np.float64), 0.0)
        out[Count.INTENSITY_N] = out[Count.ROAD]
        out[Count.INTENSITY_SUM] = np.bincount(flat_index, weights=value, minlength=n_cells)
        out[Count.INTENSITY_SQ] = np.bincount(flat_index, weights=value * value, minlength=n_cells)
    out[Count.GROUND_N] = np.bincount(flat_index, weights=ground, minlength=n_cells)
    out[Count.GROUND_Z_SUM] = np.bincount(flat_index, weights=np.where(ground, z, 0.0), minlength=n_cells)
    return out


def rasterise(cloud: ClassifiedPoints, grid: GridSpec) -> NDArray[np.float64]:
    """Counts (N_COUNTS, H, W) of ego-frame points; points outside the square and dropped points ignored."""
    rows, cols, inside = grid.cells(cloud.points)
    keep = inside & (cloud.classes != PointClass.DROPPED)
    counts = point_counts(rows[keep] * grid.size + cols[keep], cloud.subset(keep), grid.size * grid.size)
    return counts.reshape(N_COUNTS, grid.size, grid.size)


def squash_intensity(mean: NDArray[np.float64], params: BevParams) -> NDArray[np.float64]:
    """The paper's road-marking squash ``min(1, s * sigmoid(k * (i - m)))``."""
    sig = 1.0 / (1.0 + np.exp(-params.squash_gain * (mean - params.squash_mid)))
    return np.minimum(1.0, params.squash_scale * sig)


def compose_state(counts: NDArray[np.float64], params: BevParams = BevParams()) -> NDArray[np.float32]:
    """A (N_CHANNELS, H, W) float32 state from counts (N_COUNTS, H, W)."""
    n_road, n_other, n_dyn = counts[Count.ROAD], counts[Count.OTHER], counts[Count.DYNAMIC]
    n_not_road = n_other + n_dyn if params.vehicles_as_not_road else n_other
    total = n_road + n_other + n_dyn
    state = np.zeros((N_CHANNELS, *n_road.shape), dtype=np.float32)
    # Beta(1, 1) prior: (n_road + 1) / (n + 2); a cell with no evidence is exactly 0.5.
    state[Channel.ROAD] = (n_road + 1.0) / (n_road + n_not_road + 2.0)
    observed = total > 0
    state[Channel.ROAD][~observed] = UNSEEN_ROAD
    state[Channel.OBSERVED] = observed
    n_i = counts[Count.INTENSITY_N]
    has_i = n_i > 0
    mean = np.divide(counts[Count.INTENSITY_SUM], n_i, out=np.zeros_like(n_i), where=has_i)
    state[Channel.INTENSITY] = np.where(has_i, squash_intensity(mean, params), 0.0)
    several = n_i >= 2
    mean_sq = np.divide(counts[Count.INTENSITY_SQ], n_i, out=np.zeros_like(n_i), where=several)
    state[Channel.INTENSITY_STD] = np.where(several, np.sqrt(np.maximum(mean_sq - mean * mean, 0.0)), 0.0)
    n_g = counts[Count.GROUND_N]
    has_g = n_g > 0
    z = np.divide(counts[Count.GROUND_Z_SUM], n_g, out=np.zeros_like(n_g), where=has_g)
    elevation = np.clip((z + params.elevation_offset_m) / params.elevation_span_m, 0.0, 1.0)
    state[Channel.ELEVATION] = np.where(has_g, elevation, 0.0)
    state[Channel.DYNAMIC] = np.divide(n_dyn, total, out=np.zeros_like(n_dyn), where=observed)
    return state


def paint_path(state: NDArray[np.float32], path_xy: NDArray[np.float64], grid: GridSpec, width_cells: int) -> None:
    """Paint the ego path (ego-frame (T, 2) metres) as observed road, ``width_cells`` wide, in place.

    The car drove there, so those cells are road whatever the lidar saw (it rarely sees under the car).
    """
    if len(path_xy) == 0 or width_cells <= 0:
        return
    # Densify to half a cell so no segment skips a cell.
    step = grid.cell_m / 2
    pieces = [path_xy[:1]]
    for a, b in zip(path_xy[:-1], path_xy[1:], strict=True):
        n = max(1, int(np.ceil(np.hypot(*(b - a)) / step)))
        t = np.arange(1, n + 1)[:, None] / n
        pieces.append(a + t * (b - a))
    dense = np.concatenate(pieces)
    rows, cols, _ = grid.cells(dense)
    lo = -(width_cells // 2)
    offsets = np.arange(lo, lo + width_cells)
    rr = (rows[:, None, None] + offsets[None, :, None]).repeat(width_cells, axis=2).ravel()
    cc = (cols[:, None, None] + offsets[None, None, :]).repeat(width_cells, axis=1).ravel()
    ok = (rr >= 0) & (rr < grid.size) & (cc >= 0) & (cc < grid.size)
    state[Channel.ROAD, rr[ok], cc[ok]] = 1.0
    state[Channel.OBSERVED, rr[ok], cc[ok]] = 1.0
