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

from collections.abc import Mapping
from dataclasses import replace
from typing import TypeVar

import numpy as np

from sim.errors import InvalidSimConfigError
from sim.network import RoadProfile
from sim.params import LayoutParams, Material, RoadParams, SceneParams, SensorParams, SurfaceParams, WorldParams
from sim.presets import BASE_LAYOUT, PRESETS

FAMILIES = ("random", "random-holdout")
WORLDS: tuple[str, ...] = (*PRESETS, *FAMILIES)
SETTINGS = ("urban", "suburban", "rural")
STREAM_BASE = 20  # k of the first parameter stream (see the module docstring)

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
MULTI_LANE_W_M = (2.75, 3.75)
HOLDOUT_MULTI_LANE_W_M = (4.0, 4.75)
BEAMS = {16: 0.25, 32: 0.35, 64: 0.3, 128: 0.1}
CAP_REACH_M = 1.5  # see SurfaceParams.cap_reach_m

K = TypeVar("K")
T = TypeVar("T")


class _Draw:
    """A random generator with the few draw shapes the tables above use, values rounded to 4 decimals."""

    def __init__(self, seed: int, stream: int) -> None:
        self.rng = np.random.default_rng([seed, STREAM_BASE + stream])

    def u(self, lo: float, hi: float) -> float:
        return round(float(self.rng.uniform(lo, hi)), 4)

    def span(self, low: tuple[float, float], extra: tuple[float, float]) -> tuple[float, float]:
        """A (low, high) range: low from ``low``, high that plus a draw from ``extra``."""
        a = self.u(*low)
        return a, round(a + self.u(*extra), 4)

    def chance(self, p: float) -> bool:
        return bool(self.rng.random() < p)

    def maybe(self, p: float, lo: float, hi: float) -> float:
        """U(lo, hi) with probability ``p``, else 0 (both draws always made, so streams stay aligned)."""
        hit = self.chance(p)
        value = self.u(lo, hi)
        return value if hit else 0.0

    def pick(self, table: Mapping[K, float]) -> K:
        keys = list(table)
        weights = np.array([table[k] for k in keys], dtype=np.float64)
        return keys[int(self.rng.choice(len(keys), p=weights / weights.sum()))]

    def integer(self, lo: int, hi: int) -> int:
        """Uniform on lo..hi inclusive."""
        return int(self.rng.integers(lo, hi + 1))


def _by_setting(setting: str, urban: T, suburban: T, rural: T) -> T:
    return {"urban": urban, "suburban": suburban, "rural": rural}[setting]


# --- roads -------------------------------------------------------------------------------------------------------


def _lanes(d: _Draw, role: str, setting: str) -> int:
    tables: dict[str, tuple[dict[int, float], dict[int, float], dict[int, float]]] = {
        "main": ({2: 0.45, 3: 0.15, 4: 0.4}, {2: 0.85, 4: 0.15}, {2: 0.9, 4: 0.1}),
        "street": ({1: 0.1, 2: 0.6, 3: 0.1, 4: 0.2}, {1: 0.15, 2: 0.85}, {1: 0.2, 2: 0.8}),
        "dead_end": ({1: 0.7, 2: 0.3},) * 3,
        "ring": ({1: 0.7, 2: 0.3},) * 3,
    }
    return d.pick(_by_setting(setting, *tables[role]))


def _lane_w(d: _Draw, lanes: int, ring: bool) -> float:
    if lanes >= 2:
        return d.u(*MULTI_LANE_W_M)
    return d.u(5.5, 8.0) if ring else d.u(4.5, 6.5)


