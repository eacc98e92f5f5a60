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

from collections.abc import Callable
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from sim import polyline
from sim.network import BAY_DEPTH_M, Island, ParkingLot, RoadEdge, RoadNetwork, RoadProfile
from sim.params import LayoutParams, RoadParams

MARGIN_M = 50.0
STEP_M = 2.0
SPUR_BEND = 0.12  # sideways pull of a cul-de-sac spur's midpoint, as a share of its length


class _Builder:
    """A mutable network under construction."""

    def __init__(self) -> None:
        self.nodes: list[NDArray[np.float64]] = []
        self.edges: list[RoadEdge] = []
        self.bulbs: dict[int, float] = {}
        self.bulb_profiles: dict[int, RoadProfile] = {}
        self.islands: list[Island] = []
        self.lots: list[ParkingLot] = []

    def node(self, xy: NDArray[np.float64] | tuple[float, float]) -> int:
        self.nodes.append(np.asarray(xy, dtype=np.float64))
        return len(self.nodes) - 1

    def edge(self, a: int, b: int, points: NDArray[np.float64], profile: RoadProfile) -> int:
        pts = np.asarray(points, dtype=np.float64).copy()
        pts[0], pts[-1] = self.nodes[a], self.nodes[b]
        self.edges.append(RoadEdge(a, b, pts, profile))
        return len(self.edges) - 1

    def degree(self) -> NDArray[np.int64]:
        deg = np.zeros(len(self.nodes), dtype=np.int64)
        for e in self.edges:
            deg[e.a] += 1
            deg[e.b] += 1
        return deg

    def connected(self, skip: int | None = None, directed: bool = False) -> bool:
        """Whether every node with an edge is reachable from every other: ignoring direction, or (``directed``)
        driving one-way edges only from ``a`` to ``b``, both ways round (strongly connected)."""
        out: dict[int, list[int]] = {}
        back: dict[int, list[int]] = {}
        for k, e in enumerate(self.edges):
            if k == skip:
                continue
            out.setdefault(e.a, []).append(e.b)
            back.setdefault(e.b, []).append(e.a)
            if not (directed and e.profile.oneway):
                out.setdefault(e.b, []).append(e.a)
                back.setdefault(e.a, []).append(e.b)
            out.setdefault(e.b, [])
            back.setdefault(e.a, [])
        if not out:
            return False
        start = next(iter(out))
        return _reach(out, start) == len(out) and (not directed or _reach(back, start) == len(out))

    def split(self, k: int, at_m: float) -> int:
        """Split edge ``k`` at arc length ``at_m``; returns the new node (the edge keeps its first half)."""
        edge = self.edges[k]
        s = polyline.arc_length(edge.points)
        mid = polyline.sample_at(edge.points, np.array([at_m]))[0]
        n = self.node(mid)
        first = np.vstack([edge.points[s < at_m], mid])
        second = np.vstack([mid, edge.points[s > at_m]])
        self.edges[k] = RoadEdge(edge.a, n, first, edge.profile)
        self.edges.append(RoadEdge(n, edge.b, second, edge.profile))
        return n

    def network(self, style: str) -> RoadNetwork:
        used = sorted({e.a for e in self.edges} | {e.b for e in self.edges})
        remap = {old: new for new, old in enumerate(used)}
        edges = [RoadEdge(remap[e.a], remap[e.b], e.points, e.profile) for e in self.edges]
        bulbs = {remap[n]: r for n, r in self.bulbs.items() if n in remap}
        bulb_profiles = {remap[n]: p for n, p in self.bulb_profiles.items() if n in remap}
        nodes = np.array([self.nodes[i] for i in used])
        return RoadNetwork(nodes, edges, bulbs, self.islands, style, bulb_profiles, self.lots)


def _reach(adj: dict[int, list[int]], start: int) -> int:
    """How many nodes of ``adj`` can be reached from ``start``."""
    seen, todo = {start}, [start]
    while todo:
        n = todo.pop()
        for m in adj[n]:
            if m not in seen:
                seen.add(m)
                todo.append(m)
    return len(seen)


def _bent(p0: NDArray[np.float64], p1: NDArray[np.float64], bend: float) -> NDArray[np.float64]:
    """A curved road from p0 to p1; ``bend`` is the sideways pull of the midpoint as a fraction of the length."""
    d = p1 - p0
    normal = np.array([-d[1], d[0]])
    control = (p0 + p1) / 2 + bend * normal
    return polyline.quadratic_bezier(p0, control, p1, STEP_M)


