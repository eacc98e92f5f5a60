"""Random worlds built from their parameters: the parameters really shape the roads, materials, objects and sensor;
worlds differ between seeds; a random drive is reproducible and says in its metadata what world it came from."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

import sim.log
import sim.world
from cli import main
from cli.commands.simulate import WORLDS as CLI_WORLDS
from sim import polyline
from sim.labels import Label
from sim.log import SimConfig, simulate_log
from sim.params import RoadParams, WorldParams
from sim.randomise import WORLDS, draw_world_params
from sim.truth import WORLD_METADATA
from sim.world import World, build_world, generate_world
from tests.sim.test_log import _clouds

SIZE_M, CELL_M = 300.0, 0.5  # coarse cells: these worlds are only measured, never driven
SEED = 3


def _every_class(roads: RoadParams, **change: object) -> RoadParams:
    streets = tuple((w, replace(r, **change)) for w, r in roads.streets)  # type: ignore[arg-type]
    return replace(
        roads,
        main=replace(roads.main, **change),  # type: ignore[arg-type]
        streets=streets,
        dead_end=replace(roads.dead_end, **change),  # type: ignore[arg-type]
        ring=replace(roads.ring, **change),  # type: ignore[arg-type]
    )


@pytest.fixture(scope="module")
def params() -> WorldParams:
    return draw_world_params("random", SEED)


@pytest.fixture(scope="module")
def world(params: WorldParams) -> World:
    return build_world(params, SEED, SIZE_M, CELL_M)


def test_a_random_world_is_its_seed_and_differs_between_seeds(world: World) -> None:
    again = generate_world("random", SEED, SIZE_M, CELL_M)
    assert np.array_equal(again.road_raster, world.road_raster)
    assert np.array_equal(again.surface.height, world.surface.height)
    assert again.params == world.params and again.style == "random"
    other = generate_world("random", SEED + 1, SIZE_M, CELL_M)
    assert not np.array_equal(other.road_raster, world.road_raster)
    widths = {e.profile.lane_w for e in world.network.edges}
    assert widths.isdisjoint({e.profile.lane_w for e in other.network.edges})


def test_roads_have_the_drawn_cross_sections(world: World, params: WorldParams) -> None:
    classes = [params.roads.main, params.roads.dead_end, params.roads.ring, *(r for _, r in params.roads.streets)]
    assert all(any(replace(e.profile, oneway=c.oneway) == c for c in classes) for e in world.network.edges)
    # At the middle of each long road, the carriageway ends at the drawn half width (lanes, parking or shoulder).
    hits = []
    for e in world.network.edges:
        if e.length < 60:
            continue
        pts = polyline.resample(e.points, 1.0)
        mid = len(pts) // 2
        normal = polyline.left_normals(pts)[mid]
        for side in (-1.0, 1.0):
            inner = pts[mid] + side * normal * (e.profile.half_w - 0.6)
            outer = pts[mid] + side * normal * (e.profile.half_w + 0.6)
            on = world.on_road(np.array([inner[0], outer[0]]), np.array([inner[1], outer[1]]))
            hits.append(bool(on[0]) and not bool(on[1]))
    assert len(hits) >= 8 and np.mean(hits) >= 0.9


def test_curb_heights_raise_everything_beside_the_road(params: WorldParams) -> None:
    flush = build_world(replace(params, roads=_every_class(params.roads, curb_m=0.0)), SEED, SIZE_M, CELL_M)
    raised = build_world(replace(params, roads=_every_class(params.roads, curb_m=0.2)), SEED, SIZE_M, CELL_M)
    step = raised.surface.height - flush.surface.height
    road = flush.road_raster
    assert np.array_equal(road, raised.road_raster)
    assert np.abs(step[road]).max() < 1e-6 and np.abs(step[~road] - 0.2).max() < 1e-5


def test_materials_set_the_intensity_and_the_open_ground(world: World, params: WorldParams) -> None:
    surface = world.surface
    assert surface.material is not None and surface.material_names == tuple(m.name for m in params.surface.materials)
    terrain = surface.labels == Label.TERRAIN
    ground = surface.material_names.index(params.surface.ground)
    assert np.mean(surface.material[terrain] == ground) > 0.8  # the rest is verge
    means = {}
    for k, m in enumerate(params.surface.materials):
        where = surface.material == k
        if where.sum() > 2000:
            means[m.name] = float(surface.intensity[where].mean())
            assert abs(means[m.name] - m.reflectivity) < m.spread + 0.01, (m, means[m.name])
    assert "paint" in means and means["paint"] > max(v for k, v in means.items() if k != "paint")


def test_the_scene_follows_its_densities(params: WorldParams) -> None:
    bare = replace(params, scene=replace(params.scene, building_chance=0.0, parked_chance=0.0))
    empty = build_world(bare, SEED, SIZE_M, CELL_M)
    assert empty.building_count == 0 and not (empty.scene.boxes.label == Label.CAR).any()
    busy = build_world(replace(params, scene=replace(params.scene, building_chance=1.0)), SEED, SIZE_M, CELL_M)
    assert busy.building_count > 10


def test_the_held_out_world_has_no_curbs_no_sidewalks_and_dirt_around_concrete() -> None:
    world = generate_world("random-holdout", 2, SIZE_M, CELL_M)
    surface = world.surface
    assert surface.material is not None
    names = np.array(surface.material_names)[surface.material]
    assert not (surface.labels == Label.SIDEWALK).any()
    assert set(np.unique(names[world.road_raster]).tolist()) <= {"concrete", "paint"}
    assert set(np.unique(names[surface.labels == Label.TERRAIN]).tolist()) == {"dirt"}
    setback = world.params.scene.building_setback[0]
    buildings = world.scene.boxes.label == Label.BUILDING
    cx, cy = world.scene.boxes.cx[buildings], world.scene.boxes.cy[buildings]
    assert (surface.margin_at(cx, cy) > setback).all()  # sparse buildings far back


def test_a_short_random_drive_says_what_world_it_came_from(tmp_path: Path) -> None:
    config = SimConfig(world="random", seed=SEED, size_m=SIZE_M, duration_s=0.3, columns=360, moving_cars=2)
    path = tmp_path / "random.mcap"
    summary = simulate_log(path, config)
    drawn = draw_world_params("random", SEED)
    with open(path, "rb") as stream:
        meta = next(m.metadata for m in make_reader(stream).iter_metadata() if m.name == WORLD_METADATA)
    assert meta["style"] == meta["family"] == "random" and meta["layout"] == drawn.layout.kind
    assert meta["params"] == drawn.to_json() and json.loads(meta["params"])["roads"]["main"]["lane_w"] > 0
    assert int(meta["beams"]) == summary.beams == drawn.sensor.beams  # drawn: the config left it unset
    assert float(meta["sensor_height_m"]) == drawn.sensor.mount_height_m
    assert float(meta["intensity_gain"]) == drawn.sensor.intensity_gain
    assert meta["moving_cars"] == "2"  # set by the caller: wins over the drawn count
    world = generate_world("random", SEED, SIZE_M)
    for points, pose in _clouds(path):
        ground_z = float(world.ground_height(pose[:1, 3], pose[1:2, 3])[0])
        assert pose[2, 3] - ground_z == pytest.approx(drawn.sensor.mount_height_m, abs=1e-6)
        elevation = np.degrees(np.arctan2(points["z"], np.hypot(points["x"], points["y"])))
        assert drawn.sensor.beams // 2 <= len(np.unique(np.round(elevation, 1))) <= drawn.sensor.beams + 4


def test_pwm_simulate_random_is_byte_identical_for_a_seed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert CLI_WORLDS == WORLDS
    fast = ["--world", "random", "--duration", "0.2", "--size", "300", "--columns", "360", "--moving-cars", "1"]

    def run(name: str, seed: int) -> bytes:
        sim.world._generate.cache_clear()  # really generate the world again
        sim.log._truth_npz.cache_clear()
        out = tmp_path / name
        assert main(["--data-dir", str(tmp_path), "simulate", "--out", str(out), "--seed", str(seed), *fast]) == 0
        return out.read_bytes()

    first, second, other = run("a.mcap", 4), run("b.mcap", 4), run("c.mcap", 5)
    assert first == second and first != other
    capsys.readouterr()
