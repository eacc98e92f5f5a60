"""Road-network layouts per world style: a Manhattan grid, curvy suburbs with cul-de-sacs and roundabouts, and
sparse rural roads. Each is deterministic given its random generator; all keep roads 50 m inside the world edge
and leave no dead end without a turning bulb, so a car can drive them for ever.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from sim import polyline
from sim.network import Island, RoadEdge, RoadNetwork, RoadProfile

MARGIN_M = 50.0
STEP_M = 2.0
STYLES = ("grid", "suburban", "rural")

GRID_BORDER = RoadProfile(lanes=2, lane_w=3.25, sidewalk_w=2.5)
GRID_PROFILES: list[tuple[float, RoadProfile]] = [
    (0.15, RoadProfile(lanes=4, lane_w=3.5, parking=True, sidewalk_w=4.0)),
    (0.15, RoadProfile(lanes=4, lane_w=3.25, sidewalk_w=3.5)),
    (0.15, RoadProfile(lanes=3, lane_w=3.25, sidewalk_w=3.0)),
    (0.30, RoadProfile(lanes=2, lane_w=3.25, parking=True, sidewalk_w=3.0)),
    (0.25, RoadProfile(lanes=2, lane_w=3.5, sidewalk_w=2.5)),
]
SUBURB_COLLECTOR = RoadProfile(lanes=2, lane_w=3.5, parking=True, sidewalk_w=2.0)
SUBURB_LOCAL = RoadProfile(lanes=2, lane_w=3.0, sidewalk_w=1.8)
SUBURB_CUL_DE_SAC = RoadProfile(lanes=1, lane_w=6.0, sidewalk_w=1.5, markings=False)
ROUNDABOUT_RING = RoadProfile(lanes=1, lane_w=7.0, sidewalk_w=2.0, oneway=True)
RURAL_MAIN = RoadProfile(lanes=2, lane_w=3.5)
RURAL_MINOR = RoadProfile(lanes=2, lane_w=3.0)
RURAL_TRACK = RoadProfile(lanes=1, lane_w=5.5, markings=False)


class _Builder:
    """A mutable network under construction."""

    def __init__(self) -> None:
        self.nodes: list[NDArray[np.float64]] = []
        self.edges: list[RoadEdge] = []
        self.bulbs: dict[int, float] = {}
        self.islands: list[Island] = []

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

    def connected(self, skip: int | None = None) -> bool:
        """Whether every node with an edge is reachable from every other (ignoring direction)."""
        adj: dict[int, list[int]] = {}
        for k, e in enumerate(self.edges):
            if k == skip:
                continue
            adj.setdefault(e.a, []).append(e.b)
            adj.setdefault(e.b, []).append(e.a)
        if not adj:
            return False
        start = next(iter(adj))
        seen, todo = {start}, [start]
        while todo:
            n = todo.pop()
            for m in adj[n]:
                if m not in seen:
                    seen.add(m)
                    todo.append(m)
        return len(seen) == len(adj)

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
        return RoadNetwork(np.array([self.nodes[i] for i in used]), edges, bulbs, self.islands, style)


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


def _prune(b: _Builder, rng: np.random.Generator, fraction: float, keep: set[int]) -> None:
    """Remove about ``fraction`` of the edges (not those in ``keep``), turning X crossings into T junctions.

    Only edges between two four-way crossings go, and only while the network stays connected, so no dead end
    and no unreachable part appears.
    """
    kept = {id(b.edges[k]) for k in keep}
    for _ in range(int(fraction * len(b.edges))):
        deg = b.degree()
        for k in rng.permutation(len(b.edges)):
            e = b.edges[int(k)]
            if id(e) in kept or deg[e.a] < 4 or deg[e.b] < 4 or not b.connected(skip=int(k)):
                continue
            del b.edges[int(k)]
            break


def _clearance_tree(b: _Builder, skip: int) -> tuple[cKDTree, NDArray[np.float64]]:
    """Points along every edge but ``skip`` with the half width of road plus sidewalk there."""
    pts, widths = [], []
    for k, e in enumerate(b.edges):
        if k == skip:
            continue
        p = polyline.resample(e.points, 1.0)
        pts.append(p)
        widths.append(np.full(len(p), e.profile.half_w + e.profile.sidewalk_w))
    return cKDTree(np.concatenate(pts)), np.concatenate(widths)


def _add_cul_de_sacs(b: _Builder, rng: np.random.Generator, count: int, size_m: float, profile: RoadProfile) -> None:
    """Side roads that end in a turning bulb, branching from the middle of long edges."""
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
        s = polyline.arc_length(edge.points)
        i = int(np.clip(np.searchsorted(s, at), 1, len(s) - 1))
        t = edge.points[i] - edge.points[i - 1]
        t /= np.linalg.norm(t)
        side = rng.choice([-1.0, 1.0])
        normal = side * np.array([-t[1], t[0]])
        spur_len = rng.uniform(45, 70)
        end = base + normal * spur_len + t * rng.uniform(-10, 10)
        if not (MARGIN_M <= end[0] <= size_m - MARGIN_M and MARGIN_M <= end[1] <= size_m - MARGIN_M):
            continue
        pts = _bent(base, end, rng.uniform(-0.12, 0.12))
        tree, widths = _clearance_tree(b, skip=k)
        probe = polyline.resample(pts, 1.0)
        dist, idx = tree.query(probe)
        if np.any(dist < widths[idx] + profile.half_w + profile.sidewalk_w + 20):
            continue
        d_end, i_end = tree.query(end)
        if d_end < widths[i_end] + bulb_r + profile.sidewalk_w + 25:
            continue
        n = b.split(k, at)
        m = b.node(end)
        b.edge(n, m, pts, profile)
        b.bulbs[m] = bulb_r
        added += 1


def _add_roundabout(b: _Builder, node: int, radius: float) -> bool:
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
        b.edge(attach, next_attach, pts, ROUNDABOUT_RING)
    b.islands.append(Island((float(centre[0]), float(centre[1])), radius - ROUNDABOUT_RING.half_w))
    return True


def grid_layout(rng: np.random.Generator, size_m: float) -> RoadNetwork:
    """A Manhattan grid of blocks 80-130 m on a side, with a few streets missing (T junctions)."""
    b = _Builder()
    xs = _line_positions(rng, size_m, (80.0, 130.0))
    ys = _line_positions(rng, size_m, (80.0, 130.0))
    weights = np.array([w for w, _ in GRID_PROFILES])
    ids = np.array([[b.node((x, y)) for y in ys] for x in xs])
    border: set[int] = set()

    def line_profile(i: int, last: int) -> RoadProfile:
        if i in (0, last):
            return GRID_BORDER
        return GRID_PROFILES[int(rng.choice(len(GRID_PROFILES), p=weights / weights.sum()))][1]

    for j in range(len(ys)):
        prof = line_profile(j, len(ys) - 1)
        for i in range(len(xs) - 1):
            p0, p1 = b.nodes[ids[i, j]], b.nodes[ids[i + 1, j]]
            k = b.edge(int(ids[i, j]), int(ids[i + 1, j]), polyline.resample(np.stack([p0, p1]), STEP_M), prof)
            if j in (0, len(ys) - 1):
                border.add(k)
    for i in range(len(xs)):
        prof = line_profile(i, len(xs) - 1)
        for j in range(len(ys) - 1):
            p0, p1 = b.nodes[ids[i, j]], b.nodes[ids[i, j + 1]]
            k = b.edge(int(ids[i, j]), int(ids[i, j + 1]), polyline.resample(np.stack([p0, p1]), STEP_M), prof)
            if i in (0, len(xs) - 1):
                border.add(k)
    _prune(b, rng, 0.08, keep=border)
    return b.network("grid")


def suburban_layout(rng: np.random.Generator, size_m: float) -> RoadNetwork:
    """A jittered grid of curved streets with cul-de-sacs and roundabouts."""
    b = _Builder()
    xs = _line_positions(rng, size_m, (100.0, 140.0))
    ys = _line_positions(rng, size_m, (100.0, 140.0))
    nx, ny = len(xs), len(ys)
    ids = np.zeros((nx, ny), dtype=np.int64)
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            jitter = rng.uniform(-14, 14, size=2)
            if i in (0, nx - 1):
                jitter[0] = 0.0  # the border stays on the border so nothing leaves the world
            if j in (0, ny - 1):
                jitter[1] = 0.0
            ids[i, j] = b.node((x + jitter[0], y + jitter[1]))
    border: set[int] = set()
    collectors_x = {int(rng.integers(1, nx - 1))} if nx > 2 else set()
    collectors_y = {int(rng.integers(1, ny - 1))} if ny > 2 else set()
    for j in range(ny):
        for i in range(nx - 1):
            on_border = j in (0, ny - 1)
            prof = SUBURB_COLLECTOR if (j in collectors_y) else SUBURB_LOCAL
            bend = 0.0 if on_border else rng.uniform(-0.15, 0.15)
            k = b.edge(
                int(ids[i, j]), int(ids[i + 1, j]), _bent(b.nodes[ids[i, j]], b.nodes[ids[i + 1, j]], bend), prof
            )
            if on_border:
                border.add(k)
    for i in range(nx):
        for j in range(ny - 1):
            on_border = i in (0, nx - 1)
            prof = SUBURB_COLLECTOR if (i in collectors_x) else SUBURB_LOCAL
            bend = 0.0 if on_border else rng.uniform(-0.15, 0.15)
            k = b.edge(
                int(ids[i, j]), int(ids[i, j + 1]), _bent(b.nodes[ids[i, j]], b.nodes[ids[i, j + 1]], bend), prof
            )
            if on_border:
                border.add(k)
    interior = [int(ids[i, j]) for i in range(1, nx - 1) for j in range(1, ny - 1)]
    rng.shuffle(interior)
    made: list[NDArray[np.float64]] = []
    for n in interior[: max(1, len(interior) // 2)]:
        if any(np.linalg.norm(b.nodes[n] - c) < 150 for c in made):
            continue
        if _add_roundabout(b, n, radius=float(rng.uniform(13.0, 16.0))):
            made.append(b.nodes[n])
    # Ring entries have degree 3, so pruning (which needs two four-way ends) never touches a roundabout.
    _prune(b, rng, 0.15, keep=border)
    _add_cul_de_sacs(b, rng, count=max(2, nx * ny // 4), size_m=size_m, profile=SUBURB_CUL_DE_SAC)
    return b.network("suburban")


def rural_layout(rng: np.random.Generator, size_m: float) -> RoadNetwork:
    """A wavy loop road with one or two crossing roads (T or X junctions) and a farm track or two."""
    b = _Builder()
    centre = np.array([size_m / 2, size_m / 2])
    r0 = size_m / 2 - MARGIN_M - 35.0
    harmonics = [(k, rng.uniform(6, 22) / k**0.5, rng.uniform(0, 2 * np.pi)) for k in (2, 3, 4)]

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
    crossing = bool(rng.random() < 0.5)
    attach = [t1, t2, t3] + ([t3 + np.pi + rng.uniform(-0.2, 0.2)] if crossing else [])
    attach_sorted = sorted(a % (2 * np.pi) for a in attach)
    nodes = {a: b.node(on_loop(a)) for a in attach_sorted}
    for i, a in enumerate(attach_sorted):
        nxt = attach_sorted[(i + 1) % len(attach_sorted)]
        if nxt <= a:
            nxt += 2 * np.pi
        theta = np.linspace(a, nxt, max(int((nxt - a) * r0 / STEP_M), 4))
        pts = centre + radius(theta)[:, None] * np.stack([np.cos(theta), np.sin(theta)], axis=1)
        b.edge(nodes[a], nodes[attach_sorted[(i + 1) % len(attach_sorted)]], pts, RURAL_MAIN)
    n1, n2 = nodes[t1 % (2 * np.pi)], nodes[t2 % (2 * np.pi)]
    chord = _bent(b.nodes[n1], b.nodes[n2], rng.uniform(-0.12, 0.12))
    k = b.edge(n1, n2, chord, RURAL_MINOR)
    mid = b.split(k, b.edges[k].length * rng.uniform(0.4, 0.6))
    n3 = nodes[t3 % (2 * np.pi)]
    b.edge(n3, mid, _bent(b.nodes[n3], b.nodes[mid], rng.uniform(-0.1, 0.1)), RURAL_MINOR)
    if crossing:
        n4 = nodes[attach[3] % (2 * np.pi)]
        b.edge(mid, n4, _bent(b.nodes[mid], b.nodes[n4], rng.uniform(-0.1, 0.1)), RURAL_MINOR)
    _add_cul_de_sacs(b, rng, count=2, size_m=size_m, profile=RURAL_TRACK)
    return b.network("rural")


LAYOUTS: dict[str, Callable[[np.random.Generator, float], RoadNetwork]] = {
    "grid": grid_layout,
    "suburban": suburban_layout,
    "rural": rural_layout,
}
