"""Road-network layouts, one generator per layout kind: a (possibly jittered, bent, one-way) grid, curvy suburbs
with cul-de-sacs and roundabouts, and sparse rural roads round a wavy loop. Each reads its shape from
``LayoutParams`` and its cross-sections from ``RoadParams`` and is deterministic given its random generator; all
keep roads 50 m inside the world edge and leave no dead end without a turning bulb, and one-way streets never
trap a car, so a car can drive them for ever.

A generator draws from its generator only for features its parameters switch on (a second street class, jitter,
bends, one-way lines, roundabouts, cul-de-sacs, Y junctions, parking lots), so the named styles' presets draw
exactly what they always drew and keep their worlds seed for seed.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from sim import polyline
from sim.network import RoadNetwork, RoadProfile
from sim.params import LayoutParams, RoadParams
from sim.road_builder import MARGIN_M, STEP_M, RoadBuilder, bent_road
from sim.road_features import add_cul_de_sacs, add_parking_lots, add_roundabouts, prune


def _line_positions(rng: np.random.Generator, size_m: float, spacing: tuple[float, float]) -> NDArray[np.float64]:
    """Grid-line coordinates from MARGIN to size - MARGIN with random spacing in ``spacing``."""
    span = size_m - 2 * MARGIN_M
    count = max(int(round(span / np.mean(spacing))), 2)
    gaps = rng.uniform(*spacing, size=count)
    gaps *= span / gaps.sum()
    return np.concatenate([[MARGIN_M], MARGIN_M + np.cumsum(gaps)])


def _pick(rng: np.random.Generator, classes: tuple[tuple[float, RoadProfile], ...]) -> RoadProfile:
    """One road class by weight (no draw when there is only one)."""
    if len(classes) == 1:
        return classes[0][1]
    weights = np.array([w for w, _ in classes])
    return classes[int(rng.choice(len(classes), p=weights / weights.sum()))][1]


def _lattice(
    b: RoadBuilder, rng: np.random.Generator, xs: NDArray[np.float64], ys: NDArray[np.float64], jitter_m: float
) -> NDArray[np.int64]:
    """Crossing nodes on the lines ``xs`` x ``ys``, each shifted by up to ``jitter_m`` (the border stays on the
    border so nothing leaves the world)."""
    nx, ny = len(xs), len(ys)
    ids = np.zeros((nx, ny), dtype=np.int64)
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            if jitter_m <= 0:
                ids[i, j] = b.node((x, y))
                continue
            jitter = rng.uniform(-jitter_m, jitter_m, size=2)
            if i in (0, nx - 1):
                jitter[0] = 0.0
            if j in (0, ny - 1):
                jitter[1] = 0.0
            ids[i, j] = b.node((x + jitter[0], y + jitter[1]))
    return ids


def _new_lattice(
    rng: np.random.Generator, size_m: float, layout: LayoutParams
) -> tuple[RoadBuilder, NDArray[np.int64]]:
    """A network holding only the crossings of a lattice of blocks ``block_m`` on a side, and their node ids."""
    b = RoadBuilder()
    xs = _line_positions(rng, size_m, layout.block_m)
    ys = _line_positions(rng, size_m, layout.block_m)
    return b, _lattice(b, rng, xs, ys, layout.jitter_m)


def _cul_de_sac_count(layout: LayoutParams, crossings: int) -> int:
    return max(layout.cul_de_sac_min, int(crossings * layout.cul_de_sac_rate))


@dataclass(frozen=True)
class _StreetLine:
    """One street line of a lattice: a row (along x) or a column (along y), and its place among them."""

    axis: Literal["row", "column"]
    index: int
    on_border: bool
    segments: list[tuple[int, int]]  # node pairs, crossing to crossing, in lattice order


def _street_lines(ids: NDArray[np.int64]) -> Iterator[_StreetLine]:
    """The lattice's street lines, rows first, then columns (the order the layouts draw them in)."""
    nx, ny = ids.shape
    for j in range(ny):
        yield _StreetLine("row", j, j in (0, ny - 1), [(int(ids[i, j]), int(ids[i + 1, j])) for i in range(nx - 1)])
    for i in range(nx):
        yield _StreetLine("column", i, i in (0, nx - 1), [(int(ids[i, j]), int(ids[i, j + 1])) for j in range(ny - 1)])


