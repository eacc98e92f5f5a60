"""A map of what the model does not know: per-cell entropy of sampled states placed in world tiles.

Pure geometry over arrays (the entropy itself comes from ``worldmodel.uncertainty``): it sits in perception, with
the other placements of a grid in the world, so that the replay package can store its tiles.

Each state's grid is centred on its ego pose (x, y, yaw) in the log's odometry frame. Its raster row 0 is ahead
and column 0 left (as ``perception.world_messages`` lays grids out), so cell (r, c) sits at ego
``(half - (r + 0.5) * cell_m, half - (c + 0.5) * cell_m)``. Only unobserved cells count: the observed cells were
given to the model, so their entropy says nothing about what another drive there would teach.

A tile's score is its mean entropy discounted by how often the log already drove through it:
``score = mean_entropy / (1 + visits / visit_scale)``, where ``visits`` counts the log's states whose ego pose
lies in the tile. Logs are kept apart: each log's odometry frame starts at its own origin, so tiles of two logs
with the same index are not the same place.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Pose = tuple[float, float, float]


@dataclass(frozen=True)
class Tile:
    """One tile of one log's map, with the sums it was built from (so coarser tiles can be merged exactly)."""

    log_id: int
    ix: int
    iy: int
    tile_m: float
    entropy_sum: float  # bits, over the unobserved cells of every sampled state that fell in the tile
    cells: int
    visits: int
    state_ids: tuple[int, ...]  # the sampled states that saw the tile (any unobserved cell in it)
    nearest_state_id: int | None
    nearest_pose: Pose | None
    score: float

    @property
    def centre(self) -> tuple[float, float]:
        return ((self.ix + 0.5) * self.tile_m, (self.iy + 0.5) * self.tile_m)

    @property
    def mean_entropy(self) -> float:
        return self.entropy_sum / self.cells if self.cells else 0.0

    @property
    def states_seen(self) -> int:
        return len(self.state_ids)


def tile_score(mean_entropy: float, visits: int, visit_scale: float) -> float:
    """``mean_entropy / (1 + visits / visit_scale)``: a place driven ``visit_scale`` times counts half."""
    if not visit_scale > 0:
        raise ValueError(f"visit_scale must be positive, got {visit_scale}")
    return float(mean_entropy) / (1.0 + visits / visit_scale)