def _road(d: _Draw, role: str, setting: str) -> RoadProfile:
    """One road class of the ``random`` family (see the module docstring's table)."""
    ring = role == "ring"
    lanes = _lanes(d, role, setting)
    lane_w = _lane_w(d, lanes, ring)
    p_mark = {"main": (0.97, 0.95, 0.9), "street": (0.85, 0.75, 0.6), "dead_end": (0.2,) * 3, "ring": (0.8,) * 3}
    markings = d.chance(_by_setting(setting, *p_mark[role]))
    parking = d.chance(_by_setting(setting, 0.45, 0.3, 0.05)) and role in ("main", "street")
    has_walk = d.chance(_by_setting(setting, 0.97, 0.85, 0.1))
    walk_w = d.u(1.5, 4.5) if setting == "urban" else d.u(1.2, 2.8)
    sidewalk_w = walk_w if has_walk else 0.0
    if has_walk:
        curb = 0.0 if d.chance(0.1) else d.u(0.08, 0.2)
    else:
        kind = d.pick({"none": 0.4, "lip": 0.4, "curb": 0.2})
        curb = {"none": 0.0, "lip": d.u(0.01, 0.05), "curb": d.u(0.08, 0.18)}[kind]
    verge = d.pick(
        _by_setting(
            setting,
            {"none": 0.55, "grass": 0.3, "gravel": 0.1, "dirt": 0.05},
            {"none": 0.25, "grass": 0.55, "gravel": 0.12, "dirt": 0.08},
            {"none": 0.1, "grass": 0.45, "gravel": 0.25, "dirt": 0.2},
        )
    )
    verge_w = d.u(0.5, 4.0) if setting == "rural" else d.u(0.5, 3.0)
    shoulder = d.maybe(_by_setting(setting, 0.05, 0.15, 0.5), 0.3, 1.5)
    if role == "dead_end" and setting == "rural":
        surface = d.pick({"gravel": 0.5, "asphalt_worn": 0.4, "concrete": 0.1})
    else:
        surface = d.pick({"asphalt_new": 0.35, "asphalt_worn": 0.5, "concrete": 0.15})
    return RoadProfile(
        lanes=lanes,
        lane_w=lane_w,
        parking=parking,
        sidewalk_w=sidewalk_w,
        oneway=ring,
        markings=markings,
        shoulder_w=0.0 if parking else shoulder,
        verge=verge,
        verge_w=verge_w if verge != "none" else 0.0,
        curb_m=curb,
        surface=surface,
        parking_surface=d.pick({"asphalt_new": 0.25, "asphalt_worn": 0.55, "concrete": 0.2}),
        sidewalk_surface=d.pick({"paving": 0.7, "concrete": 0.3}),
    )


def _roads(d: _Draw, setting: str, kind: str) -> RoadParams:
    main = _road(d, "main", setting)
    count = d.integer(1, 3)
    streets = tuple((d.u(0.2, 1.0), _road(d, "street", setting)) for _ in range(count))
    dead_end = _road(d, "dead_end", setting)
    ring = replace(_road(d, "ring", "urban" if setting == "urban" else "suburban"), parking=False, shoulder_w=0.0)
    oneway = d.maybe(0.5, 0.1, 0.5)
    return RoadParams(main, streets, dead_end, ring, None, oneway if kind == "grid" else 0.0)


def _holdout_road(d: _Draw, role: str) -> RoadProfile:
    lanes = {"main": d.pick({2: 0.5, 4: 0.5}), "street": 2, "dead_end": 2, "ring": 1}[role]
    lane_w = d.u(*HOLDOUT_MULTI_LANE_W_M) if lanes >= 2 else d.u(6.0, 8.0)
    markings = d.chance(0.25)
    verge_w = d.u(1.0, 4.0)
    shoulder = d.maybe(0.6, 0.5, 2.5)
    return RoadProfile(
        lanes=lanes,
        lane_w=lane_w,
        oneway=role == "ring",
        markings=markings,
        shoulder_w=shoulder,
        verge="dirt",
        verge_w=verge_w,
        curb_m=0.0,
        surface="concrete",
        parking_surface="concrete",
        sidewalk_surface="concrete",
    )


def _holdout_roads(d: _Draw) -> RoadParams:
    main = _holdout_road(d, "main")
    streets = ((1.0, _holdout_road(d, "street")),)
    return RoadParams(main, streets, _holdout_road(d, "dead_end"), _holdout_road(d, "ring"), None, 0.0)


# --- layout ------------------------------------------------------------------------------------------------------


def _layout(d: _Draw, kind: str) -> LayoutParams:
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


def _holdout_layout(d: _Draw) -> LayoutParams:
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


def _materials(d: _Draw) -> tuple[Material, ...]:
    return tuple(
        Material(name, d.u(*refl), d.u(*spread), d.u(*rough), wavelength)
        for name, refl, spread, rough, wavelength in MATERIALS
    )


def _surface(d: _Draw, setting: str) -> SurfaceParams:
    return SurfaceParams(
        materials=_materials(d),
        ground="grass",
        paint="paint",
        hill_m=d.u(0.2, 2.0),
        undulation_m=d.u(0.05, 0.4),
        relief_m=d.u(*_by_setting(setting, (0.03, 0.1), (0.08, 0.2), (0.15, 0.4))),
        grade=d.maybe(0.6, 0.005, 0.05),
        grade_dir_rad=d.u(0.0, 2 * np.pi),
        cross_fall=d.maybe(0.7, 0.005, 0.025),
        cap_reach_m=CAP_REACH_M,
    )


def _holdout_surface(d: _Draw) -> SurfaceParams:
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


