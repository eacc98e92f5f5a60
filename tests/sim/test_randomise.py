"""World parameters drawn by family: reproducible from the seed, each within its documented range (the tables in
sim.randomise and docs/sim-worlds.md, copied here on purpose), the held-out family apart by construction, and
the named styles unchanged presets. Only parameters are drawn here: no world is generated."""

from __future__ import annotations

import json
from dataclasses import asdict
from typing import Any

import numpy as np
import pytest

from sim.errors import InvalidSimConfigError
from sim.layouts import LAYOUTS
from sim.log import SimConfig
from sim.network import VERGE_KINDS, RoadProfile
from sim.params import LAYOUT_KINDS, WorldParams
from sim.presets import DEFAULT_SENSOR, PRESETS
from sim.randomise import WORLDS, draw_world_params

DRAWS = 300
PAVED = {"asphalt_new", "asphalt_worn", "concrete"}
MATERIAL_RANGES = {  # name: (reflectivity, roughness m)
    "asphalt_new": ((0.10, 0.20), (0.003, 0.006)),
    "asphalt_worn": ((0.17, 0.28), (0.005, 0.012)),
    "concrete": ((0.26, 0.40), (0.003, 0.008)),
    "gravel": ((0.24, 0.38), (0.012, 0.03)),
    "grass": ((0.30, 0.48), (0.02, 0.05)),
    "dirt": ((0.22, 0.36), (0.015, 0.04)),
    "paint": ((0.55, 0.85), (0.003, 0.006)),
    "paving": ((0.28, 0.42), (0.006, 0.015)),
}
KINDS = {"urban": {"grid", "suburban"}, "suburban": {"suburban", "grid"}, "rural": {"rural", "suburban"}}
# The scene's bounds as docs/sim-worlds.md tabulates them: (low end, high end - low end) of each drawn range, or
# (lo, hi) of each number. The ``random`` family, one entry per setting (urban, suburban, rural):
RANDOM_SCENE: dict[str, tuple[Any, Any, Any]] = {
    "building_spacing": (((12, 18), (6, 14)), ((14, 20), (6, 14)), ((35, 60), (20, 50))),
    "building_setback": (((0.3, 1.5), (1, 3)), ((3, 6), (2, 6)), ((6, 12), (6, 20))),
    "building_depth": (((10, 14), (6, 12)), ((8, 10), (3, 6)), ((7, 10), (4, 8))),
    "building_width": (((10, 14), (8, 16)), ((8, 10), (4, 8)), ((9, 12), (6, 12))),
    "building_height": (((6, 10), (8, 25)), ((3.5, 5), (2, 5)), ((3.5, 5), (1.5, 3.5))),
    "building_chance": ((0.75, 0.95), (0.6, 0.9), (0.25, 0.6)),
    "tree_spacing": ((10, 18), (9, 16), (8, 14)),
    "tree_chance": ((0.3, 0.8), (0.5, 0.9), (0.4, 0.8)),
    "pole_spacing": ((25, 40), (28, 45), (40, 70)),
    "parked_chance": ((0.4, 0.8), (0.2, 0.7), (0, 0.2)),
    "fence_chance": ((0, 0.1), (0.1, 0.45), (0.3, 0.8)),
    "bush_per_ha": ((0.5, 4), (3, 10), (8, 20)),
    "moving_cars": ((6, 30), (3, 20), (0, 10)),
}
# The held-out family's industrial setting (``random-holdout``):
INDUSTRIAL_SCENE: dict[str, Any] = {
    "building_spacing": ((50, 70), (30, 60)),
    "building_setback": ((15, 25), (5, 20)),
    "building_depth": ((20, 30), (10, 20)),
    "building_width": ((25, 35), (10, 25)),
    "building_height": ((6, 9), (2, 6)),
    "building_chance": (0.35, 0.65),
    "tree_spacing": (15, 30),
    "tree_chance": (0, 0.15),
    "pole_spacing": (40, 80),
    "parked_chance": (0.05, 0.35),
    "fence_chance": (0.2, 0.6),
    "bush_per_ha": (0, 1.5),
    "moving_cars": (0, 8),
}
SCENE = {
    **{
        setting: {name: bounds[k] for name, bounds in RANDOM_SCENE.items()}
        for k, setting in enumerate(("urban", "suburban", "rural"))
    },
    "industrial": INDUSTRIAL_SCENE,
}


