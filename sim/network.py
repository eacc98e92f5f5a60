"""The road network of a world: nodes, road edges with a cross-section profile, and the graph around them.

Edges are polylines from node ``a`` to node ``b``. Right-hand traffic. One-way edges (roundabout rings) may only
be driven from ``a`` to ``b``. Dead-end nodes carry a turning bulb (cul-de-sac) so a car can always turn round.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from sim import polyline

PARKING_STRIP_M = 2.3


@dataclass(frozen=True)
class RoadProfile:
    """Cross-section of a road, from the centreline outwards: lanes, optional parking strip, curb and sidewalk."""

    lanes: int
    lane_w: float
    parking: bool = False
    sidewalk_w: float = 0.0
    oneway: bool = False
    markings: bool = True

    @property
    def drive_half_w(self) -> float:
        """Half the width of the driven lanes."""
        return self.lanes * self.lane_w / 2

    @property
    def half_w(self) -> float:
        """Half the width of the whole carriageway (lanes plus parking strips): the curb line."""
        return self.drive_half_w + (PARKING_STRIP_M if self.parking else 0.0)

    @property
    def lane_offset(self) -> float:
        """How far right of the centreline (in the travel direction) a car drives in the rightmost lane."""
        if self.lanes == 1:
            return 0.0
        return self.drive_half_w - self.lane_w / 2


@dataclass
class RoadEdge:
    a: int
    b: int
    points: NDArray[np.float64]
    profile: RoadProfile

    @property
    def length(self) -> float:
        return polyline.length(self.points)


@dataclass
class Island:
    """A roundabout's central island (terrain, maybe a tree), centre and radius in metres."""

    centre: tuple[float, float]
    radius: float


@dataclass
class RoadNetwork:
    nodes: NDArray[np.float64]  # (N, 2)
    edges: list[RoadEdge]
    bulbs: dict[int, float] = field(default_factory=dict)  # dead-end node -> turning circle radius (m)
    islands: list[Island] = field(default_factory=list)
    style: str = ""

    def incident(self) -> dict[int, list[tuple[int, bool]]]:
        """node -> [(edge index, leaving forward)] for every edge that may be driven away from the node."""
        out: dict[int, list[tuple[int, bool]]] = {i: [] for i in range(len(self.nodes))}
        for k, edge in enumerate(self.edges):
            out[edge.a].append((k, True))
            if not edge.profile.oneway:
                out[edge.b].append((k, False))
        return out

    def degree(self) -> NDArray[np.int64]:
        deg = np.zeros(len(self.nodes), dtype=np.int64)
        for edge in self.edges:
            deg[edge.a] += 1
            deg[edge.b] += 1
        return deg

    def junction_radius(self) -> dict[int, float]:
        """Nodes where roads meet (degree >= 3, or a roundabout entry) -> radius of the marking-free zone."""
        deg = self.degree()
        widest: dict[int, float] = {}
        oneway_touch: set[int] = set()
        for edge in self.edges:
            for n in (edge.a, edge.b):
                widest[n] = max(widest.get(n, 0.0), edge.profile.half_w)
                if edge.profile.oneway:
                    oneway_touch.add(n)
        return {n: widest[n] + 3.0 for n in widest if deg[n] >= 3 or n in oneway_touch}

    @property
    def total_length(self) -> float:
        return float(sum(e.length for e in self.edges))

    def edge_points(self, step: float) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """All edges resampled at ``step``, stacked, with the edge index of each point."""
        pts = [polyline.resample(e.points, step) for e in self.edges]
        idx = [np.full(len(p), k, dtype=np.int64) for k, p in enumerate(pts)]
        return np.concatenate(pts), np.concatenate(idx)
