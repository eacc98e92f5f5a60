"""The procedural worlds: deterministic by seed, distinct styles, furnished sensibly, truth in the right frame."""

from __future__ import annotations

import numpy as np
import pytest

from perception.grid import Channel, GridSpec
from sim import polyline
from sim.errors import InvalidSimConfigError
from sim.labels import Label
from sim.world import World, _generate, generate_world


@pytest.fixture(scope="module")
def worlds() -> dict[str, World]:
    return {style: generate_world(style, 11, size_m=400.0) for style in ("grid", "suburban", "rural")}


def test_the_same_seed_gives_the_same_world_and_another_seed_another() -> None:
    build = _generate.__wrapped__  # bypass the cache: really generate twice
    a = build("suburban", 3, 300.0, 0.25)
    b = build("suburban", 3, 300.0, 0.25)
    c = build("suburban", 4, 300.0, 0.25)
    assert np.array_equal(a.road_raster, b.road_raster)
    assert np.array_equal(a.intensity_raster, b.intensity_raster)
    assert np.array_equal(a.scene.boxes.cx, b.scene.boxes.cx)
    assert not np.array_equal(a.road_raster, c.road_raster)


def test_default_world_covers_at_least_500_m_with_every_surface_and_object() -> None:
    world = generate_world("grid", 0)
    assert world.surface.shape[0] * world.raster_cell_m >= 500
    present = set(np.unique(world.label_raster).tolist())
    assert {Label.ROAD, Label.PARKING, Label.SIDEWALK, Label.LANE_MARKING, Label.TERRAIN} <= present
    objects = set(np.unique(world.scene.boxes.label).tolist()) | set(np.unique(world.scene.cylinders.label).tolist())
    assert {Label.BUILDING, Label.CAR, Label.POLE, Label.TRUNK} <= objects
    assert world.building_count > 50


def test_styles_have_different_road_shapes(worlds: dict[str, World]) -> None:
    def mean_curvature(world: World) -> float:
        return float(
            np.mean([np.median(polyline.curvature(polyline.resample(e.points, 2.0))) for e in world.network.edges])
        )

    grid, suburb, rural = worlds["grid"], worlds["suburban"], worlds["rural"]
    assert mean_curvature(grid) < 1e-3 < mean_curvature(suburb)
    assert suburb.network.islands and suburb.network.bulbs  # roundabouts and cul-de-sacs
    assert grid.road_raster.mean() > suburb.road_raster.mean() > rural.road_raster.mean()
    degrees = np.concatenate([w.network.degree() for w in worlds.values()])
    assert (degrees == 3).any() and (degrees == 4).any()  # T and X junctions
    lanes = {e.profile.lanes for w in worlds.values() for e in w.network.edges}
    widths = [2 * e.profile.drive_half_w for w in worlds.values() for e in w.network.edges if not e.profile.oneway]
    assert {1, 2, 4} <= lanes and 5.5 <= min(widths) and max(widths) <= 15.0


def test_objects_stand_where_they_belong(worlds: dict[str, World]) -> None:
    world = worlds["grid"]
    boxes, cyl = world.scene.boxes, world.scene.cylinders
    building = boxes.label == Label.BUILDING
    assert (world.surface.margin_at(boxes.cx[building], boxes.cy[building]) > 2.0).all()
    parked = boxes.label == Label.CAR
    assert (world.label_at(boxes.cx[parked], boxes.cy[parked]) == Label.PARKING).mean() > 0.95
    poles = cyl.label == Label.POLE
    assert not world.on_road(cyl.cx[poles], cyl.cy[poles]).any()


def test_true_state_follows_the_perception_convention(worlds: dict[str, World]) -> None:
    world = worlds["suburban"]
    grid = GridSpec(128, 40.0)
    edge = max(world.network.edges, key=lambda e: e.length)
    x0, y0 = edge.points[len(edge.points) // 2]
    state = world.true_state((float(x0), float(y0), np.pi / 2), grid)  # heading north: ego x north, ego y west
    assert state.shape == (6, 128, 128) and state.dtype == np.float32
    rows, cols = np.meshgrid(np.arange(128), np.arange(128), indexing="ij")
    ego_x = (64 - rows - 0.5) * grid.cell_m
    ego_y = (64 - cols - 0.5) * grid.cell_m
    expected = world.on_road(x0 - ego_y, y0 + ego_x)
    assert np.array_equal(state[Channel.ROAD] > 0.5, expected)
    assert state[Channel.ROAD][63:65, 63:65].all()  # standing on the road
    assert (state[Channel.OBSERVED] == 1).all()
    road = state[Channel.ROAD] > 0.5
    assert (state[Channel.INTENSITY][~road] == 0).all() and 0.1 < state[Channel.INTENSITY][road].mean() < 0.5


@pytest.mark.parametrize(("style", "size"), [("motorway", 600.0), ("grid", 50.0), ("grid", 1e6)])
def test_bad_world_arguments_are_refused(style: str, size: float) -> None:
    with pytest.raises(InvalidSimConfigError):
        generate_world(style, 0, size_m=size)