@pytest.fixture(scope="module")
def random_draws() -> list[WorldParams]:
    return [draw_world_params("random", seed) for seed in range(DRAWS)]


@pytest.fixture(scope="module")
def holdout_draws() -> list[WorldParams]:
    return [draw_world_params("random-holdout", seed) for seed in range(DRAWS)]


def _classes(p: WorldParams) -> list[tuple[str, RoadProfile]]:
    roads = p.roads
    return [("main", roads.main), *(("street", s) for _, s in roads.streets), ("dead_end", roads.dead_end)] + [
        ("ring", roads.ring)
    ]


def within(value: float, lo: float, hi: float) -> bool:
    return lo - 1e-9 <= value <= hi + 1e-9


def _check_scene(p: WorldParams) -> None:
    for name, bounds in SCENE[p.setting].items():
        value = getattr(p.scene, name)
        if isinstance(value, tuple):
            (lo, hi), (extra_lo, extra_hi) = bounds
            assert within(value[0], lo, hi) and within(value[1] - value[0], extra_lo, extra_hi), (name, value)
        else:
            assert within(value, *bounds), (name, value)


def test_the_same_seed_gives_the_same_params_and_another_seed_others() -> None:
    for family in ("random", "random-holdout"):
        a, b, c = (draw_world_params(family, s) for s in (41, 41, 42))
        assert a == b and a.to_json() == b.to_json() and hash(a) == hash(b)
        assert a != c
        assert json.loads(a.to_json()) == json.loads(json.dumps(asdict(a)))  # every field, as plain JSON
    # Each group has its own stream: the same seed in the two families shares the sensor draw exactly.
    assert draw_world_params("random", 5).sensor == draw_world_params("random-holdout", 5).sensor


def test_road_classes_stay_in_their_documented_ranges(random_draws: list[WorldParams]) -> None:
    for p in random_draws:
        assert p.family == "random" and p.layout.kind in KINDS[p.setting]
        assert 1 <= len(p.roads.streets) <= 3 and all(within(w, 0.2, 1.0) for w, _ in p.roads.streets)
        assert p.roads.bulb is None
        assert p.roads.oneway_share == 0 or within(p.roads.oneway_share, 0.1, 0.5)
        assert p.layout.kind == "grid" or p.roads.oneway_share == 0
        for role, r in _classes(p):
            # Rings are drawn for an urban or a suburban setting (a roundabout is never rural).
            setting = p.setting if role != "ring" else ("urban" if p.setting == "urban" else "suburban")
            assert r.lanes in {1, 2, 3, 4}
            if r.lanes >= 2:
                assert within(r.lane_w, 2.75, 3.75), (role, r)
            else:
                assert within(r.lane_w, 5.5, 8.0) if role == "ring" else within(r.lane_w, 4.5, 6.5)
            assert r.oneway == (role == "ring")
            assert not r.parking or role in ("main", "street")
            walk = (1.5, 4.5) if setting == "urban" else (1.2, 2.8)
            assert r.sidewalk_w == 0 or within(r.sidewalk_w, *walk), (role, setting, r.sidewalk_w)
            assert r.curb_m is not None
            if r.sidewalk_w > 0:
                assert r.curb_m == 0 or within(r.curb_m, 0.08, 0.2)
            else:
                assert r.curb_m == 0 or within(r.curb_m, 0.01, 0.05) or within(r.curb_m, 0.08, 0.18)
            assert r.verge in VERGE_KINDS
            verge_hi = 4.0 if setting == "rural" else 3.0
            assert (r.verge_w == 0) if r.verge == "none" else within(r.verge_w, 0.5, verge_hi)
            assert r.shoulder_w == 0 or (within(r.shoulder_w, 0.3, 1.5) and not r.parking and role != "ring")
            assert r.surface in PAVED or (r.surface == "gravel" and role == "dead_end" and p.setting == "rural")
            assert r.parking_surface in PAVED and r.sidewalk_surface in {"paving", "concrete"}


