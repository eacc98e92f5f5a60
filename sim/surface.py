"""The ground of a world as rasters: SemanticKITTI surface label, height and mean lidar intensity per cell.

Raster convention (the one the truth attachment carries): ``row = floor((y - origin_y) / cell_m)``,
``col = floor((x - origin_x) / cell_m)``; x east, y north, so row 0 is the southern edge. Roads are rasterised
by the exact distance to their centrelines (one Euclidean distance transform per road half-width, so a wide road
and a narrow one meeting at a junction both keep their true width), then painted with parking strips, lane
markings, curbs and sidewalks from each cell's lateral offset and arc length along its nearest road.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import distance_transform_edt

from sim import polyline
from sim.labels import REFLECTIVITY, ROAD_LABELS, Label
from sim.network import RoadNetwork
from sim.terrain import smooth_noise

CURB_HEIGHT_M = 0.15
MARK_HALF_W = 0.15  # slightly over half a 0.25 m cell: painted lines stay unbroken on the raster
DASH_ON_M, DASH_PERIOD_M = 3.0, 9.0
# Gentle relief per style: amplitude (m) of the off-road bumps; slopes stay a few per cent.
TERRAIN_RELIEF_M = {"grid": 0.05, "suburban": 0.12, "rural": 0.25}


@dataclass
class Surface:
    """Ground rasters of one world (see the module docstring for the raster convention)."""

    origin_xy: tuple[float, float]
    cell_m: float
    labels: NDArray[np.uint8]
    height: NDArray[np.float32]
    intensity: NDArray[np.float32]
    margin: NDArray[np.float32]  # signed distance (m) to the nearest curb line: negative on the carriageway

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.labels.shape[0]), int(self.labels.shape[1]))

    @property
    def road(self) -> NDArray[np.bool_]:
        return np.isin(self.labels, np.array(ROAD_LABELS, dtype=np.uint8))

    def cell_index(self, x: NDArray[np.floating], y: NDArray[np.floating]) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """(rows, cols) of world points, clamped to the raster (outside, the edge cells continue)."""
        rows = np.floor((y - self.origin_xy[1]) / self.cell_m).astype(np.intp)
        cols = np.floor((x - self.origin_xy[0]) / self.cell_m).astype(np.intp)
        np.clip(rows, 0, self.shape[0] - 1, out=rows)
        np.clip(cols, 0, self.shape[1] - 1, out=cols)
        return rows, cols

    def height_at(self, x: NDArray[np.floating], y: NDArray[np.floating]) -> NDArray[np.float32]:
        rows, cols = self.cell_index(x, y)
        return self.height[rows, cols]

    def margin_at(self, x: NDArray[np.floating], y: NDArray[np.floating]) -> NDArray[np.float32]:
        rows, cols = self.cell_index(x, y)
        return self.margin[rows, cols]


@dataclass
class _Centrelines:
    """Densely sampled road centrelines (and bulb centres), one row per sample."""

    x: NDArray[np.float64]
    y: NDArray[np.float64]
    tx: NDArray[np.float64]
    ty: NDArray[np.float64]
    s: NDArray[np.float64]
    half_w: NDArray[np.float64]
    edge: NDArray[np.int64]  # -1 for a turning bulb
    cap: NDArray[np.float64]  # 0 for a round end; +1 / -1 for a flat end facing along / against the tangent


def _flat_ends(network: RoadNetwork) -> set[tuple[int, int]]:
    """(edge, node) ends that get a square cap: a road ending in a junction with no road at least as wide
    carrying on beyond it (a wide street meeting a narrow one in a T, a street entering a roundabout). A round cap
    there would bulge out of the far side of the crossing road.
    """
    flat: set[tuple[int, int]] = set()
    deg = network.degree()
    ends: dict[int, list[tuple[int, NDArray[np.float64]]]] = {}
    for k, e in enumerate(network.edges):
        for node, pts in ((e.a, e.points), (e.b, e.points[::-1])):
            d = pts[min(3, len(pts) - 1)] - pts[0]
            ends.setdefault(node, []).append((k, d / max(float(np.linalg.norm(d)), 1e-9)))
    for node, items in ends.items():
        if deg[node] < 3:
            continue
        for k, leaving in items:
            own = network.edges[k].profile.half_w
            carries_on = any(
                j != k and float(np.dot(leaving, other)) < -0.7 and network.edges[j].profile.half_w >= own - 1e-6
                for j, other in items
            )
            if not carries_on:
                flat.add((k, node))
    return flat


def _centrelines(network: RoadNetwork, spacing: float) -> _Centrelines:
    flat = _flat_ends(network)
    parts: list[tuple[NDArray[np.float64], ...]] = []
    for k, edge in enumerate(network.edges):
        total = edge.length
        at = np.append(np.arange(0.0, total, spacing), total)
        pts = polyline.sample_at(edge.points, at)
        tan = polyline.tangents(pts)
        n = len(at)
        cap = np.zeros(n)
        if (k, edge.a) in flat:
            cap[0] = -1.0
        if (k, edge.b) in flat:
            cap[-1] = 1.0
        parts.append(
            (pts[:, 0], pts[:, 1], tan[:, 0], tan[:, 1], at, np.full(n, edge.profile.half_w), np.full(n, k), cap)
        )
    for node, radius in network.bulbs.items():
        x, y = network.nodes[node]
        parts.append(tuple(np.array([v]) for v in (x, y, 1.0, 0.0, 0.0, radius, -1, 0.0)))
    cols = [np.concatenate([p[i] for p in parts]) for i in range(8)]
    return _Centrelines(cols[0], cols[1], cols[2], cols[3], cols[4], cols[5], cols[6].astype(np.int64), cols[7])


def _nearest_road(
    lines: _Centrelines, shape: tuple[int, int], origin: tuple[float, float], cell: float
) -> tuple[NDArray[np.float32], NDArray[np.int64]]:
    """Per cell: margin to the curb line of the road it is closest to (in road-width terms) and that sample."""
    best = np.full(shape, np.inf, dtype=np.float32)
    owner = np.zeros(shape, dtype=np.int64)
    xc = (origin[0] + (np.arange(shape[1]) + 0.5) * cell).astype(np.float32)[None, :]
    yc = (origin[1] + (np.arange(shape[0]) + 0.5) * cell).astype(np.float32)[:, None]
    rows_all = np.clip(np.floor((lines.y - origin[1]) / cell).astype(np.int64), 0, shape[0] - 1)
    cols_all = np.clip(np.floor((lines.x - origin[0]) / cell).astype(np.int64), 0, shape[1] - 1)
    for hw in np.unique(lines.half_w):
        members = np.flatnonzero(lines.half_w == hw)
        sample_at_cell = np.full(shape, -1, dtype=np.int64)
        sample_at_cell[rows_all[members], cols_all[members]] = members
        _, (ir, ic) = distance_transform_edt(sample_at_cell < 0, return_indices=True)
        nearest = sample_at_cell[ir, ic]
        del ir, ic
        dx = xc - lines.x[nearest].astype(np.float32)
        dy = yc - lines.y[nearest].astype(np.float32)
        dist2 = dx * dx + dy * dy
        margin = np.sqrt(dist2) - np.float32(hw)
        cap = lines.cap[nearest].astype(np.float32)
        beyond = cap * (dx * lines.tx[nearest].astype(np.float32) + dy * lines.ty[nearest].astype(np.float32))
        square = beyond > 0  # past a square end: outside unless within the road's width and not past the end
        lateral = np.sqrt(np.maximum(dist2[square] - beyond[square] ** 2, 0.0))
        margin[square] = np.maximum(lateral - np.float32(hw), beyond[square])
        del dist2, cap, beyond, square, lateral
        better = margin < best
        best[better] = margin[better]
        owner[better] = nearest[better]
    return best, owner


def _junction_mask(
    network: RoadNetwork, shape: tuple[int, int], origin: tuple[float, float], cell: float
) -> NDArray[np.bool_]:
    """Cells inside junctions, where no lane markings are painted."""
    mask = np.zeros(shape, dtype=bool)
    for node, radius in network.junction_radius().items():
        x, y = network.nodes[node]
        r0 = max(int((y - radius - origin[1]) / cell), 0)
        r1 = min(int((y + radius - origin[1]) / cell) + 1, shape[0])
        c0 = max(int((x - radius - origin[0]) / cell), 0)
        c1 = min(int((x + radius - origin[0]) / cell) + 1, shape[1])
        if r0 >= r1 or c0 >= c1:
            continue
        yy = origin[1] + (np.arange(r0, r1) + 0.5)[:, None] * cell - y
        xx = origin[0] + (np.arange(c0, c1) + 0.5)[None, :] * cell - x
        mask[r0:r1, c0:c1] |= xx * xx + yy * yy < radius * radius
    return mask


def _markings(
    v: NDArray[np.float32],
    s: NDArray[np.float32],
    lanes: NDArray[np.int64],
    lane_w: NDArray[np.float32],
    parking: NDArray[np.bool_],
    oneway: NDArray[np.bool_],
) -> NDArray[np.bool_]:
    """Painted cells, from the lateral offset ``v`` (m, left positive) and arc length ``s`` along the road."""
    av = np.abs(v)
    drive_hw = lanes * lane_w / 2
    edge_line = np.where(parking, drive_hw, drive_hw - 0.3)
    paint = np.abs(av - edge_line) < MARK_HALF_W
    dashed = np.mod(s, DASH_PERIOD_M) < DASH_ON_M
    two_way = ~oneway
    paint |= two_way & (lanes == 2) & (av < MARK_HALF_W) & dashed
    paint |= two_way & (lanes == 3) & (np.abs(av - lane_w / 2) < MARK_HALF_W) & dashed
    paint |= two_way & (lanes == 4) & (av < MARK_HALF_W + 0.05)
    paint |= two_way & (lanes == 4) & (np.abs(av - lane_w) < MARK_HALF_W) & dashed
    return paint


def rasterise(network: RoadNetwork, size_m: float, cell_m: float, rng: np.random.Generator) -> Surface:
    """The ground rasters of a ``size_m`` square world whose south-west corner is the origin."""
    n = int(np.ceil(size_m / cell_m))
    shape = (n, n)
    origin = (0.0, 0.0)
    lines = _centrelines(network, spacing=cell_m / 3)
    margin, owner = _nearest_road(lines, shape, origin, cell_m)

    # Per-cell attributes of the owning road (a bulb owns its disc: plain road, no paint).
    edge = lines.edge[owner]
    on_edge = edge >= 0
    safe_edge = np.where(on_edge, edge, 0)
    prof = [e.profile for e in network.edges]
    lanes = np.array([p.lanes for p in prof], dtype=np.int64)[safe_edge]
    lane_w = np.array([p.lane_w for p in prof], dtype=np.float32)[safe_edge]
    parking = np.array([p.parking for p in prof])[safe_edge] & on_edge
    oneway = np.array([p.oneway for p in prof])[safe_edge]
    marked = np.array([p.markings for p in prof])[safe_edge] & on_edge
    sidewalk_w = np.array([p.sidewalk_w for p in prof], dtype=np.float32)[safe_edge]
    sidewalk_w = np.where(on_edge, sidewalk_w, np.float32(1.5))

    xc = (origin[0] + (np.arange(n) + 0.5) * cell_m).astype(np.float32)[None, :]
    yc = (origin[1] + (np.arange(n) + 0.5) * cell_m).astype(np.float32)[:, None]
    dx = xc - lines.x[owner].astype(np.float32)
    dy = yc - lines.y[owner].astype(np.float32)
    tx, ty = lines.tx[owner].astype(np.float32), lines.ty[owner].astype(np.float32)
    v = dx * -ty + dy * tx
    s = lines.s[owner].astype(np.float32) + dx * tx + dy * ty
    del dx, dy, tx, ty, owner

    road = margin < 0
    labels = np.full(shape, Label.TERRAIN, dtype=np.uint8)
    labels[(margin >= 0) & (margin < sidewalk_w)] = Label.SIDEWALK
    labels[road] = Label.ROAD
    labels[road & parking & (np.abs(v) > lanes * lane_w / 2)] = Label.PARKING
    junction = _junction_mask(network, shape, origin, cell_m)
    paint = road & marked & ~junction & _markings(v, s, lanes, lane_w, parking, oneway)
    labels[paint] = Label.LANE_MARKING
    del v, s, lanes, lane_w, parking, oneway, marked, junction, paint

    # Height: a gentle undulation shared by everything, curbs, and a little relief off the road.
    relief = TERRAIN_RELIEF_M.get(network.style, 0.1)
    base = 0.7 * smooth_noise(rng, shape, cell_m, 220.0) + 0.2 * smooth_noise(rng, shape, cell_m, 70.0)
    has_curb = sidewalk_w > 0
    bumps = relief * smooth_noise(rng, shape, cell_m, 30.0)
    ramp = np.clip((margin - sidewalk_w) / 3.0, 0.0, 1.0)
    height = base + np.where(road, 0.0, np.where(has_curb, CURB_HEIGHT_M, 0.03)) + np.where(road, 0.0, bumps * ramp)
    del bumps, ramp, base
    # Surface roughness per cell (smooth asphalt, rougher grass): real ground is never a perfect plane, and a
    # perfect plane scanned by sensor-fixed rings gives scan matching a pull towards zero motion.
    rough_sd = np.where(road, 0.006, np.where(labels == Label.TERRAIN, 0.03, 0.01)).astype(np.float32)
    height += rough_sd * rng.standard_normal(shape, dtype=np.float32)

    intensity = np.empty(shape, dtype=np.float32)
    for label, wavelength in (
        (Label.ROAD, 15.0),
        (Label.PARKING, 12.0),
        (Label.LANE_MARKING, 6.0),
        (Label.SIDEWALK, 10.0),
        (Label.TERRAIN, 8.0),
    ):
        where = labels == label
        refl = REFLECTIVITY[label]
        patch = smooth_noise(rng, shape, cell_m, wavelength)
        intensity[where] = refl.mean + refl.spread * patch[where]
    np.clip(intensity, 0.02, 1.0, out=intensity)
    return Surface(origin, cell_m, labels, height.astype(np.float32), intensity, margin.astype(np.float32))
