"""A complete simulated world: road network, ground rasters, static objects, and the truth derived from them.

Truth raster convention (also written into every log's metadata): world x east, y north, metres;
``col = floor((x - origin_x) / cell_m)``, ``row = floor((y - origin_y) / cell_m)``; row 0 is the southern edge.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from perception.grid import Channel, GridSpec, empty_state
from sim.errors import InvalidSimConfigError
from sim.labels import Label
from sim.layouts import LAYOUTS
from sim.lidar import SENSOR_HEIGHT_M
from sim.network import RoadNetwork
from sim.params import WorldParams
from sim.placement import furnish
from sim.randomise import WORLDS, draw_world_params
from sim.scene import Scene
from sim.surface import Surface, rasterise

log = logging.getLogger(__name__)

DEFAULT_CELL_M = 0.25
MIN_SIZE_M = 200.0
MAX_SIZE_M = 2000.0
ELEVATION_OFFSET_M, ELEVATION_SPAN_M = 5.0, 10.0  # perception's ELEVATION mapping: (z + 5) / 10


@dataclass
class World:
    """One seeded world. Treat as read-only: worlds are cached and shared between logs.

    ``style`` is a named style or a random family; ``params`` every value its generators used.
    """

    style: str
    seed: int
    size_m: float
    network: RoadNetwork
    surface: Surface
    scene: Scene
    params: WorldParams

    @property
    def road_raster(self) -> NDArray[np.bool_]:
        """True where a car may drive (road, parking, lane markings); shape (H, W), see the module docstring."""
        return self.surface.road

    @property
    def intensity_raster(self) -> NDArray[np.float32]:
        """Mean lidar intensity of the ground in [0, 1]."""
        return self.surface.intensity

    @property
    def label_raster(self) -> NDArray[np.uint8]:
        return self.surface.labels

    @property
    def raster_origin_xy(self) -> tuple[float, float]:
        return self.surface.origin_xy

    @property
    def raster_cell_m(self) -> float:
        return self.surface.cell_m

    def ground_height(self, x: NDArray[np.floating], y: NDArray[np.floating]) -> NDArray[np.float32]:
        return self.surface.height_at(x, y)

    def true_state(
        self, pose_xy_yaw: tuple[float, float, float], grid: GridSpec, sensor_height_m: float = SENSOR_HEIGHT_M
    ) -> NDArray[np.float32]:
        """The complete true BEV state (6, H, W) around a pose, in the perception convention.

        ROAD is 1/0 from the road raster, INTENSITY the ground intensity where road (0 elsewhere), OBSERVED 1
        everywhere, ELEVATION the ground height relative to the sensor (``sensor_height_m`` above the ground at
        the pose) mapped like perception does, DYNAMIC and INTENSITY_STD 0. Cells beyond the world are not road.
        """
        px, py, yaw = (float(v) for v in pose_xy_yaw)
        centres = grid.cell_centres()
        ex, ey = centres[..., 0], centres[..., 1]
        c, s = np.cos(yaw), np.sin(yaw)
        wx = px + c * ex - s * ey
        wy = py + s * ex + c * ey
        ox, oy = self.raster_origin_xy
        cell = self.raster_cell_m
        rows = np.floor((wy - oy) / cell).astype(np.intp)
        cols = np.floor((wx - ox) / cell).astype(np.intp)
        h, w = self.surface.shape
        inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
        rows_c, cols_c = np.clip(rows, 0, h - 1), np.clip(cols, 0, w - 1)
        state = empty_state(grid)
        road = self.road_raster[rows_c, cols_c] & inside
        state[Channel.ROAD] = road
        state[Channel.INTENSITY] = np.where(road, self.intensity_raster[rows_c, cols_c], 0.0)
        state[Channel.OBSERVED] = 1.0
        sensor_z = float(self.ground_height(np.array([px]), np.array([py]))[0]) + sensor_height_m
        rel = self.surface.height[rows_c, cols_c] - sensor_z
        state[Channel.ELEVATION] = np.clip((rel + ELEVATION_OFFSET_M) / ELEVATION_SPAN_M, 0.0, 1.0)
        state[Channel.INTENSITY_STD] = 0.0
        state[Channel.DYNAMIC] = 0.0
        return state

    def label_at(self, x: NDArray[np.floating], y: NDArray[np.floating]) -> NDArray[np.uint8]:
        rows, cols = self.surface.cell_index(x, y)
        return self.surface.labels[rows, cols]

    def on_road(self, x: NDArray[np.floating], y: NDArray[np.floating]) -> NDArray[np.bool_]:
        rows, cols = self.surface.cell_index(x, y)
        return self.road_raster[rows, cols]

    @property
    def building_count(self) -> int:
        return int(np.count_nonzero(self.scene.boxes.label == Label.BUILDING))


def validate_world_args(style: str, size_m: float, cell_m: float) -> None:
    if style not in WORLDS:
        raise InvalidSimConfigError(f"unknown world style {style!r}; choose one of {', '.join(WORLDS)}")
    _validate_extent(size_m, cell_m)


def _validate_extent(size_m: float, cell_m: float) -> None:
    if not MIN_SIZE_M <= size_m <= MAX_SIZE_M:
        raise InvalidSimConfigError(f"world size must be {MIN_SIZE_M:g}..{MAX_SIZE_M:g} m, got {size_m:g}")
    if not 0.1 <= cell_m <= 1.0:
        raise InvalidSimConfigError(f"raster cell must be 0.1..1.0 m, got {cell_m:g}")


def build_world(params: WorldParams, seed: int, size_m: float, cell_m: float = DEFAULT_CELL_M) -> World:
    """A world from explicit parameters (not cached): ``generate_world`` with ``params`` instead of the ones its
    style or family draws for ``seed``. The seed still drives the layout, surface and object generators."""
    _validate_extent(float(size_m), float(cell_m))
    # Independent streams per stage, so that changing how one stage draws does not reshuffle the others (the
    # parameters themselves come from streams of their own, see sim.randomise).
    layout_rng, surface_rng, object_rng = (np.random.default_rng([seed, k]) for k in range(3))
    network = LAYOUTS[params.layout.kind](layout_rng, size_m, params.roads, params.layout)
    surface = rasterise(network, size_m, cell_m, surface_rng, params.surface)
    # The truth attachment stores intensity as uint8; quantise here so the world and its attachment agree exactly.
    surface.intensity = (np.round(surface.intensity * 255) / 255).astype(np.float32)
    scene = furnish(network, surface, object_rng, size_m, params.scene)
    log.info("world %s seed %d: %d roads, %d objects", params.family, seed, len(network.edges), scene.count)
    return World(params.family, seed, size_m, network, surface, scene, params)


@lru_cache(maxsize=4)
def _generate(style: str, seed: int, size_m: float, cell_m: float) -> World:
    return build_world(draw_world_params(style, seed), seed, size_m, cell_m)


def generate_world(style: str, seed: int, size_m: float = 600.0, cell_m: float = DEFAULT_CELL_M) -> World:
    """The world of ``style`` (a named style or a random family, see ``sim.randomise.WORLDS``) and ``seed``
    (deterministic; the last few are cached)."""
    validate_world_args(style, float(size_m), float(cell_m))
    return _generate(style, int(seed), float(size_m), float(cell_m))