def _line_positions(rng: np.random.Generator, size_m: float, spacing: tuple[float, float]) -> NDArray[np.float64]:
    """Grid-line coordinates from MARGIN to size - MARGIN with random spacing in ``spacing``."""
    span = size_m - 2 * MARGIN_M
    count = max(int(round(span / np.mean(spacing))), 2)
    gaps = rng.uniform(*spacing, size=count)
    gaps *= span / gaps.sum()
    return np.concatenate([[MARGIN_M], MARGIN_M + np.cumsum(gaps)])


def _prune(b: _Builder, rng: np.random.Generator, fraction: float, keep: set[int], directed: bool = False) -> None:
    """Remove about ``fraction`` of the edges (not those in ``keep``), turning X crossings into T junctions.

    Only edges between two four-way crossings go, and only while the network stays connected (``directed``:
    strongly connected, when it has one-way streets), so no dead end and no unreachable part appears.
    """
    kept = {id(b.edges[k]) for k in keep}
    for _ in range(int(fraction * len(b.edges))):
        deg = b.degree()
        for k in rng.permutation(len(b.edges)):
            e = b.edges[int(k)]
            if id(e) in kept or deg[e.a] < 4 or deg[e.b] < 4 or not b.connected(skip=int(k), directed=directed):
                continue
            del b.edges[int(k)]
            break


def _pick(rng: np.random.Generator, classes: tuple[tuple[float, RoadProfile], ...]) -> RoadProfile:
    """One road class by weight (no draw when there is only one)."""
    if len(classes) == 1:
        return classes[0][1]
    weights = np.array([w for w, _ in classes])
    return classes[int(rng.choice(len(classes), p=weights / weights.sum()))][1]


def _clearance_points(b: _Builder, skip: int | None) -> tuple[cKDTree, NDArray[np.float64], NDArray[np.int64]]:
    """Points along every edge but ``skip`` with the half width of road plus roadside there, and their edge."""
    pts, widths, edges = [], [], []
    for k, e in enumerate(b.edges):
        if k == skip:
            continue
        p = polyline.resample(e.points, 1.0)
        pts.append(p)
        widths.append(np.full(len(p), e.profile.half_w + e.profile.roadside_w))
        edges.append(np.full(len(p), k))
    return cKDTree(np.concatenate(pts)), np.concatenate(widths), np.concatenate(edges)


def _clearance_tree(b: _Builder, skip: int) -> tuple[cKDTree, NDArray[np.float64]]:
    tree, widths, _ = _clearance_points(b, skip)
    return tree, widths


def _tangent_at(points: NDArray[np.float64], at: float) -> NDArray[np.float64]:
    s = polyline.arc_length(points)
    i = int(np.clip(np.searchsorted(s, at), 1, len(s) - 1))
    t = points[i] - points[i - 1]
    return np.asarray(t / np.linalg.norm(t), dtype=np.float64)


def _add_cul_de_sacs(
    b: _Builder,
    rng: np.random.Generator,
    count: int,
    size_m: float,
    profile: RoadProfile,
    bulb: RoadProfile | None,
    y_share: float,
) -> None:
    """Side roads that end in a turning bulb, branching from the middle of long edges: square to the street, or
    (a share ``y_share`` of them) at 40-60 degrees, forking off like a Y (sharper forks would make a car coming
    from the far side turn back on itself)."""
    bulb_r = profile.half_w + 5.0
    candidates = [k for k, e in enumerate(b.edges) if e.length > 90 and not e.profile.oneway]
    rng.shuffle(candidates)
    added = 0
    for k in candidates:
        if added >= count:
            break
        edge = b.edges[k]
        at = edge.length * rng.uniform(0.4, 0.6)
        base = polyline.sample_at(edge.points, np.array([at]))[0]
        t = _tangent_at(edge.points, at)
        side = rng.choice([-1.0, 1.0])
        normal = side * np.array([-t[1], t[0]])
        spur_len = rng.uniform(45, 70)
        if y_share > 0 and rng.random() < y_share:
            angle = rng.uniform(np.deg2rad(40.0), np.deg2rad(60.0))
            heading = np.sin(angle) * normal + np.cos(angle) * rng.choice([-1.0, 1.0]) * t
            end = base + heading * spur_len
        else:
            end = base + normal * spur_len + t * rng.uniform(-10, 10)
        if not (MARGIN_M <= end[0] <= size_m - MARGIN_M and MARGIN_M <= end[1] <= size_m - MARGIN_M):
            continue
        pts = _bent(base, end, rng.uniform(-SPUR_BEND, SPUR_BEND))
        tree, widths = _clearance_tree(b, skip=k)
        probe = polyline.resample(pts, 1.0)
        dist, idx = tree.query(probe)
        if np.any(dist < widths[idx] + profile.half_w + profile.roadside_w + 20):
            continue
        d_end, i_end = tree.query(end)
        if d_end < widths[i_end] + bulb_r + profile.roadside_w + 25:
            continue
        n = b.split(k, at)
        m = b.node(end)
        b.edge(n, m, pts, profile)
        b.bulbs[m] = bulb_r
        b.bulb_profiles[m] = bulb if bulb is not None else profile
        added += 1


