"""Random world families: every parameter of a world drawn from a documented distribution, by seed.

``draw_world_params(family, seed)`` gives a ``WorldParams``. ``random`` is the pretraining family: a broad mix of
urban, suburban and rural settings that covers the named styles' flavours and much around them. ``random-holdout``
is an industrial desert that ``random`` never draws (see "Held out by construction" below), so a model can be
scored on a family it never saw. The named styles (``grid``, ``suburban``, ``rural``) are accepted too and give
their fixed presets (``sim.presets``): degenerate distributions of the same parameters.

Reproducibility: each group of parameters has its own stream ``np.random.default_rng([seed, k])`` (k = 20 setting
and layout kind, 21 roads, 22 layout, 23 surface, 24 scene, 25 sensor; the world's generators use k = 0..2 and the
drive 10..13), so the same seed always gives the same parameters, and drawing one group differently never
reshuffles another. Values are rounded to 4 decimals (they go into every log's metadata). docs/sim-worlds.md has
the same tables.

Notation: U(a, b) uniform; {x: p, ...} a choice with probabilities; "0, or (p q) U(a, b)" zero, or with probability
q a uniform draw; "low end U(a, b), high end low + U(c, d)" a range whose ends are drawn; a / b / c the values for
the urban / suburban / rural settings.

The ``random`` family:

parameter               distribution                                                    why
======================  ==============================================================  ==============================
*Setting and layout*
setting                 {urban .35, suburban .4, rural .25}                             the three flavours of the
                                                                                        named styles
layout kind             urban {grid .85, suburban .15}; suburban {suburban .75, grid    mostly the setting's own
                        .25}; rural {rural .85, suburban .15}                           network, sometimes another one
*Roads (one profile per road class)*
street classes          1, 2 or 3, equally likely; weights U(0.2, 1)                    one street kind per world is
                                                                                        too uniform
lanes, main road        {2: .45, 3: .15, 4: .4} / {2: .85, 4: .15} / {2: .9, 4: .1}     arterials are wider than
                                                                                        streets
lanes, streets          {1: .1, 2: .6, 3: .1, 4: .2} / {1: .15, 2: .85} / {1: .2, 2:    single-track streets exist
                        .8}
lanes, dead ends,       {1: .7, 2: .3}
rings
lane width (m)          2 or more lanes U(2.75, 3.75); one two-way lane U(4.5, 6.5);    real lane widths; one lane is
                        one ring lane U(5.5, 8.0)                                       a whole narrow carriageway
one-way                 grid layouts only: a share 0, or (p .5) U(0.1, 0.5), of the     city-centre one-way systems
                        inner street lines, each either way; rings always
markings                main .97 / .95 / .9; streets .85 / .75 / .6; dead ends .2;      minor roads are often
                        rings .8                                                        unpainted
parking lane            main road and streets .45 / .3 / .05                            kerbside parking is urban
sidewalk                p .97 / .85 / .1; width U(1.5, 4.5) urban, U(1.2, 2.8)          towns have sidewalks, fields
                        otherwise; rings as urban or suburban                           rarely
curb height (m)         with a sidewalk U(0.08, 0.2), or 0 (p .1); without: 0 (p .4),   none, a lip of asphalt, or a
                        U(0.01, 0.05) (p .4), U(0.08, 0.18) (p .2)                      real curb
verge kind              {none .55, grass .3, gravel .1, dirt .05} / {none .25, grass    the strip between the road and
                        .55, gravel .12, dirt .08} / {none .1, grass .45, gravel .25,   its sidewalk or fields
                        dirt .2}
verge width (m)         U(0.5, 3.0); rural U(0.5, 4.0)
shoulder (m)            U(0.3, 1.5) with p .05 / .15 / .5, else 0; none beside a        paved, outside the edge line
                        parking lane or on rings
lane surface            {asphalt_new .35, asphalt_worn .5, concrete .15}; rural dead    worn asphalt is the commonest;
                        ends {gravel .5, asphalt_worn .4, concrete .1}                  farm tracks are often gravel
parking surface         {asphalt_new .25, asphalt_worn .55, concrete .2}                strips and lots are paved
                                                                                        apart from the lanes
sidewalk surface        {paving .7, concrete .3}
*Layout*
block (m), grid         low end U(65, 110), high end low + U(15, 50)                    tight European blocks to long
                                                                                        American ones
block (m), suburban     low end U(85, 120), high end low + U(15, 45)
jitter (m)              grid 0, or (p .4) U(2, 10); suburban U(4, 20)                   regular lattices and irregular
                                                                                        ones
bend (curvature)        grid 0, or (p .4) U(0.01, 0.06); suburban U(0.04, 0.25); rural  straight grids, curvy suburbs;
                        U(0.04, 0.2), its stems U(0.03, 0.15)                           a share of the road's length
rural loop wobble (m)   low end U(3, 10), high end low + U(6, 20)
rural X crossing        U(0.2, 0.8)                                                     T or X where the crossing road
                                                                                        meets the chord
prune (T junctions)     grid U(0, 0.2); suburban U(0.05, 0.25)                          missing streets turn X
                                                                                        crossings into T
roundabouts             share of inner crossings: grid 0, or (p .25) U(0.1, 0.4);
                        suburban U(0.2, 0.7); radius low end U(11, 15), high end low +
                        U(1, 4)
cul-de-sacs             per crossing: grid 0, or (p .4) U(0.03, 0.15); suburban U(0.1,
                        0.4), at least 2; rural 1 to 4
Y junctions             grid 0, or (p .5) U(0.2, 0.8); suburban U(0, 0.6); rural        share of cul-de-sacs forking
                        U(0.2, 0.8)                                                     off at 40-60 degrees
parking lots            grid 0 to 3, suburban 0 to 2, rural 0 or 1 (tried)
*Surfaces (materials and relief)*
reflectivity            asphalt_new U(0.10, 0.20), asphalt_worn U(0.17, 0.28),          fresh asphalt darkest, paint
                        concrete U(0.26, 0.40), gravel U(0.24, 0.38), grass U(0.30,     brightest; neighbours overlap,
                        0.48), dirt U(0.22, 0.36), paint U(0.55, 0.85), paving U(0.28,  as real ones do
                        0.42)
reflectivity spread     U(0.02, 0.06); paint U(0.04, 0.10)                              patch-to-patch variation in a
                                                                                        material
roughness (m)           asphalt_new U(0.003, 0.006), asphalt_worn U(0.005, 0.012),      height noise per cell: smooth
                        concrete U(0.003, 0.008), gravel U(0.012, 0.03), grass U(0.02,  paving, rough ground
                        0.05), dirt U(0.015, 0.04), paint U(0.003, 0.006), paving
                        U(0.006, 0.015)
open ground             grass                                                           vegetated surroundings (the
                                                                                        held-out family: dirt)
hills (m)               220 m waves U(0.2, 2.0); 70 m waves U(0.05, 0.4)                flat towns to rolling country
relief off the road     U(0.03, 0.1) / U(0.08, 0.2) / U(0.15, 0.4)                      mown verges to rough fields
(m)
grade                   0, or (p .6) U(0.005, 0.05); direction U(0, 2 pi)               a whole world on a slope, up
                                                                                        to 5 %
banking (cross fall)    0, or (p .7) U(0.005, 0.025)                                    the crown of a drained
                                                                                        carriageway
*Scene (urban / suburban / rural)*
building spacing (m)    low end U(12, 18) / U(14, 20) / U(35, 60); high end low + U(6,  terraces to scattered farms
                        14) / U(6, 14) / U(20, 50)
building setback (m)    low end U(0.3, 1.5) / U(3, 6) / U(6, 12); high end low + U(1,   from the back of the sidewalk
                        3) / U(2, 6) / U(6, 20)                                         or verge
building depth (m)      low end U(10, 14) / U(8, 10) / U(7, 10); high end low + U(6,
                        12) / U(3, 6) / U(4, 8)
building width (m)      low end U(10, 14) / U(8, 10) / U(9, 12); high end low + U(8,
                        16) / U(4, 8) / U(6, 12)
building height (m)     low end U(6, 10) / U(3.5, 5) / U(3.5, 5); high end low + U(8,   towers to bungalows
                        25) / U(2, 5) / U(1.5, 3.5)
building chance         U(0.75, 0.95) / U(0.6, 0.9) / U(0.25, 0.6)                      gaps between buildings
street trees            every U(10, 18) / U(9, 16) / U(8, 14) m with chance U(0.3,
                        0.8) / U(0.5, 0.9) / U(0.4, 0.8)
bushes (per ha)         U(0.5, 4) / U(3, 10) / U(8, 20)                                 open vegetation
fences and hedges       U(0, 0.1) / U(0.1, 0.45) / U(0.3, 0.8) of road sides
street lights (m)       every U(25, 40) / U(28, 45) / U(40, 70)
parked cars             U(0.4, 0.8) / U(0.2, 0.7) / U(0, 0.2) of the bays
moving cars             6 to 30 / 3 to 20 / 0 to 10                                     traffic density
*Sensor*
beams                   {16: .25, 32: .35, 64: .3, 128: .1}                             the common spinning lidars
mount height (m)        U(1.2, 2.2)                                                     car roofs to vans and tall
                                                                                        robots (KITTI: 1.73)
range noise (m)         U(0.005, 0.04)                                                  sensor grades
dropout                 U(0, 0.08)                                                      rays lost before the range and
                                                                                        darkness terms
intensity gain          U(0.7, 1.3)                                                     uncalibrated units differ
======================  ==============================================================  ==============================

The ``random-holdout`` family (industrial desert) differs as follows. Everything not listed is drawn as in
``random``; the sensor exactly so (the family shifts the world, not the sensor).

parameter               distribution                                                    why
======================  ==============================================================  ==============================
setting, layout kind    industrial; grid
lanes                   main {2: .5, 4: .5}; streets and dead ends 2; rings 1 (unused)  wide haul roads
lane width (m)          2 or more lanes U(4.0, 4.75); one lane U(6.0, 8.0)              for trucks: never drawn by
                                                                                        random
markings                p .25 per road class                                            few markings
parking lanes,          none
sidewalks, one-way
curb height             0 everywhere                                                    no curbs
verge                   dirt, U(1.0, 4.0) m                                             flush verges of dirt
shoulder (m)            U(0.5, 2.5) with p .6, else 0
surfaces                concrete: lanes, shoulders, lots
open ground             dirt                                                            desert
block (m)               low end U(150, 190), high end low + U(20, 50)                   sparse
jitter, bend,           jitter 0, or (p .5) U(2, 8); no bends, roundabouts or Y         straight
roundabouts, Y          junctions
prune                   U(0.1, 0.3)
cul-de-sacs             per crossing U(0.05, 0.2), at least 1                           dead-end yards
parking lots            2 to 5 (tried)                                                  truck and staff lots
hills, relief (m)       U(0.1, 0.6), U(0.02, 0.2); relief U(0.05, 0.3)                  flat pans
grade, banking          0, or (p .5) U(0.002, 0.02); banking U(0, 0.01)
building spacing (m)    low end U(50, 70), high end low + U(30, 60)                     sparse sheds
building setback (m)    low end U(15, 25), high end low + U(5, 20)                      far back
building depth, width   U(20, 30) + U(10, 20); U(25, 35) + U(10, 25)                    large footprints
(m)
building height (m)     U(6, 9) + U(2, 6); chance U(0.35, 0.65)
vegetation              trees every U(15, 30) m with chance U(0, 0.15); bushes U(0,
                        1.5) per ha; fences U(0.2, 0.6)
lights, parked, moving  every U(40, 80) m; U(0.05, 0.35) of the bays; 0 to 8
cars
======================  ==============================================================  ==============================

Held out by construction: in ``random`` every road class with two or more lanes is at most 3.75 m a lane and the
open ground is grass; in ``random-holdout`` every such class is at least 4.0 m a lane, every road is concrete with
no curb, no sidewalk and a dirt verge, and the open ground is dirt.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from sim.errors import InvalidSimConfigError
from sim.params import LayoutParams, Material, SceneParams, SensorParams, SurfaceParams, WorldParams
from sim.presets import BASE_LAYOUT, PRESETS
from sim.random_draw import STREAM_BASE as STREAM_BASE  # the first stream's k, named in the docstring
from sim.random_draw import Draw, by_setting
from sim.random_roads import CAP_REACH_M, holdout_roads, random_roads

FAMILIES = ("random", "random-holdout")
WORLDS: tuple[str, ...] = (*PRESETS, *FAMILIES)
SETTINGS = ("urban", "suburban", "rural")

# Random families' material table: (name, reflectivity range, spread range, roughness range (m), patch size (m)).
MATERIALS: tuple[tuple[str, tuple[float, float], tuple[float, float], tuple[float, float], float], ...] = (
    ("asphalt_new", (0.10, 0.20), (0.02, 0.06), (0.003, 0.006), 15.0),
    ("asphalt_worn", (0.17, 0.28), (0.02, 0.06), (0.005, 0.012), 10.0),
    ("concrete", (0.26, 0.40), (0.02, 0.06), (0.003, 0.008), 20.0),
    ("gravel", (0.24, 0.38), (0.02, 0.06), (0.012, 0.03), 5.0),
    ("grass", (0.30, 0.48), (0.02, 0.06), (0.02, 0.05), 8.0),
    ("dirt", (0.22, 0.36), (0.02, 0.06), (0.015, 0.04), 12.0),
    ("paint", (0.55, 0.85), (0.04, 0.10), (0.003, 0.006), 6.0),
    ("paving", (0.28, 0.42), (0.02, 0.06), (0.006, 0.015), 10.0),
)
BEAMS = {16: 0.25, 32: 0.35, 64: 0.3, 128: 0.1}


# --- layout ------------------------------------------------------------------------------------------------------


def _layout(d: Draw, kind: str) -> LayoutParams:
    radius = d.span((11.0, 15.0), (1.0, 4.0))
    if kind == "grid":
        return replace(
            BASE_LAYOUT,
            kind="grid",
            block_m=d.span((65.0, 110.0), (15.0, 50.0)),
            jitter_m=d.maybe(0.4, 2.0, 10.0),
            bend=d.maybe(0.4, 0.01, 0.06),
            prune=d.u(0.0, 0.2),
            roundabout_share=d.maybe(0.25, 0.1, 0.4),
            roundabout_r_m=radius,
            cul_de_sac_rate=d.maybe(0.4, 0.03, 0.15),
            y_share=d.maybe(0.5, 0.2, 0.8),
            lots=d.integer(0, 3),
        )
    if kind == "suburban":
        return replace(
            BASE_LAYOUT,
            kind="suburban",
            block_m=d.span((85.0, 120.0), (15.0, 45.0)),
            jitter_m=d.u(4.0, 20.0),
            bend=d.u(0.04, 0.25),
            prune=d.u(0.05, 0.25),
            roundabout_share=d.u(0.2, 0.7),
            roundabout_r_m=radius,
            cul_de_sac_rate=d.u(0.1, 0.4),
            cul_de_sac_min=2,
            y_share=d.u(0.0, 0.6),
            lots=d.integer(0, 2),
        )
    return replace(
        BASE_LAYOUT,
        kind="rural",
        bend=d.u(0.04, 0.2),
        stem_bend=d.u(0.03, 0.15),
        wobble_m=d.span((3.0, 10.0), (6.0, 20.0)),
        crossing_chance=d.u(0.2, 0.8),
        cul_de_sac_min=d.integer(1, 4),
        y_share=d.u(0.2, 0.8),
        lots=d.integer(0, 1),
    )


def _holdout_layout(d: Draw) -> LayoutParams:
    return replace(
        BASE_LAYOUT,
        kind="grid",
        block_m=d.span((150.0, 190.0), (20.0, 50.0)),
        jitter_m=d.maybe(0.5, 2.0, 8.0),
        prune=d.u(0.1, 0.3),
        cul_de_sac_rate=d.u(0.05, 0.2),
        cul_de_sac_min=1,
        lots=d.integer(2, 5),
    )


# --- surface -----------------------------------------------------------------------------------------------------


def _materials(d: Draw) -> tuple[Material, ...]:
    return tuple(
        Material(name, d.u(*refl), d.u(*spread), d.u(*rough), wavelength)
        for name, refl, spread, rough, wavelength in MATERIALS
    )


def _surface(d: Draw, setting: str) -> SurfaceParams:
    return SurfaceParams(
        materials=_materials(d),
        ground="grass",
        paint="paint",
        hill_m=d.u(0.2, 2.0),
        undulation_m=d.u(0.05, 0.4),
        relief_m=d.u(*by_setting(setting, (0.03, 0.1), (0.08, 0.2), (0.15, 0.4))),
        grade=d.maybe(0.6, 0.005, 0.05),
        grade_dir_rad=d.u(0.0, 2 * np.pi),
        cross_fall=d.maybe(0.7, 0.005, 0.025),
        cap_reach_m=CAP_REACH_M,
    )


def _holdout_surface(d: Draw) -> SurfaceParams:
    return SurfaceParams(
        materials=_materials(d),
        ground="dirt",
        paint="paint",
        hill_m=d.u(0.1, 0.6),
        undulation_m=d.u(0.02, 0.2),
        relief_m=d.u(0.05, 0.3),
        grade=d.maybe(0.5, 0.002, 0.02),
        grade_dir_rad=d.u(0.0, 2 * np.pi),
        cross_fall=d.u(0.0, 0.01),
        cap_reach_m=CAP_REACH_M,
    )


# --- scene -------------------------------------------------------------------------------------------------------


# Each scene parameter's ranges by column, as in the module docstring's tables: urban, suburban and rural (the
# ``random`` family's settings), then industrial (``random-holdout``). A span's four numbers are its low end's
# U(a, b) and the extra U(c, d) its high end adds. The draws are made in this order (spans, uniforms, moving cars),
# which fixes the stream.
SCENE_COLUMNS = ("urban", "suburban", "rural", "industrial")
SCENE_SPANS: dict[str, tuple[tuple[float, float, float, float], ...]] = {
    "building_spacing": ((12, 18, 6, 14), (14, 20, 6, 14), (35, 60, 20, 50), (50, 70, 30, 60)),
    "building_setback": ((0.3, 1.5, 1, 3), (3, 6, 2, 6), (6, 12, 6, 20), (15, 25, 5, 20)),
    "building_depth": ((10, 14, 6, 12), (8, 10, 3, 6), (7, 10, 4, 8), (20, 30, 10, 20)),
    "building_width": ((10, 14, 8, 16), (8, 10, 4, 8), (9, 12, 6, 12), (25, 35, 10, 25)),
    "building_height": ((6, 10, 8, 25), (3.5, 5, 2, 5), (3.5, 5, 1.5, 3.5), (6, 9, 2, 6)),
}
SCENE_UNIFORMS: dict[str, tuple[tuple[float, float], ...]] = {
    "building_chance": ((0.75, 0.95), (0.6, 0.9), (0.25, 0.6), (0.35, 0.65)),
    "tree_spacing": ((10, 18), (9, 16), (8, 14), (15, 30)),
    "tree_chance": ((0.3, 0.8), (0.5, 0.9), (0.4, 0.8), (0, 0.15)),
    "pole_spacing": ((25, 40), (28, 45), (40, 70), (40, 80)),
    "parked_chance": ((0.4, 0.8), (0.2, 0.7), (0, 0.2), (0.05, 0.35)),
    "fence_chance": ((0, 0.1), (0.1, 0.45), (0.3, 0.8), (0.2, 0.6)),
    "bush_per_ha": ((0.5, 4), (3, 10), (8, 20), (0, 1.5)),
}
SCENE_MOVING_CARS = ((6, 30), (3, 20), (0, 10), (0, 8))


def _scene(d: Draw, column: str) -> SceneParams:
    """The scene of one column of the tables above (a ``random`` setting, or ``industrial``)."""
    i = SCENE_COLUMNS.index(column)
    spans = {name: d.span(ranges[i][:2], ranges[i][2:]) for name, ranges in SCENE_SPANS.items()}
    uniforms = {name: d.u(*ranges[i]) for name, ranges in SCENE_UNIFORMS.items()}
    # The tables' keys are SceneParams' field names; mypy cannot match a dict's values to fields of two types.
    return SceneParams(**spans, **uniforms, moving_cars=d.integer(*SCENE_MOVING_CARS[i]))  # type: ignore[arg-type]


# --- sensor ------------------------------------------------------------------------------------------------------


def _sensor(d: Draw) -> SensorParams:
    return SensorParams(
        beams=d.pick(BEAMS),
        mount_height_m=d.u(1.2, 2.2),
        range_noise_m=d.u(0.005, 0.04),
        dropout=d.u(0.0, 0.08),
        intensity_gain=d.u(0.7, 1.3),
    )


# --- families ----------------------------------------------------------------------------------------------------


def _random(seed: int) -> WorldParams:
    d = Draw(seed, 0)
    setting = d.pick({"urban": 0.35, "suburban": 0.4, "rural": 0.25})
    kind = d.pick(
        by_setting(
            setting,
            {"grid": 0.85, "suburban": 0.15},
            {"suburban": 0.75, "grid": 0.25},
            {"rural": 0.85, "suburban": 0.15},
        )
    )
    return WorldParams(
        family="random",
        setting=setting,
        roads=random_roads(Draw(seed, 1), setting, kind),
        layout=_layout(Draw(seed, 2), kind),
        surface=_surface(Draw(seed, 3), setting),
        scene=_scene(Draw(seed, 4), setting),
        sensor=_sensor(Draw(seed, 5)),
    )


def _holdout(seed: int) -> WorldParams:
    return WorldParams(
        family="random-holdout",
        setting="industrial",
        roads=holdout_roads(Draw(seed, 1)),
        layout=_holdout_layout(Draw(seed, 2)),
        surface=_holdout_surface(Draw(seed, 3)),
        scene=_scene(Draw(seed, 4), "industrial"),
        sensor=_sensor(Draw(seed, 5)),
    )


def draw_world_params(family: str, seed: int) -> WorldParams:
    """The parameters of world ``seed`` of ``family`` (a random family, or a named style's fixed preset)."""
    if family in PRESETS:
        return PRESETS[family]
    if family == "random":
        return _random(int(seed))
    if family == "random-holdout":
        return _holdout(int(seed))
    raise InvalidSimConfigError(f"unknown world family {family!r}; choose one of {', '.join(WORLDS)}")