def _add_dead_ends_and_lots(
    b: RoadBuilder, rng: np.random.Generator, cul_de_sacs: int, size_m: float, roads: RoadParams, layout: LayoutParams
) -> None:
    if cul_de_sacs > 0:
        add_cul_de_sacs(b, rng, cul_de_sacs, size_m, roads.dead_end, roads.bulb, layout.y_share)
    if layout.lots > 0:
        add_parking_lots(b, rng, layout.lots, size_m)


def _finish_lattice(
    b: RoadBuilder,
    rng: np.random.Generator,
    ids: NDArray[np.int64],
    border: set[int],
    size_m: float,
    roads: RoadParams,
    layout: LayoutParams,
    prune_directed: bool,
) -> None:
    """What a lattice layout adds once its streets stand: roundabouts on inner crossings, missing streets (T
    junctions; never on the border), cul-de-sacs and parking lots. ``prune_directed``: pruning keeps the network
    strongly connected when it has one-way edges (the grid's one-way streets and rings)."""
    nx, ny = ids.shape
    if layout.roundabout_share > 0:
        interior = [int(ids[i, j]) for i in range(1, nx - 1) for j in range(1, ny - 1)]
        add_roundabouts(b, rng, interior, layout, roads.ring)
    directed = prune_directed and any(e.profile.oneway for e in b.edges)
    prune(b, rng, layout.prune, keep=border, directed=directed)
    _add_dead_ends_and_lots(b, rng, _cul_de_sac_count(layout, nx * ny), size_m, roads, layout)


def grid_layout(rng: np.random.Generator, size_m: float, roads: RoadParams, layout: LayoutParams) -> RoadNetwork:
    """A grid of blocks ``block_m`` on a side, with a few streets missing (T junctions); optionally jittered,
    bent, with one-way streets, roundabouts, cul-de-sacs and parking lots."""
    b, ids = _new_lattice(rng, size_m, layout)
    border: set[int] = set()

    def line_profile(on_border: bool) -> tuple[RoadProfile, bool]:
        """The class of one street line, and whether it runs against the lattice (one-way lines only)."""
        if on_border:
            return roads.main, False
        profile = _pick(rng, roads.streets)
        if roads.oneway_share > 0 and rng.random() < roads.oneway_share:
            return replace(profile, oneway=True), bool(rng.random() < 0.5)
        return profile, False

    def street(a: int, c: int, prof: RoadProfile, reverse: bool, on_border: bool) -> int:
        p0, p1 = b.nodes[a], b.nodes[c]
        if layout.bend > 0 and not on_border:
            pts = bent_road(p0, p1, rng.uniform(-layout.bend, layout.bend))
        else:
            pts = polyline.resample(np.stack([p0, p1]), STEP_M)
        return b.edge(c, a, pts[::-1], prof) if reverse else b.edge(a, c, pts, prof)

    for line in _street_lines(ids):
        prof, reverse = line_profile(line.on_border)
        for a, c in line.segments:
            k = street(a, c, prof, reverse, line.on_border)
            if line.on_border:
                border.add(k)
    _finish_lattice(b, rng, ids, border, size_m, roads, layout, prune_directed=True)
    return b.network("grid")


def suburban_layout(rng: np.random.Generator, size_m: float, roads: RoadParams, layout: LayoutParams) -> RoadNetwork:
    """A jittered grid of curved streets with cul-de-sacs and roundabouts."""
    b, ids = _new_lattice(rng, size_m, layout)
    nx, ny = ids.shape
    border: set[int] = set()
    # One main-road collector among the columns and one among the rows.
    collectors = {"column": {int(rng.integers(1, nx - 1))} if nx > 2 else set()}
    collectors["row"] = {int(rng.integers(1, ny - 1))} if ny > 2 else set()
    # A class per street line, so a street keeps its cross-section from one crossing to the next.
    classes = {"row": [_pick(rng, roads.streets) for _ in range(ny)] if len(roads.streets) > 1 else None}
    classes["column"] = [_pick(rng, roads.streets) for _ in range(nx)] if len(roads.streets) > 1 else None

    def line_profile(line: _StreetLine) -> RoadProfile:
        if line.index in collectors[line.axis]:
            return roads.main
        chosen = classes[line.axis]
        return chosen[line.index] if chosen is not None else roads.streets[0][1]

    for line in _street_lines(ids):
        for a, c in line.segments:
            bend = 0.0 if line.on_border else rng.uniform(-layout.bend, layout.bend)
            k = b.edge(a, c, bent_road(b.nodes[a], b.nodes[c], bend), line_profile(line))
            if line.on_border:
                border.add(k)
    # Ring entries have degree 3, so pruning (which needs two four-way ends) never touches a roundabout; it checks
    # connectivity ignoring direction, as it always has.
    _finish_lattice(b, rng, ids, border, size_m, roads, layout, prune_directed=False)
    return b.network("suburban")