def _add_roundabout(b: _Builder, node: int, radius: float, ring: RoadProfile) -> bool:
    """Replace the crossing at ``node`` by a one-way ring (anticlockwise: right-hand traffic)."""
    centre = b.nodes[node]
    plans: list[tuple[int, NDArray[np.float64], NDArray[np.float64]]] = []
    for k, e in enumerate(b.edges):
        if node not in (e.a, e.b):
            continue
        pts = e.points if e.a == node else e.points[::-1]
        far = np.linalg.norm(pts - centre, axis=1) > radius
        if not far.any() or e.length < 3 * radius:
            return False
        first = int(np.argmax(far))
        direction = pts[first] - centre
        direction /= np.linalg.norm(direction)
        plans.append((k, direction, pts[first:]))
    entries: list[tuple[float, int]] = []
    for k, direction, rest in plans:
        e = b.edges[k]
        attach_xy = centre + radius * direction
        attach = b.node(attach_xy)
        kept = np.vstack([attach_xy, rest])
        if e.a == node:
            b.edges[k] = RoadEdge(attach, e.b, kept, e.profile)
        else:
            b.edges[k] = RoadEdge(e.a, attach, kept[::-1].copy(), e.profile)
        entries.append((float(np.arctan2(direction[1], direction[0])), attach))
    entries.sort()
    for i, (angle, attach) in enumerate(entries):
        next_angle, next_attach = entries[(i + 1) % len(entries)]
        if next_angle <= angle:
            next_angle += 2 * np.pi
        count = max(int(np.ceil(radius * (next_angle - angle) / STEP_M)), 2) + 1
        arc = np.linspace(angle, next_angle, count)
        pts = centre + radius * np.stack([np.cos(arc), np.sin(arc)], axis=1)
        b.edge(attach, next_attach, pts, ring)
    b.islands.append(Island((float(centre[0]), float(centre[1])), radius - ring.half_w))
    return True


def _add_roundabouts(
    b: _Builder, rng: np.random.Generator, interior: list[int], layout: LayoutParams, ring: RoadProfile
) -> None:
    """Roundabouts at a share of the inner crossings, at least 150 m apart."""
    rng.shuffle(interior)
    made: list[NDArray[np.float64]] = []
    for n in interior[: max(1, int(len(interior) * layout.roundabout_share))]:
        if any(np.linalg.norm(b.nodes[n] - c) < 150 for c in made):
            continue
        if _add_roundabout(b, n, float(rng.uniform(*layout.roundabout_r_m)), ring):
            made.append(b.nodes[n])


def _lot_fits(b: _Builder, lot: ParkingLot, edge: int, size_m: float) -> bool:
    """Whether a lot beside ``edge`` stays in the world, off every road but the one it opens to, and clear of
    turning bulbs, roundabouts and other lots."""
    c, s = np.cos(lot.yaw), np.sin(lot.yaw)
    u = np.linspace(-lot.half_len, lot.half_len, max(int(2 * lot.half_len), 2))
    # From 1 m inside the road-side edge to the far edge: the near edge lies on the road's curb line.
    w = np.linspace(-lot.half_depth + 1.0, lot.half_depth, max(int(2 * lot.half_depth), 2))
    uu, ww = (a.ravel() for a in np.meshgrid(u, w))
    pts = np.stack([lot.centre[0] + c * uu - s * ww, lot.centre[1] + s * uu + c * ww], axis=1)
    if (pts < 10.0).any() or (pts > size_m - 10.0).any():
        return False
    tree, widths, edges = _clearance_points(b, skip=None)
    dist, idx = tree.query(pts)
    own = edges[idx] == edge
    need = np.where(own, b.edges[edge].profile.half_w + 0.5, widths[idx] + 3.0)
    if np.any(dist < need):
        return False
    reach = np.hypot(lot.half_len, lot.half_depth)
    centre = np.asarray(lot.centre)
    for node, r in b.bulbs.items():
        if np.linalg.norm(b.nodes[node] - centre) < reach + r + 8.0:
            return False
    for island in b.islands:
        if np.linalg.norm(np.asarray(island.centre) - centre) < reach + island.radius + 20.0:
            return False
    return all(
        np.linalg.norm(np.asarray(o.centre) - centre) > reach + np.hypot(o.half_len, o.half_depth) + 5.0 for o in b.lots
    )


