"""The road profiles of the random world families (``sim.randomise``'s tables, *Roads*): one profile per road
class, drawn from the setting (``random``) or the held-out industrial one (``random-holdout``)."""

from __future__ import annotations

from dataclasses import replace

from sim.network import RoadProfile
from sim.params import RoadParams
from sim.random_draw import Draw, by_setting

MULTI_LANE_W_M = (2.75, 3.75)
HOLDOUT_MULTI_LANE_W_M = (4.0, 4.75)
CAP_REACH_M = 1.5  # see SurfaceParams.cap_reach_m


def _lanes(d: Draw, role: str, setting: str) -> int:
    tables: dict[str, tuple[dict[int, float], dict[int, float], dict[int, float]]] = {
        "main": ({2: 0.45, 3: 0.15, 4: 0.4}, {2: 0.85, 4: 0.15}, {2: 0.9, 4: 0.1}),
        "street": ({1: 0.1, 2: 0.6, 3: 0.1, 4: 0.2}, {1: 0.15, 2: 0.85}, {1: 0.2, 2: 0.8}),
        "dead_end": ({1: 0.7, 2: 0.3},) * 3,
        "ring": ({1: 0.7, 2: 0.3},) * 3,
    }
    return d.pick(by_setting(setting, *tables[role]))


def _lane_w(d: Draw, lanes: int, ring: bool) -> float:
    if lanes >= 2:
        return d.u(*MULTI_LANE_W_M)
    return d.u(5.5, 8.0) if ring else d.u(4.5, 6.5)


def _road(d: Draw, role: str, setting: str) -> RoadProfile:
    """One road class of the ``random`` family (see the module docstring's table)."""
    ring = role == "ring"
    lanes = _lanes(d, role, setting)
    lane_w = _lane_w(d, lanes, ring)
    p_mark = {"main": (0.97, 0.95, 0.9), "street": (0.85, 0.75, 0.6), "dead_end": (0.2,) * 3, "ring": (0.8,) * 3}
    markings = d.chance(by_setting(setting, *p_mark[role]))
    parking = d.chance(by_setting(setting, 0.45, 0.3, 0.05)) and role in ("main", "street")
    has_walk = d.chance(by_setting(setting, 0.97, 0.85, 0.1))
    walk_w = d.u(1.5, 4.5) if setting == "urban" else d.u(1.2, 2.8)
    sidewalk_w = walk_w if has_walk else 0.0
    if has_walk:
        curb = 0.0 if d.chance(0.1) else d.u(0.08, 0.2)
    else:
        kind = d.pick({"none": 0.4, "lip": 0.4, "curb": 0.2})
        curb = {"none": 0.0, "lip": d.u(0.01, 0.05), "curb": d.u(0.08, 0.18)}[kind]
    verge = d.pick(
        by_setting(
            setting,
            {"none": 0.55, "grass": 0.3, "gravel": 0.1, "dirt": 0.05},
            {"none": 0.25, "grass": 0.55, "gravel": 0.12, "dirt": 0.08},
            {"none": 0.1, "grass": 0.45, "gravel": 0.25, "dirt": 0.2},
        )
    )
    verge_w = d.u(0.5, 4.0) if setting == "rural" else d.u(0.5, 3.0)
    shoulder = d.maybe(by_setting(setting, 0.05, 0.15, 0.5), 0.3, 1.5)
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


def random_roads(d: Draw, setting: str, kind: str) -> RoadParams:
    """The road classes of a ``random`` world of ``setting`` with a layout of ``kind`` (one-way streets: grids)."""
    main = _road(d, "main", setting)
    count = d.integer(1, 3)
    streets = tuple((d.u(0.2, 1.0), _road(d, "street", setting)) for _ in range(count))
    dead_end = _road(d, "dead_end", setting)
    ring = replace(_road(d, "ring", "urban" if setting == "urban" else "suburban"), parking=False, shoulder_w=0.0)
    oneway = d.maybe(0.5, 0.1, 0.5)
    return RoadParams(main, streets, dead_end, ring, None, oneway if kind == "grid" else 0.0)


def _holdout_road(d: Draw, role: str) -> RoadProfile:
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


def holdout_roads(d: Draw) -> RoadParams:
    """The road classes of a ``random-holdout`` (industrial) world."""
    main = _holdout_road(d, "main")
    streets = ((1.0, _holdout_road(d, "street")),)
    return RoadParams(main, streets, _holdout_road(d, "dead_end"), _holdout_road(d, "ring"), None, 0.0)