def test_layout_surface_scene_and_sensor_stay_in_their_documented_ranges(random_draws: list[WorldParams]) -> None:
    for p in random_draws:
        lay = p.layout
        assert within(lay.roundabout_r_m[0], 11, 15) and within(lay.roundabout_r_m[1] - lay.roundabout_r_m[0], 1, 4)
        if lay.kind == "grid":
            lo, hi = lay.block_m
            assert within(lo, 65, 110) and within(hi - lo, 15, 50)
            assert lay.jitter_m == 0 or within(lay.jitter_m, 2, 10)
            assert lay.bend == 0 or within(lay.bend, 0.01, 0.06)
            assert within(lay.prune, 0, 0.2) and within(lay.cul_de_sac_rate, 0, 0.15) and lay.cul_de_sac_min == 0
            assert lay.roundabout_share == 0 or within(lay.roundabout_share, 0.1, 0.4)
            assert lay.y_share == 0 or within(lay.y_share, 0.2, 0.8)
            assert 0 <= lay.lots <= 3
        elif lay.kind == "suburban":
            lo, hi = lay.block_m
            assert within(lo, 85, 120) and within(hi - lo, 15, 45) and within(lay.jitter_m, 4, 20)
            assert within(lay.bend, 0.04, 0.25) and within(lay.prune, 0.05, 0.25)
            assert within(lay.roundabout_share, 0.2, 0.7) and within(lay.cul_de_sac_rate, 0.1, 0.4)
            assert lay.cul_de_sac_min == 2 and within(lay.y_share, 0, 0.6) and 0 <= lay.lots <= 2
        else:
            lo, hi = lay.wobble_m
            assert within(lo, 3, 10) and within(hi - lo, 6, 20) and within(lay.crossing_chance, 0.2, 0.8)
            assert within(lay.bend, 0.04, 0.2) and within(lay.stem_bend, 0.03, 0.15)
            assert 1 <= lay.cul_de_sac_min <= 4 and within(lay.y_share, 0.2, 0.8) and 0 <= lay.lots <= 1
        s = p.surface
        assert [m.name for m in s.materials] == list(MATERIAL_RANGES) and s.ground == "grass" and s.paint == "paint"
        for m in s.materials:
            refl, rough = MATERIAL_RANGES[m.name]
            assert within(m.reflectivity, *refl) and within(m.roughness_m, *rough), m
            assert within(m.spread, 0.04, 0.10) if m.name == "paint" else within(m.spread, 0.02, 0.06)
        assert within(s.hill_m, 0.2, 2.0) and within(s.undulation_m, 0.05, 0.4)
        relief = {"urban": (0.03, 0.1), "suburban": (0.08, 0.2), "rural": (0.15, 0.4)}[p.setting]
        assert within(s.relief_m, *relief) and within(s.grade_dir_rad, 0, 2 * np.pi)
        assert s.grade == 0 or within(s.grade, 0.005, 0.05)
        assert s.cross_fall == 0 or within(s.cross_fall, 0.005, 0.025)
        _check_scene(p)
        sensor = p.sensor
        assert sensor.beams in {16, 32, 64, 128} and within(sensor.mount_height_m, 1.2, 2.2)
        assert within(sensor.range_noise_m, 0.005, 0.04) and within(sensor.dropout, 0, 0.08)
        assert within(sensor.intensity_gain, 0.7, 1.3)


def test_the_random_family_really_varies_and_covers_every_option(random_draws: list[WorldParams]) -> None:
    first = random_draws[:20]
    assert len({p.roads.main.lane_w for p in first}) == 20  # continuous draws: all different
    assert len({p.sensor.beams for p in first}) >= 3 and len({p.layout.kind for p in first}) == 3
    profiles = [r for p in random_draws for _, r in _classes(p)]
    assert {r.verge for r in profiles} == set(VERGE_KINDS)
    assert {r.lanes for r in profiles} == {1, 2, 3, 4}
    assert {r.surface for r in profiles} == PAVED | {"gravel"}
    assert any(r.curb_m == 0 for r in profiles) and any(r.curb_m and r.curb_m > 0.08 for r in profiles)
    assert any(r.parking for r in profiles) and any(r.shoulder_w > 0 for r in profiles)
    assert any(not r.markings for r in profiles) and any(r.sidewalk_w == 0 for r in profiles)
    assert {p.sensor.beams for p in random_draws} == {16, 32, 64, 128}
    assert {p.setting for p in random_draws} == {"urban", "suburban", "rural"}
    layouts = [p.layout for p in random_draws]
    assert any(x.y_share > 0 for x in layouts) and any(x.lots > 0 for x in layouts)
    assert any(x.kind == "grid" and x.roundabout_share > 0 for x in layouts)
    assert any(p.roads.oneway_share > 0 for p in random_draws)
    assert any(p.surface.grade > 0 for p in random_draws) and any(p.surface.cross_fall > 0 for p in random_draws)


