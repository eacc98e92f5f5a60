"""Incremental accumulation: per-frame count grids in a fixed world frame, summed over sliding frame windows.

Each frame is rasterised once, in the world (odometry) frame, into sparse counts on a grid twice as fine as the
BEV grid (``FrameCounts``). A ``WindowSum`` keeps the dense sum of the frames inside a window of frame numbers in
world tiles; as the window slides forward a frame is added once and subtracted once (a running prefix-sum
difference), so no sample ever re-rasterises the history. ``WindowSum.crop`` moves the world cells around a pose
into the ego frame (rotated, heading up): each fine world cell's counts land in exactly one BEV cell, so counts
are conserved and the rotation leaves no holes.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from perception.bev import N_COUNTS, ClassifiedPoints, Count, point_counts
from perception.grid import GridSpec
from perception.labels import PointClass

OVERSAMPLE = 2  # world cells per BEV cell side
_TILE = 256  # world cells per tile side
_DENSE_KEYS = 1 << 23  # largest lookup table (cells of a frame's bounding box) worth allocating


@dataclass(frozen=True)
class FrameCounts:
    """Sparse counts of one frame: world cell (ix, iy) and counts (K, N_COUNTS) float32, cells grouped by world
    tile (``groups``: tile (tx, ty) and the slice of its cells; ``local``: flat index inside the tile) so adding
    a frame to a window is one indexed add per tile."""

    ix: NDArray[np.int64]
    iy: NDArray[np.int64]
    values: NDArray[np.float32]
    local: NDArray[np.int64]
    groups: tuple[tuple[int, int, int, int], ...]

    @classmethod
    def build(cls, ix: NDArray[np.int64], iy: NDArray[np.int64], values: NDArray[np.float32]) -> FrameCounts:
        tx, ty = ix // _TILE, iy // _TILE
        order = np.lexsort((ty, tx))
        ix, iy, tx, ty = ix[order], iy[order], tx[order], ty[order]
        cell_major = np.ascontiguousarray(values.T[order])  # (K, N_COUNTS): a cell's counts are contiguous
        local = (ix - tx * _TILE) * _TILE + (iy - ty * _TILE)
        bounds = np.flatnonzero((np.diff(tx) != 0) | (np.diff(ty) != 0)) + 1
        starts, stops = np.r_[0, bounds], np.r_[bounds, len(ix)]
        groups = tuple((int(tx[a]), int(ty[a]), int(a), int(b)) for a, b in zip(starts, stops, strict=True))
        return cls(ix, iy, cell_major, local, groups if len(ix) else ())

    @property
    def nbytes(self) -> int:
        return int(self.ix.nbytes + self.iy.nbytes + self.values.nbytes + self.local.nbytes)


def world_cell_m(grid: GridSpec) -> float:
    return grid.cell_m / OVERSAMPLE


def frame_counts(world: ClassifiedPoints, cell_m: float) -> FrameCounts:
    """Sparse world-frame counts of one frame's points (already in world coordinates)."""
    kept = world.subset(world.classes != PointClass.DROPPED)
    pts = kept.points
    ix = np.floor(pts[:, 0] / cell_m).astype(np.int64)
    iy = np.floor(pts[:, 1] / cell_m).astype(np.int64)
    if len(ix) == 0:
        return FrameCounts.build(ix, iy, np.zeros((N_COUNTS, 0), np.float32))
    # One key per occupied cell; offsets keep keys non-negative whatever the world coordinates.
    x0, y0 = int(ix.min()), int(iy.min())
    width = int(iy.max()) - y0 + 1
    keys = (ix - x0) * width + (iy - y0)
    n_keys = (int(ix.max()) - x0 + 1) * width
    if n_keys <= _DENSE_KEYS:
        # Compact the keys through a dense lookup table: O(points + box) instead of np.unique's sort.
        unique = np.flatnonzero(np.bincount(keys, minlength=n_keys))
        lookup = np.empty(n_keys, dtype=np.int64)
        lookup[unique] = np.arange(len(unique))
        inverse = lookup[keys]
    else:  # a frame spread over an absurd area: sorting is cheaper than a huge table
        unique, inverse = np.unique(keys, return_inverse=True)
    counts = point_counts(inverse.astype(np.int64, copy=False), kept, len(unique))
    return FrameCounts.build(unique // width + x0, unique % width + y0, counts.astype(np.float32))


class WindowSum:
    """Dense sum of frame counts in world tiles; add and subtract frames as a window slides."""

    def __init__(self, cell_m: float) -> None:
        self.cell_m = cell_m
        self._tiles: dict[tuple[int, int], NDArray[np.float64]] = {}
        self.members: set[int] = set()

    def add(self, key: int, frame: FrameCounts, sign: float = 1.0) -> None:
        if sign > 0:
            self.members.add(key)
        else:
            self.members.discard(key)
        for tx, ty, start, stop in frame.groups:
            tile = self._tiles.get((tx, ty))
            if tile is None:
                tile = self._tiles[(tx, ty)] = np.zeros((_TILE * _TILE, N_COUNTS), dtype=np.float64)
            # Each cell appears once per frame (FrameCounts is unique by cell), so fancy-index += is exact.
            if sign > 0:
                tile[frame.local[start:stop]] += frame.values[start:stop]
            else:
                tile[frame.local[start:stop]] -= frame.values[start:stop]

    def sync(self, wanted: Iterable[int], frames: dict[int, FrameCounts]) -> None:
        """Make the window hold exactly ``wanted`` frame keys (adding new ones, subtracting the others)."""
        target = set(wanted)
        for key in sorted(self.members - target):
            self.add(key, frames[key], -1.0)
        for key in sorted(target - self.members):
            self.add(key, frames[key], 1.0)
        if not self.members:
            self._tiles.clear()  # exact zero again: no float residue from add/subtract

    def crop(self, pose_xy_yaw: tuple[float, float, float], ego_z: float, grid: GridSpec) -> NDArray[np.float64]:
        """Counts (N_COUNTS, H, W) in the ego frame of ``pose`` (x forward = up); heights relative to ``ego_z``."""
        x, y, yaw = pose_xy_yaw
        radius = grid.extent_m / 2 * np.sqrt(2.0) + self.cell_m
        ix0, ix1 = int(np.floor((x - radius) / self.cell_m)), int(np.ceil((x + radius) / self.cell_m))
        iy0, iy1 = int(np.floor((y - radius) / self.cell_m)), int(np.ceil((y + radius) / self.cell_m))
        out = np.zeros((N_COUNTS, grid.size * grid.size), dtype=np.float64)
        cos, sin = np.cos(yaw), np.sin(yaw)
        for (tx, ty), tile in self._tiles.items():
            ax0, ay0 = tx * _TILE, ty * _TILE
            sx0, sx1 = max(ix0 - ax0, 0), min(ix1 - ax0, _TILE)
            sy0, sy1 = max(iy0 - ay0, 0), min(iy1 - ay0, _TILE)
            if sx0 >= sx1 or sy0 >= sy1:
                continue
            block = tile.reshape(_TILE, _TILE, N_COUNTS)[sx0:sx1, sy0:sy1].transpose(2, 0, 1)
            occupied = (block[Count.ROAD] + block[Count.OTHER] + block[Count.DYNAMIC] + block[Count.GROUND_N]) > 0
            lx, ly = np.nonzero(occupied)
            if len(lx) == 0:
                continue
            wx = (lx + ax0 + sx0 + 0.5) * self.cell_m - x
            wy = (ly + ay0 + sy0 + 0.5) * self.cell_m - y
            ego = np.stack([cos * wx + sin * wy, -sin * wx + cos * wy], axis=1)
            rows, cols, inside = grid.cells(ego)
            flat = rows[inside] * grid.size + cols[inside]
            values = block[:, lx[inside], ly[inside]]
            for plane in range(N_COUNTS):
                out[plane] += np.bincount(flat, weights=values[plane], minlength=grid.size * grid.size)
        counts = out.reshape(N_COUNTS, grid.size, grid.size)
        # Sliding add/subtract leaves float residue around zero; counts are never negative.
        np.maximum(counts[: Count.GROUND_Z_SUM], 0.0, out=counts[: Count.GROUND_Z_SUM])
        for plane in (Count.ROAD, Count.OTHER, Count.DYNAMIC, Count.INTENSITY_N, Count.GROUND_N):
            counts[plane] = np.round(counts[plane])
        counts[Count.GROUND_Z_SUM] -= ego_z * counts[Count.GROUND_N]
        return counts
