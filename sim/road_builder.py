"""A road network under construction (nodes, edges, turning bulbs, islands and parking lots), as the layout
generators of ``sim.layouts`` build it, and the curved road between two points they all draw."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from sim import polyline
from sim.network import Island, ParkingLot, RoadEdge, RoadNetwork, RoadProfile, node_degrees

MARGIN_M = 50.0  # roads stay this far inside the world edge
STEP_M = 2.0  # point spacing along a drawn road


class RoadBuilder:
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
        return node_degrees(len(self.nodes), self.edges)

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


def bent_road(p0: NDArray[np.float64], p1: NDArray[np.float64], bend: float) -> NDArray[np.float64]:
    """A curved road from p0 to p1; ``bend`` is the sideways pull of the midpoint as a fraction of the length."""
    d = p1 - p0
    normal = np.array([-d[1], d[0]])
    control = (p0 + p1) / 2 + bend * normal
    return polyline.quadratic_bezier(p0, control, p1, STEP_M)