def test_the_held_out_family_is_apart_by_construction(
    random_draws: list[WorldParams], holdout_draws: list[WorldParams]
) -> None:
    for p in holdout_draws:
        assert p.family == "random-holdout" and p.setting == "industrial" and p.layout.kind == "grid"
        assert p.surface.ground == "dirt" and p.roads.oneway_share == 0
        assert p.layout.roundabout_share == 0 and p.layout.bend == 0 and p.layout.y_share == 0
        assert 2 <= p.layout.lots <= 5 and within(p.layout.block_m[0], 150, 190)
        for role, r in _classes(p):
            assert r.curb_m == 0 and r.sidewalk_w == 0 and not r.parking
            assert r.verge == "dirt" and within(r.verge_w, 1.0, 4.0)
            assert r.surface == r.parking_surface == "concrete"
            if r.lanes >= 2:
                assert within(r.lane_w, 4.0, 4.75), (role, r)
        _check_scene(p)
        s = p.surface
        assert within(s.hill_m, 0.1, 0.6) and within(s.undulation_m, 0.02, 0.2) and within(s.relief_m, 0.05, 0.3)
        assert (s.grade == 0 or within(s.grade, 0.002, 0.02)) and within(s.cross_fall, 0, 0.01)
        assert within(p.layout.prune, 0.1, 0.3) and within(p.layout.cul_de_sac_rate, 0.05, 0.2)
    # What sets the held-out family apart never occurs in the pretraining family.
    for p in random_draws:
        assert p.surface.ground == "grass"
        assert all(r.lane_w <= 3.75 for _, r in _classes(p) if r.lanes >= 2)
    marked = np.mean([r.markings for p in holdout_draws for _, r in _classes(p)])
    assert 0.15 < marked < 0.35  # few markings (p .25)


def test_named_styles_are_fixed_presets_and_keep_their_sensor() -> None:
    for name, preset in PRESETS.items():
        assert all(draw_world_params(name, seed) is preset for seed in (0, 1, 99))
        assert preset.sensor == DEFAULT_SENSOR and preset.scene.moving_cars == 12
        config = SimConfig(world=name, seed=3)
        assert config.resolved() == config  # a named style's drive is the config's defaults, as before
    assert PRESETS["grid"].layout.prune == 0.08 and PRESETS["suburban"].layout.roundabout_share == 0.5
    assert WORLDS == ("grid", "suburban", "rural", "random", "random-holdout")
    assert tuple(LAYOUTS) == LAYOUT_KINDS  # every layout kind a draw may name has a generator
    with pytest.raises(InvalidSimConfigError):
        draw_world_params("moon", 0)


def test_a_random_world_draws_its_sensor_unless_the_caller_sets_it() -> None:
    drawn = draw_world_params("random", 9)
    config = SimConfig(world="random", seed=9).resolved()
    assert (config.beams, config.sensor_height_m, config.range_noise_m) == (
        drawn.sensor.beams,
        drawn.sensor.mount_height_m,
        drawn.sensor.range_noise_m,
    )
    assert (config.dropout, config.intensity_gain, config.moving_cars) == (
        drawn.sensor.dropout,
        drawn.sensor.intensity_gain,
        drawn.scene.moving_cars,
    )
    beams = 64 if drawn.sensor.beams != 64 else 16
    explicit = SimConfig(world="random", seed=9, beams=beams, dropout=0.0, moving_cars=0).resolved()
    assert (explicit.beams, explicit.dropout, explicit.moving_cars) == (beams, 0.0, 0)
    assert explicit.sensor_height_m == drawn.sensor.mount_height_m  # what was not given is still drawn
    assert SimConfig.build(world="random-holdout").world == "random-holdout"
