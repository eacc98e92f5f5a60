"""The one definition of the BEV grid and its channel layout; every package imports it from here.

Ego frame: x forward, y left, z up (REP 103). Raster: row 0 at the top, heading up, so a point ahead of the ego
lands above the centre and a point to its left lands left of the centre. With the paper's 256 cells over 80 m a
point 10 m ahead lands 32 cells above the centre row.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray


class Channel(IntEnum):
    """Channels of a stored world state, all in probability space [0, 1]."""

    ROAD = 0  # Beta posterior mean (n_road + 1) / (n_road + n_other + 2); exactly 0.5 where unseen
    INTENSITY = 1  # squashed mean lidar intensity of road points; 0 where none
    OBSERVED = 2  # 1 where any point fell in the cell
    INTENSITY_STD = 3  # std of the raw road intensity in the cell (0 where fewer than 2 road points)
    ELEVATION = 4  # mean ground height, mapped (z + 5 m) / 10 m and clipped; 0 where unseen
    DYNAMIC = 5  # share of points from vehicles (parked or moving); 0 where unseen


N_CHANNELS = len(Channel)
UNSEEN_ROAD = 0.5

# Channels the world model reads (with OBSERVED as the mask) and predicts.
MODEL_INPUT_CHANNELS = (Channel.ROAD, Channel.INTENSITY, Channel.OBSERVED)
MODEL_OUTPUT_CHANNELS = (Channel.ROAD, Channel.INTENSITY)

SUPPORTED_SIZES = (64, 128, 256)


@dataclass(frozen=True)
class GridSpec:
    """A square BEV grid of ``size`` cells over ``extent_m`` metres, ego at the centre, heading up."""

    size: int = 256
    extent_m: float = 80.0

    def __post_init__(self) -> None:
        if self.size not in SUPPORTED_SIZES:
            raise ValueError(f"grid size must be one of {SUPPORTED_SIZES}, got {self.size}")
        if not self.extent_m > 0:
            raise ValueError(f"grid extent must be positive, got {self.extent_m}")

    @property
    def cell_m(self) -> float:
        """Side of one cell in metres (0.3125 m for the paper's 256 cells over 80 m)."""
        return self.extent_m / self.size

    @property
    def shape(self) -> tuple[int, int]:
        return (self.size, self.size)

    def cells(self, xy: NDArray[np.floating]) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
        """Ego-frame points (N, 2+) in metres to (row, col) indices and a mask of those inside the grid."""
        half = self.size / 2
        rows = np.floor(half - xy[:, 0] / self.cell_m).astype(np.int64)
        cols = np.floor(half - xy[:, 1] / self.cell_m).astype(np.int64)
        inside = (rows >= 0) & (rows < self.size) & (cols >= 0) & (cols < self.size)
        return rows, cols, inside

    def cell_centres(self) -> NDArray[np.float64]:
        """Ego-frame (x, y) in metres of every cell centre, shape (size, size, 2)."""
        idx = np.arange(self.size) + 0.5
        half = self.size / 2
        x = (half - idx) * self.cell_m  # per row
        y = (half - idx) * self.cell_m  # per column
        xx, yy = np.meshgrid(x, y, indexing="ij")
        return np.stack([xx, yy], axis=-1)


def empty_state(grid: GridSpec) -> NDArray[np.float32]:
    """A state where nothing was observed: road 0.5, every other channel 0."""
    state = np.zeros((N_CHANNELS, grid.size, grid.size), dtype=np.float32)
    state[Channel.ROAD] = UNSEEN_ROAD
    return state