def rural_layout(rng: np.random.Generator, size_m: float, roads: RoadParams, layout: LayoutParams) -> RoadNetwork:
    """A wavy loop road with one or two crossing roads (T or X junctions) and a farm track or two."""
    b = RoadBuilder()
    centre = np.array([size_m / 2, size_m / 2])
    r0 = size_m / 2 - MARGIN_M - 35.0
    harmonics = [(k, rng.uniform(*layout.wobble_m) / k**0.5, rng.uniform(0, 2 * np.pi)) for k in (2, 3, 4)]

    def radius(theta: NDArray[np.float64]) -> NDArray[np.float64]:
        r = np.full_like(theta, r0)
        for k, amp, phase in harmonics:
            r += amp * np.cos(k * theta + phase)
        return np.minimum(r, size_m / 2 - MARGIN_M)

    def on_loop(theta: float) -> NDArray[np.float64]:
        r = float(radius(np.array([theta]))[0])
        return centre + r * np.array([np.cos(theta), np.sin(theta)])

    t1 = rng.uniform(0, 2 * np.pi)
    t2 = t1 + np.pi + rng.uniform(-0.3, 0.3)
    t3 = t1 + np.pi / 2 + rng.uniform(-0.3, 0.3)
    crossing = bool(rng.random() < layout.crossing_chance)
    attach = [t1, t2, t3] + ([t3 + np.pi + rng.uniform(-0.2, 0.2)] if crossing else [])
    attach_sorted = sorted(a % (2 * np.pi) for a in attach)
    nodes = {a: b.node(on_loop(a)) for a in attach_sorted}
    for i, a in enumerate(attach_sorted):
        nxt = attach_sorted[(i + 1) % len(attach_sorted)]
        if nxt <= a:
            nxt += 2 * np.pi
        theta = np.linspace(a, nxt, max(int((nxt - a) * r0 / STEP_M), 4))
        pts = centre + radius(theta)[:, None] * np.stack([np.cos(theta), np.sin(theta)], axis=1)
        b.edge(nodes[a], nodes[attach_sorted[(i + 1) % len(attach_sorted)]], pts, roads.main)
    minor = _pick(rng, roads.streets)
    n1, n2 = nodes[t1 % (2 * np.pi)], nodes[t2 % (2 * np.pi)]
    chord = bent_road(b.nodes[n1], b.nodes[n2], rng.uniform(-layout.bend, layout.bend))
    k = b.edge(n1, n2, chord, minor)
    mid = b.split(k, b.edges[k].length * rng.uniform(0.4, 0.6))
    n3 = nodes[t3 % (2 * np.pi)]
    stem = _pick(rng, roads.streets)
    b.edge(n3, mid, bent_road(b.nodes[n3], b.nodes[mid], rng.uniform(-layout.stem_bend, layout.stem_bend)), stem)
    if crossing:
        n4 = nodes[attach[3] % (2 * np.pi)]
        b.edge(mid, n4, bent_road(b.nodes[mid], b.nodes[n4], rng.uniform(-layout.stem_bend, layout.stem_bend)), stem)
    _add_dead_ends_and_lots(b, rng, layout.cul_de_sac_min, size_m, roads, layout)
    return b.network("rural")


Layout = Callable[[np.random.Generator, float, RoadParams, LayoutParams], RoadNetwork]
LAYOUTS: dict[str, Layout] = {
    "grid": grid_layout,
    "suburban": suburban_layout,
    "rural": rural_layout,
}