def _add_parking_lots(b: _Builder, rng: np.random.Generator, count: int, size_m: float) -> None:
    """Paved lots with one or two rows of bays, open to the middle of long two-way streets."""
    candidates = [k for k, e in enumerate(b.edges) if e.length > 110 and not e.profile.oneway]
    rng.shuffle(candidates)
    for k in candidates:
        if len(b.lots) >= count:
            break
        edge = b.edges[k]
        at = edge.length * rng.uniform(0.35, 0.65)
        base = polyline.sample_at(edge.points, np.array([at]))[0]
        t = _tangent_at(edge.points, at)
        side = float(rng.choice([-1.0, 1.0]))
        normal = side * np.array([-t[1], t[0]])
        half_len = float(rng.uniform(12.0, 30.0))
        rows = int(rng.integers(1, 3))
        half_depth = (rows * BAY_DEPTH_M + rng.uniform(6.0, 7.0)) / 2
        if edge.length < 2 * half_len + 50:
            continue
        centre = base + normal * (edge.profile.half_w + half_depth)
        lot = ParkingLot(
            (float(centre[0]), float(centre[1])),
            # The lot's own axes: u along the road, w away from it (its left normal is ``normal``).
            float(np.arctan2(side * t[1], side * t[0])),
            half_len,
            float(half_depth),
            edge.profile.parking_surface if edge.profile.parking else edge.profile.surface,
            rows,
        )
        if _lot_fits(b, lot, k, size_m):
            b.lots.append(lot)