def cell_world_xy(pose: Pose, grid_size: int, extent_m: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """World (x, y) of every cell centre of a (grid_size, grid_size) state at ``pose``, each (H, W)."""
    cell = extent_m / grid_size
    half = extent_m / 2
    offsets = half - (np.arange(grid_size, dtype=np.float64) + 0.5) * cell
    ego_x = offsets[:, None]  # rows: ahead to behind
    ego_y = offsets[None, :]  # columns: left to right
    px, py, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    return px + c * ego_x - s * ego_y, py + s * ego_x + c * ego_y


@dataclass
class _Acc:
    entropy_sum: float = 0.0
    cells: int = 0
    visits: int = 0
    state_ids: list[int] = field(default_factory=list)

    def tile(
        self, log_id: int, ix: int, iy: int, tile_m: float, nearest: tuple[int | None, Pose | None], visit_scale: float
    ) -> Tile:
        """The scored tile these sums make, with its nearest stored state (id, pose)."""
        return Tile(
            log_id=log_id,
            ix=ix,
            iy=iy,
            tile_m=tile_m,
            entropy_sum=self.entropy_sum,
            cells=self.cells,
            visits=self.visits,
            state_ids=tuple(sorted(set(self.state_ids))),
            nearest_state_id=nearest[0],
            nearest_pose=nearest[1],
            score=tile_score(self.entropy_sum / self.cells if self.cells else 0.0, self.visits, visit_scale),
        )


class LogUncertaintyMap:
    """Accumulates one log's sampled states (``add_state``) and its driven poses (``add_pose``) into tiles."""

    def __init__(self, log_id: int, tile_m: float, grid_size: int, extent_m: float) -> None:
        if not tile_m > 0:
            raise ValueError(f"tile_m must be positive, got {tile_m}")
        self.log_id = log_id
        self.tile_m = float(tile_m)
        self._grid = grid_size
        self._extent = extent_m
        self._tiles: dict[tuple[int, int], _Acc] = {}
        self._poses: list[tuple[int, Pose]] = []

    def add_state(self, state_id: int, pose: Pose, entropy: NDArray[np.floating], observed: NDArray[np.bool_]) -> None:
        """Add one state's per-cell entropy (H, W); cells where ``observed`` is true are left out."""
        if entropy.shape != (self._grid, self._grid) or observed.shape != entropy.shape:
            raise ValueError(f"entropy and observed must be ({self._grid}, {self._grid}), got {entropy.shape}")
        wx, wy = cell_world_xy(pose, self._grid, self._extent)
        keep = ~np.asarray(observed, dtype=bool)
        if not keep.any():
            return
        ix = np.floor(wx[keep] / self.tile_m).astype(np.int64)
        iy = np.floor(wy[keep] / self.tile_m).astype(np.int64)
        values = np.asarray(entropy, dtype=np.float64)[keep]
        keys, inverse = np.unique(np.stack([ix, iy], axis=1), axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        sums = np.bincount(inverse, weights=values, minlength=len(keys))
        counts = np.bincount(inverse, minlength=len(keys))
        for (kx, ky), total, count in zip(keys.tolist(), sums.tolist(), counts.tolist(), strict=True):
            acc = self._tiles.setdefault((kx, ky), _Acc())
            acc.entropy_sum += total
            acc.cells += count
            acc.state_ids.append(state_id)

    def add_pose(self, state_id: int, pose: Pose) -> None:
        """A stored state's ego pose: one visit of its tile, and a candidate for the tiles' nearest pose."""
        key = (math.floor(pose[0] / self.tile_m), math.floor(pose[1] / self.tile_m))
        self._tiles.setdefault(key, _Acc()).visits += 1
        self._poses.append((state_id, pose))

    def tiles(self, visit_scale: float) -> list[Tile]:
        """Every tile a sampled state saw, scored; tiles only driven through (no unobserved cell) are left out."""
        xy = np.array([[p[0], p[1]] for _, p in self._poses], dtype=np.float64).reshape(-1, 2)
        out: list[Tile] = []
        for (ix, iy), acc in self._tiles.items():
            if acc.cells == 0:
                continue
            nearest: tuple[int | None, Pose | None] = (None, None)
            if len(xy):
                centre = np.array([(ix + 0.5) * self.tile_m, (iy + 0.5) * self.tile_m])
                nearest = self._poses[int(np.argmin(((xy - centre) ** 2).sum(axis=1)))]
            out.append(acc.tile(self.log_id, ix, iy, self.tile_m, nearest, visit_scale))
        return out


def merge_tiles(tiles: Iterable[Tile], factor: int, visit_scale: float) -> list[Tile]:
    """Tiles ``factor`` times larger (per side), from the sums of the ones they cover. The nearest pose of a
    merged tile is the covered tiles' nearest pose closest to its centre (exact unless no state was nearer)."""
    if factor < 1:
        raise ValueError(f"factor must be at least 1, got {factor}")
    groups: dict[tuple[int, int, int], list[Tile]] = {}
    for tile in tiles:
        groups.setdefault((tile.log_id, tile.ix // factor, tile.iy // factor), []).append(tile)
    merged: list[Tile] = []
    for (log_id, ix, iy), parts in groups.items():
        tile_m = parts[0].tile_m * factor
        centre = ((ix + 0.5) * tile_m, (iy + 0.5) * tile_m)
        acc = _Acc(
            sum(p.entropy_sum for p in parts),
            sum(p.cells for p in parts),
            sum(p.visits for p in parts),
            [s for p in parts for s in p.state_ids],
        )
        posed = [p for p in parts if p.nearest_pose is not None]
        near = min(posed, key=lambda p: _dist2(p.nearest_pose, centre)) if posed else None
        nearest = (near.nearest_state_id, near.nearest_pose) if near else (None, None)
        merged.append(acc.tile(log_id, ix, iy, tile_m, nearest, visit_scale))
    return merged


def _dist2(pose: Pose | None, centre: tuple[float, float]) -> float:
    assert pose is not None
    return (pose[0] - centre[0]) ** 2 + (pose[1] - centre[1]) ** 2


def top_places(tiles: Sequence[Tile], k: int) -> list[Tile]:
    """The ``k`` best-scored tiles, ties broken by log and tile index so the order is stable."""
    return sorted(tiles, key=lambda t: (-t.score, t.log_id, t.ix, t.iy))[:k]


def score_raster(tiles: Sequence[Tile]) -> tuple[NDArray[np.float32], tuple[int, int]]:
    """One log's tiles as a (rows, cols) raster of scores (NaN where no tile), row 0 at the largest y; and the
    (ix, iy) of its lower-left tile. For a picture of the map."""
    if not tiles:
        return np.full((1, 1), np.nan, dtype=np.float32), (0, 0)
    ix0, ix1 = min(t.ix for t in tiles), max(t.ix for t in tiles)
    iy0, iy1 = min(t.iy for t in tiles), max(t.iy for t in tiles)
    raster = np.full((iy1 - iy0 + 1, ix1 - ix0 + 1), np.nan, dtype=np.float32)
    for t in tiles:
        raster[iy1 - t.iy, t.ix - ix0] = t.score
    return raster, (ix0, iy0)


def map_rgb(tiles: Sequence[Tile], vmax: float, scale: int = 8) -> NDArray[np.uint8]:
    """One log's map as an (H, W, 3) picture, north (largest y) up: black (score 0) through red to yellow
    (``vmax``), dark blue where no sampled state saw the tile; each tile ``scale`` pixels wide."""
    raster, _ = score_raster(tiles)
    seen = np.isfinite(raster)
    t = np.clip(np.where(seen, raster, 0.0) / (vmax if vmax > 0 else 1.0), 0.0, 1.0)
    rgb = np.stack([np.clip(2 * t, 0, 1) * 255, np.clip(2 * t - 1, 0, 1) * 255, 0 * t], axis=-1)
    rgb[~seen] = (20, 24, 48)
    out = rgb.astype(np.uint8)
    return out.repeat(scale, axis=0).repeat(scale, axis=1) if scale > 1 else out
