"""The road network of a world: nodes, road edges with a cross-section profile, and the graph around them.

Edges are polylines from node ``a`` to node ``b``. Right-hand traffic. One-way edges (roundabout rings, some grid
streets) may only be driven from ``a`` to ``b``. Dead-end nodes carry a turning bulb (cul-de-sac) so a car can
always turn round. Parking lots are paved rectangles beside a road, open to it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from sim import polyline

PARKING_STRIP_M = 2.3
CURB_HEIGHT_M = 0.15  # a curb where the road has a sidewalk, unless the profile says otherwise
EDGE_STEP_M = 0.03  # the lip between the asphalt and the ground beside a road without sidewalk
VERGE_KINDS = ("none", "grass", "gravel", "dirt")


@dataclass(frozen=True)
class RoadProfile:
    """Cross-section of a road, from the centreline outwards: lanes, a parking strip or a paved shoulder, the
    curb line, an unpaved verge, the sidewalk. Materials name entries of the world's material table
    (``sim.params.SurfaceParams``); the defaults are the named styles' own.
    """

    lanes: int
    lane_w: float
    parking: bool = False
    sidewalk_w: float = 0.0
    oneway: bool = False
    markings: bool = True
    shoulder_w: float = 0.0  # paved and drivable, outside the edge line (roads without parking)
    verge: str = "none"  # one of VERGE_KINDS: the strip just beyond the curb line, before any sidewalk
    verge_w: float = 0.0
    curb_m: float | None = None  # step up from the road to what is beside it; None: CURB_HEIGHT_M or EDGE_STEP_M
    surface: str = "asphalt"
    parking_surface: str = "parking"
    sidewalk_surface: str = "paving"

    @property
    def curb_height(self) -> float:
        if self.curb_m is not None:
            return self.curb_m
        return CURB_HEIGHT_M if self.sidewalk_w > 0 else EDGE_STEP_M

    @property
    def roadside_w(self) -> float:
        """Verge plus sidewalk: how far beyond the curb line the road's own ground reaches."""
        return (self.verge_w if self.verge != "none" else 0.0) + self.sidewalk_w

    @property
    def drive_half_w(self) -> float:
        """Half the width of the driven lanes."""
        return self.lanes * self.lane_w / 2

    @property
    def half_w(self) -> float:
        """Half the width of the whole carriageway (lanes plus parking strips or shoulders): the curb line."""
        if self.parking:
            return self.drive_half_w + PARKING_STRIP_M
        return self.drive_half_w + self.shoulder_w if self.shoulder_w > 0 else self.drive_half_w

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


# A turning bulb of the named styles: plain asphalt with a 1.5 m sidewalk, whatever its street.
DEFAULT_BULB = RoadProfile(lanes=1, lane_w=6.0, sidewalk_w=1.5, markings=False)


@dataclass(frozen=True)
class ParkingLot:
    """A paved rectangle beside a road: centre, heading of its long side (along the road, turned so that the lot
    lies on its left: local u along the road, w away from it), half sizes (m).

    The side facing the road lies on that road's curb line, so the lot is open to the road. Bays are
    ``BAY_W_M`` wide in a row of ``BAY_DEPTH_M`` along each long side, with the aisle between them.
    """

    centre: tuple[float, float]
    yaw: float
    half_len: float
    half_depth: float
    surface: str = "asphalt"
    rows: int = 1  # rows of bays: along the far side, and along the road side too when 2


BAY_W_M, BAY_DEPTH_M = 2.6, 5.0


def node_degrees(n_nodes: int, edges: list[RoadEdge]) -> NDArray[np.int64]:
    """How many edges end at each node (a loop edge counts twice), for a finished network or one being built."""
    deg = np.zeros(n_nodes, dtype=np.int64)
    for edge in edges:
        deg[edge.a] += 1
        deg[edge.b] += 1
    return deg


@dataclass
class RoadNetwork:
    nodes: NDArray[np.float64]  # (N, 2)
    edges: list[RoadEdge]
    bulbs: dict[int, float] = field(default_factory=dict)  # dead-end node -> turning circle radius (m)
    islands: list[Island] = field(default_factory=list)
    style: str = ""
    bulb_profiles: dict[int, RoadProfile] = field(default_factory=dict)  # missing: DEFAULT_BULB
    lots: list[ParkingLot] = field(default_factory=list)

    def bulb_profile(self, node: int) -> RoadProfile:
        return self.bulb_profiles.get(node, DEFAULT_BULB)

    def incident(self) -> dict[int, list[tuple[int, bool]]]:
        """node -> [(edge index, leaving forward)] for every edge that may be driven away from the node."""
        out: dict[int, list[tuple[int, bool]]] = {i: [] for i in range(len(self.nodes))}
        for k, edge in enumerate(self.edges):
            out[edge.a].append((k, True))
            if not edge.profile.oneway:
                out[edge.b].append((k, False))
        return out

    def degree(self) -> NDArray[np.int64]:
        return node_degrees(len(self.nodes), self.edges)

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

    def edge_points(self, step: float) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """All edges resampled at ``step``, stacked, with the edge index of each point."""
        pts = [polyline.resample(e.points, step) for e in self.edges]
        idx = [np.full(len(p), k, dtype=np.int64) for k, p in enumerate(pts)]
        return np.concatenate(pts), np.concatenate(idx)