def _lattice(
    b: _Builder, rng: np.random.Generator, xs: NDArray[np.float64], ys: NDArray[np.float64], jitter_m: float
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


def _cul_de_sac_count(layout: LayoutParams, crossings: int) -> int:
    return max(layout.cul_de_sac_min, int(crossings * layout.cul_de_sac_rate))


def grid_layout(rng: np.random.Generator, size_m: float, roads: RoadParams, layout: LayoutParams) -> RoadNetwork:
    """A grid of blocks ``block_m`` on a side, with a few streets missing (T junctions); optionally jittered,
    bent, with one-way streets, roundabouts, cul-de-sacs and parking lots."""
    b = _Builder()
    xs = _line_positions(rng, size_m, layout.block_m)
    ys = _line_positions(rng, size_m, layout.block_m)
    ids = _lattice(b, rng, xs, ys, layout.jitter_m)
    border: set[int] = set()

    def line_profile(i: int, last: int) -> tuple[RoadProfile, bool]:
        """The class of one street line, and whether it runs against the lattice (one-way lines only)."""
        if i in (0, last):
            return roads.main, False
        profile = _pick(rng, roads.streets)
        if roads.oneway_share > 0 and rng.random() < roads.oneway_share:
            return replace(profile, oneway=True), bool(rng.random() < 0.5)
        return profile, False

    def street(a: int, c: int, prof: RoadProfile, reverse: bool, on_border: bool) -> int:
        p0, p1 = b.nodes[a], b.nodes[c]
        if layout.bend > 0 and not on_border:
            pts = _bent(p0, p1, rng.uniform(-layout.bend, layout.bend))
        else:
            pts = polyline.resample(np.stack([p0, p1]), STEP_M)
        return b.edge(c, a, pts[::-1], prof) if reverse else b.edge(a, c, pts, prof)

    for j in range(len(ys)):
        prof, reverse = line_profile(j, len(ys) - 1)
        for i in range(len(xs) - 1):
            k = street(int(ids[i, j]), int(ids[i + 1, j]), prof, reverse, j in (0, len(ys) - 1))
            if j in (0, len(ys) - 1):
                border.add(k)
    for i in range(len(xs)):
        prof, reverse = line_profile(i, len(xs) - 1)
        for j in range(len(ys) - 1):
            k = street(int(ids[i, j]), int(ids[i, j + 1]), prof, reverse, i in (0, len(xs) - 1))
            if i in (0, len(xs) - 1):
                border.add(k)
    if layout.roundabout_share > 0:
        interior = [int(ids[i, j]) for i in range(1, len(xs) - 1) for j in range(1, len(ys) - 1)]
        _add_roundabouts(b, rng, interior, layout, roads.ring)
    oneway = any(e.profile.oneway for e in b.edges)
    _prune(b, rng, layout.prune, keep=border, directed=oneway)
    count = _cul_de_sac_count(layout, len(xs) * len(ys))
    if count > 0:
        _add_cul_de_sacs(b, rng, count, size_m, roads.dead_end, roads.bulb, layout.y_share)
    if layout.lots > 0:
        _add_parking_lots(b, rng, layout.lots, size_m)
    return b.network("grid")


def suburban_layout(rng: np.random.Generator, size_m: float, roads: RoadParams, layout: LayoutParams) -> RoadNetwork:
    """A jittered grid of curved streets with cul-de-sacs and roundabouts."""
    b = _Builder()
    xs = _line_positions(rng, size_m, layout.block_m)
    ys = _line_positions(rng, size_m, layout.block_m)
    nx, ny = len(xs), len(ys)
    ids = _lattice(b, rng, xs, ys, layout.jitter_m)
    border: set[int] = set()
    collectors_x = {int(rng.integers(1, nx - 1))} if nx > 2 else set()
    collectors_y = {int(rng.integers(1, ny - 1))} if ny > 2 else set()
    # A class per street line, so a street keeps its cross-section from one crossing to the next.
    classes_y = [_pick(rng, roads.streets) for _ in range(ny)] if len(roads.streets) > 1 else None
    classes_x = [_pick(rng, roads.streets) for _ in range(nx)] if len(roads.streets) > 1 else None

    def line_profile(line: int, collectors: set[int], classes: list[RoadProfile] | None) -> RoadProfile:
        if line in collectors:
            return roads.main
        return classes[line] if classes is not None else roads.streets[0][1]

    for j in range(ny):
        for i in range(nx - 1):
            on_border = j in (0, ny - 1)
            prof = line_profile(j, collectors_y, classes_y)
            bend = 0.0 if on_border else rng.uniform(-layout.bend, layout.bend)
            k = b.edge(
                int(ids[i, j]), int(ids[i + 1, j]), _bent(b.nodes[ids[i, j]], b.nodes[ids[i + 1, j]], bend), prof
            )
            if on_border:
                border.add(k)
    for i in range(nx):
        for j in range(ny - 1):
            on_border = i in (0, nx - 1)
            prof = line_profile(i, collectors_x, classes_x)
            bend = 0.0 if on_border else rng.uniform(-layout.bend, layout.bend)
            k = b.edge(
                int(ids[i, j]), int(ids[i, j + 1]), _bent(b.nodes[ids[i, j]], b.nodes[ids[i, j + 1]], bend), prof
            )
            if on_border:
                border.add(k)
    if layout.roundabout_share > 0:
        interior = [int(ids[i, j]) for i in range(1, nx - 1) for j in range(1, ny - 1)]
        _add_roundabouts(b, rng, interior, layout, roads.ring)
    # Ring entries have degree 3, so pruning (which needs two four-way ends) never touches a roundabout.
    _prune(b, rng, layout.prune, keep=border)
    count = _cul_de_sac_count(layout, nx * ny)
    if count > 0:
        _add_cul_de_sacs(b, rng, count, size_m, roads.dead_end, roads.bulb, layout.y_share)
    if layout.lots > 0:
        _add_parking_lots(b, rng, layout.lots, size_m)
    return b.network("suburban")


def rural_layout(rng: np.random.Generator, size_m: float, roads: RoadParams, layout: LayoutParams) -> RoadNetwork:
    """A wavy loop road with one or two crossing roads (T or X junctions) and a farm track or two."""
    b = _Builder()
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
    chord = _bent(b.nodes[n1], b.nodes[n2], rng.uniform(-layout.bend, layout.bend))
    k = b.edge(n1, n2, chord, minor)
    mid = b.split(k, b.edges[k].length * rng.uniform(0.4, 0.6))
    n3 = nodes[t3 % (2 * np.pi)]
    stem = _pick(rng, roads.streets)
    b.edge(n3, mid, _bent(b.nodes[n3], b.nodes[mid], rng.uniform(-layout.stem_bend, layout.stem_bend)), stem)
    if crossing:
        n4 = nodes[attach[3] % (2 * np.pi)]
        b.edge(mid, n4, _bent(b.nodes[mid], b.nodes[n4], rng.uniform(-layout.stem_bend, layout.stem_bend)), stem)
    if layout.cul_de_sac_min > 0:
        _add_cul_de_sacs(b, rng, layout.cul_de_sac_min, size_m, roads.dead_end, roads.bulb, layout.y_share)
    if layout.lots > 0:
        _add_parking_lots(b, rng, layout.lots, size_m)
    return b.network("rural")


Layout = Callable[[np.random.Generator, float, RoadParams, LayoutParams], RoadNetwork]
LAYOUTS: dict[str, Layout] = {
    "grid": grid_layout,
    "suburban": suburban_layout,
    "rural": rural_layout,
}