def _scene(d: _Draw, setting: str) -> SceneParams:
    if setting == "urban":
        return SceneParams(
            building_spacing=d.span((12.0, 18.0), (6.0, 14.0)),
            building_setback=d.span((0.3, 1.5), (1.0, 3.0)),
            building_depth=d.span((10.0, 14.0), (6.0, 12.0)),
            building_width=d.span((10.0, 14.0), (8.0, 16.0)),
            building_height=d.span((6.0, 10.0), (8.0, 25.0)),
            building_chance=d.u(0.75, 0.95),
            tree_spacing=d.u(10.0, 18.0),
            tree_chance=d.u(0.3, 0.8),
            pole_spacing=d.u(25.0, 40.0),
            parked_chance=d.u(0.4, 0.8),
            fence_chance=d.u(0.0, 0.1),
            bush_per_ha=d.u(0.5, 4.0),
            moving_cars=d.integer(6, 30),
        )
    if setting == "suburban":
        return SceneParams(
            building_spacing=d.span((14.0, 20.0), (6.0, 14.0)),
            building_setback=d.span((3.0, 6.0), (2.0, 6.0)),
            building_depth=d.span((8.0, 10.0), (3.0, 6.0)),
            building_width=d.span((8.0, 10.0), (4.0, 8.0)),
            building_height=d.span((3.5, 5.0), (2.0, 5.0)),
            building_chance=d.u(0.6, 0.9),
            tree_spacing=d.u(9.0, 16.0),
            tree_chance=d.u(0.5, 0.9),
            pole_spacing=d.u(28.0, 45.0),
            parked_chance=d.u(0.2, 0.7),
            fence_chance=d.u(0.1, 0.45),
            bush_per_ha=d.u(3.0, 10.0),
            moving_cars=d.integer(3, 20),
        )
    return SceneParams(
        building_spacing=d.span((35.0, 60.0), (20.0, 50.0)),
        building_setback=d.span((6.0, 12.0), (6.0, 20.0)),
        building_depth=d.span((7.0, 10.0), (4.0, 8.0)),
        building_width=d.span((9.0, 12.0), (6.0, 12.0)),
        building_height=d.span((3.5, 5.0), (1.5, 3.5)),
        building_chance=d.u(0.25, 0.6),
        tree_spacing=d.u(8.0, 14.0),
        tree_chance=d.u(0.4, 0.8),
        pole_spacing=d.u(40.0, 70.0),
        parked_chance=d.u(0.0, 0.2),
        fence_chance=d.u(0.3, 0.8),
        bush_per_ha=d.u(8.0, 20.0),
        moving_cars=d.integer(0, 10),
    )


def _holdout_scene(d: _Draw) -> SceneParams:
    return SceneParams(
        building_spacing=d.span((50.0, 70.0), (30.0, 60.0)),
        building_setback=d.span((15.0, 25.0), (5.0, 20.0)),
        building_depth=d.span((20.0, 30.0), (10.0, 20.0)),
        building_width=d.span((25.0, 35.0), (10.0, 25.0)),
        building_height=d.span((6.0, 9.0), (2.0, 6.0)),
        building_chance=d.u(0.35, 0.65),
        tree_spacing=d.u(15.0, 30.0),
        tree_chance=d.u(0.0, 0.15),
        pole_spacing=d.u(40.0, 80.0),
        parked_chance=d.u(0.05, 0.35),
        fence_chance=d.u(0.2, 0.6),
        bush_per_ha=d.u(0.0, 1.5),
        moving_cars=d.integer(0, 8),
    )


# --- sensor ------------------------------------------------------------------------------------------------------


def _sensor(d: _Draw) -> SensorParams:
    return SensorParams(
        beams=d.pick(BEAMS),
        mount_height_m=d.u(1.2, 2.2),
        range_noise_m=d.u(0.005, 0.04),
        dropout=d.u(0.0, 0.08),
        intensity_gain=d.u(0.7, 1.3),
    )


# --- families ----------------------------------------------------------------------------------------------------


def _random(seed: int) -> WorldParams:
    d = _Draw(seed, 0)
    setting = d.pick({"urban": 0.35, "suburban": 0.4, "rural": 0.25})
    kind = d.pick(
        _by_setting(
            setting,
            {"grid": 0.85, "suburban": 0.15},
            {"suburban": 0.75, "grid": 0.25},
            {"rural": 0.85, "suburban": 0.15},
        )
    )
    return WorldParams(
        family="random",
        setting=setting,
        roads=_roads(_Draw(seed, 1), setting, kind),
        layout=_layout(_Draw(seed, 2), kind),
        surface=_surface(_Draw(seed, 3), setting),
        scene=_scene(_Draw(seed, 4), setting),
        sensor=_sensor(_Draw(seed, 5)),
    )


def _holdout(seed: int) -> WorldParams:
    return WorldParams(
        family="random-holdout",
        setting="industrial",
        roads=_holdout_roads(_Draw(seed, 1)),
        layout=_holdout_layout(_Draw(seed, 2)),
        surface=_holdout_surface(_Draw(seed, 3)),
        scene=_holdout_scene(_Draw(seed, 4)),
        sensor=_sensor(_Draw(seed, 5)),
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
