"""The named world styles as fixed ``WorldParams``: a Manhattan grid, curvy suburbs, sparse rural roads.

These are the hand-tuned values the simulator always had; a named style's world for a seed is the same as it was
before worlds became parametric (the layout, surface and object generators draw exactly as they did). Their
sensor is ``DEFAULT_SENSOR``, which is also what ``SimConfig`` defaults to.
"""

from __future__ import annotations

from dataclasses import replace

from sim.labels import REFLECTIVITY, Label
from sim.lidar import SENSOR_HEIGHT_M
from sim.network import DEFAULT_BULB, RoadProfile
from sim.params import LayoutParams, Material, RoadParams, SceneParams, SensorParams, SurfaceParams, WorldParams

DEFAULT_SENSOR = SensorParams(
    beams=32, mount_height_m=SENSOR_HEIGHT_M, range_noise_m=0.02, dropout=0.02, intensity_gain=1.0
)
DEFAULT_MOVING_CARS = 12

GRID_BORDER = RoadProfile(lanes=2, lane_w=3.25, sidewalk_w=2.5)
GRID_PROFILES: tuple[tuple[float, RoadProfile], ...] = (
    (0.15, RoadProfile(lanes=4, lane_w=3.5, parking=True, sidewalk_w=4.0)),
    (0.15, RoadProfile(lanes=4, lane_w=3.25, sidewalk_w=3.5)),
    (0.15, RoadProfile(lanes=3, lane_w=3.25, sidewalk_w=3.0)),
    (0.30, RoadProfile(lanes=2, lane_w=3.25, parking=True, sidewalk_w=3.0)),
    (0.25, RoadProfile(lanes=2, lane_w=3.5, sidewalk_w=2.5)),
)
SUBURB_COLLECTOR = RoadProfile(lanes=2, lane_w=3.5, parking=True, sidewalk_w=2.0)
SUBURB_LOCAL = RoadProfile(lanes=2, lane_w=3.0, sidewalk_w=1.8)
SUBURB_CUL_DE_SAC = RoadProfile(lanes=1, lane_w=6.0, sidewalk_w=1.5, markings=False)
ROUNDABOUT_RING = RoadProfile(lanes=1, lane_w=7.0, sidewalk_w=2.0, oneway=True)
RURAL_MAIN = RoadProfile(lanes=2, lane_w=3.5)
RURAL_MINOR = RoadProfile(lanes=2, lane_w=3.0)
RURAL_TRACK = RoadProfile(lanes=1, lane_w=5.5, markings=False)


def _material(name: str, label: int, roughness_m: float, wavelength_m: float) -> Material:
    refl = REFLECTIVITY[label]
    return Material(name, refl.mean, refl.spread, roughness_m, wavelength_m)


# Order matters: one intensity patch is drawn per material, in this order (the order the labels always had).
NAMED_MATERIALS = (
    _material("asphalt", Label.ROAD, 0.006, 15.0),
    _material("parking", Label.PARKING, 0.006, 12.0),
    _material("paint", Label.LANE_MARKING, 0.006, 6.0),
    _material("paving", Label.SIDEWALK, 0.01, 10.0),
    _material("grass", Label.TERRAIN, 0.03, 8.0),
)


def _surface(relief_m: float) -> SurfaceParams:
    return SurfaceParams(
        materials=NAMED_MATERIALS,
        ground="grass",
        paint="paint",
        hill_m=0.7,
        undulation_m=0.2,
        relief_m=relief_m,
        grade=0.0,
        grade_dir_rad=0.0,
        cross_fall=0.0,
        cap_reach_m=0.0,
    )


# What a layout kind does not use stays at these values.
BASE_LAYOUT = LayoutParams(
    kind="grid",
    block_m=(80.0, 130.0),
    jitter_m=0.0,
    bend=0.0,
    stem_bend=0.0,
    wobble_m=(6.0, 22.0),
    crossing_chance=0.5,
    prune=0.0,
    roundabout_share=0.0,
    roundabout_r_m=(13.0, 16.0),
    cul_de_sac_rate=0.0,
    cul_de_sac_min=0,
    y_share=0.0,
    lots=0,
)


GRID_ROADS = RoadParams(GRID_BORDER, GRID_PROFILES, SUBURB_CUL_DE_SAC, ROUNDABOUT_RING, DEFAULT_BULB, 0.0)
SUBURB_ROADS = RoadParams(
    SUBURB_COLLECTOR, ((1.0, SUBURB_LOCAL),), SUBURB_CUL_DE_SAC, ROUNDABOUT_RING, DEFAULT_BULB, 0.0
)
RURAL_ROADS = RoadParams(RURAL_MAIN, ((1.0, RURAL_MINOR),), RURAL_TRACK, ROUNDABOUT_RING, DEFAULT_BULB, 0.0)

GRID_LAYOUT = replace(BASE_LAYOUT, prune=0.08)
SUBURB_LAYOUT = replace(
    BASE_LAYOUT,
    kind="suburban",
    block_m=(100.0, 140.0),
    jitter_m=14.0,
    bend=0.15,
    prune=0.15,
    roundabout_share=0.5,
    cul_de_sac_rate=0.25,
    cul_de_sac_min=2,
)
RURAL_LAYOUT = replace(BASE_LAYOUT, kind="rural", bend=0.12, stem_bend=0.1, cul_de_sac_min=2)

# Buildings (spacing, setback, depth, width, height, chance), trees (spacing, chance), poles, parked cars, fences,
# bushes, moving cars: SceneParams's fields in order.
GRID_SCENE = SceneParams(
    (14, 26), (0.5, 3.0), (12, 24), (12, 28), (8, 30), 0.9, 14.0, 0.6, 30.0, 0.65, 0.0, 2.0, DEFAULT_MOVING_CARS
)
SUBURB_SCENE = SceneParams(
    (16, 26), (4.0, 9.0), (9, 14), (9, 16), (4, 8), 0.8, 12.0, 0.7, 35.0, 0.5, 0.25, 6.0, DEFAULT_MOVING_CARS
)
RURAL_SCENE = SceneParams(
    (40, 90), (8.0, 25.0), (8, 16), (10, 22), (4, 7), 0.45, 10.0, 0.55, 50.0, 0.0, 0.6, 14.0, DEFAULT_MOVING_CARS
)


def _named_style(
    family: str, setting: str, roads: RoadParams, layout: LayoutParams, relief_m: float, scene: SceneParams
) -> WorldParams:
    """A named style: what sets it apart, with the named materials and ``DEFAULT_SENSOR`` every style shares."""
    return WorldParams(family, setting, roads, layout, _surface(relief_m), scene, DEFAULT_SENSOR)


PRESETS: dict[str, WorldParams] = {
    style.family: style
    for style in (
        _named_style("grid", "urban", GRID_ROADS, GRID_LAYOUT, 0.05, GRID_SCENE),
        _named_style("suburban", "suburban", SUBURB_ROADS, SUBURB_LAYOUT, 0.12, SUBURB_SCENE),
        _named_style("rural", "rural", RURAL_ROADS, RURAL_LAYOUT, 0.25, RURAL_SCENE),
    )
}
