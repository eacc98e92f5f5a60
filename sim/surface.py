"""The ground of a world as rasters: SemanticKITTI surface label, material, height and mean lidar intensity per
cell.

Raster convention (the one the truth attachment carries): ``row = floor((y - origin_y) / cell_m)``,
``col = floor((x - origin_x) / cell_m)``; x east, y north, so row 0 is the southern edge. Roads are rasterised
by the exact distance to their centrelines (one Euclidean distance transform per road half-width, so a wide road
and a narrow one meeting at a junction both keep their true width), then painted with parking strips, shoulders,
lane markings, curbs, verges and sidewalks from each cell's lateral offset and arc length along its nearest road.
Parking lots are boxes merged into the same signed distance. Every cell then gets a material of the world's table
(``SurfaceParams``), which sets its intensity patches and its height roughness.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import distance_transform_edt

from sim import polyline
from sim.labels import ROAD_LABELS, Label
from sim.network import BAY_DEPTH_M, BAY_W_M, ParkingLot, RoadNetwork, RoadProfile
from sim.params import SurfaceParams
from sim.terrain import smooth_noise

MARK_HALF_W = 0.15  # slightly over half a 0.25 m cell: painted lines stay unbroken on the raster
DASH_ON_M, DASH_PERIOD_M = 3.0, 9.0


@dataclass
class Surface:
    """Ground rasters of one world (see the module docstring for the raster convention)."""

    origin_xy: tuple[float, float]
    cell_m: float
    labels: NDArray[np.uint8]
    height: NDArray[np.float32]
    intensity: NDArray[np.float32]
    margin: NDArray[np.float32]  # signed distance (m) to the nearest curb line: negative on the carriageway
    material: NDArray[np.uint8] | None = None  # index into ``material_names``
    material_names: tuple[str, ...] = ()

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
    edge: NDArray[np.int64]  # the road's profile: edge index, or len(edges) + k for the k-th turning bulb
    cap: NDArray[np.float64]  # 0 for a round end; +1 / -1 near a flat end facing along / against the tangent
    to_end: NDArray[np.float64]  # for a capped sample: how far along the road its flat end still is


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


def _centrelines(network: RoadNetwork, spacing: float, cap_reach_m: float) -> _Centrelines:
    flat = _flat_ends(network)
    parts: list[tuple[NDArray[np.float64], ...]] = []
    for k, edge in enumerate(network.edges):
        total = edge.length
        at = np.append(np.arange(0.0, total, spacing), total)
        pts = polyline.sample_at(edge.points, at)
        tan = polyline.tangents(pts)
        n = len(at)
        cap, to_end = np.zeros(n), np.zeros(n)
        # Not only the end sample: the distance transform may hand a cell just past the end to a sample a cell
        # or two before it (a diagonal road's last samples lie in neighbouring cells), and that one must cut the
        # road at the end too, or a round cap pokes out beyond the crossing road.
        if (k, edge.a) in flat:
            near = at < min(cap_reach_m, total / 2)
            near[0] = True
            cap[near], to_end[near] = -1.0, at[near]
        if (k, edge.b) in flat:
            near = at > max(total - cap_reach_m, total / 2)
            near[-1] = True
            cap[near], to_end[near] = 1.0, total - at[near]
        half_w = np.full(n, edge.profile.half_w)
        parts.append((pts[:, 0], pts[:, 1], tan[:, 0], tan[:, 1], at, half_w, np.full(n, k), cap, to_end))
    for j, (node, radius) in enumerate(network.bulbs.items()):
        x, y = network.nodes[node]
        bulb = (x, y, 1.0, 0.0, 0.0, radius, len(network.edges) + j, 0.0, 0.0)
        parts.append(tuple(np.array([v]) for v in bulb))
    cols = [np.concatenate([p[i] for p in parts]) for i in range(9)]
    return _Centrelines(
        cols[0], cols[1], cols[2], cols[3], cols[4], cols[5], cols[6].astype(np.int64), cols[7], cols[8]
    )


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
        along = cap * (dx * lines.tx[nearest].astype(np.float32) + dy * lines.ty[nearest].astype(np.float32))
        beyond = along - lines.to_end[nearest].astype(np.float32)
        square = beyond > 0  # past a square end: outside unless within the road's width and not past the end
        lateral = np.sqrt(np.maximum(dist2[square] - along[square] ** 2, 0.0))
        margin[square] = np.maximum(lateral - np.float32(hw), beyond[square])
        del dist2, cap, along, beyond, square, lateral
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
    outer_strip: NDArray[np.bool_],
    oneway: NDArray[np.bool_],
) -> NDArray[np.bool_]:
    """Painted cells, from the lateral offset ``v`` (m, left positive) and arc length ``s`` along the road.

    The edge line sits on the lane edge where a parking strip or a shoulder lies beyond it (``outer_strip``),
    otherwise 0.3 m inside the curb line.
    """
    av = np.abs(v)
    drive_hw = lanes * lane_w / 2
    edge_line = np.where(outer_strip, drive_hw, drive_hw - 0.3)
    paint = np.abs(av - edge_line) < MARK_HALF_W
    dashed = np.mod(s, DASH_PERIOD_M) < DASH_ON_M
    two_way = ~oneway
    paint |= two_way & (lanes == 2) & (av < MARK_HALF_W) & dashed
    paint |= two_way & (lanes == 3) & (np.abs(av - lane_w / 2) < MARK_HALF_W) & dashed
    paint |= two_way & (lanes == 4) & (av < MARK_HALF_W + 0.05)
    paint |= two_way & (lanes == 4) & (np.abs(av - lane_w) < MARK_HALF_W) & dashed
    if (oneway & (lanes >= 2)).any():
        # Dashed lines between the lanes of a one-way road.
        across = np.mod(v + drive_hw, lane_w)
        divider = np.minimum(across, lane_w - across) < MARK_HALF_W
        paint |= oneway & (lanes >= 2) & divider & (av < drive_hw - 0.5) & dashed
    return paint


def _lot_rasters(
    lots: list[ParkingLot], shape: tuple[int, int], origin: tuple[float, float], cell: float
) -> tuple[NDArray[np.float32], NDArray[np.int64], NDArray[np.bool_]]:
    """Signed distance to the nearest parking lot (negative inside; inf far from any), the index of that lot, and
    the cells of its bay lines."""
    dist = np.full(shape, np.inf, dtype=np.float32)
    which = np.full(shape, -1, dtype=np.int64)
    bays = np.zeros(shape, dtype=bool)
    for k, lot in enumerate(lots):
        reach = float(np.hypot(lot.half_len, lot.half_depth)) + 12.0  # the lot and the roadside round it
        cx, cy = lot.centre
        r0, r1 = max(int((cy - reach - origin[1]) / cell), 0), min(int((cy + reach - origin[1]) / cell) + 1, shape[0])
        c0, c1 = max(int((cx - reach - origin[0]) / cell), 0), min(int((cx + reach - origin[0]) / cell) + 1, shape[1])
        if r0 >= r1 or c0 >= c1:
            continue
        yy = (origin[1] + (np.arange(r0, r1) + 0.5) * cell - cy)[:, None]
        xx = (origin[0] + (np.arange(c0, c1) + 0.5) * cell - cx)[None, :]
        c, s = np.cos(lot.yaw), np.sin(lot.yaw)
        u, w = c * xx + s * yy, -s * xx + c * yy  # along the road, away from it
        qu, qw = np.abs(u) - lot.half_len, np.abs(w) - lot.half_depth
        sdf = np.hypot(np.maximum(qu, 0.0), np.maximum(qw, 0.0)) + np.minimum(np.maximum(qu, qw), 0.0)
        window = (slice(r0, r1), slice(c0, c1))
        nearer = sdf < dist[window]
        dist[window] = np.where(nearer, sdf, dist[window])
        which[window] = np.where(nearer, k, which[window])
        # Bay lines across each row: every BAY_W_M along the lot, BAY_DEPTH_M deep.
        along = np.mod(u + lot.half_len, BAY_W_M)
        line = (np.minimum(along, BAY_W_M - along) < MARK_HALF_W) & (np.abs(u) <= lot.half_len)
        far_row = (w > lot.half_depth - BAY_DEPTH_M) & (w < lot.half_depth)
        near_row = (w < -lot.half_depth + BAY_DEPTH_M) & (w > -lot.half_depth) if lot.rows > 1 else False
        bays[window] |= line & (far_row | near_row) & (sdf < 0)
    return dist, which, bays


def _material_ids(
    params: SurfaceParams, profiles: list[RoadProfile], lots: list[ParkingLot]
) -> tuple[dict[str, int], dict[str, NDArray[np.uint8]]]:
    """Material index by name, and per road profile (and per lot) the index of each of its surfaces."""
    index = {m.name: k for k, m in enumerate(params.materials)}
    for name in (params.ground, params.paint):
        if name not in index:
            raise KeyError(f"no material {name!r} in this world's table")

    def ids(names: list[str]) -> NDArray[np.uint8]:
        missing = sorted(set(names) - set(index))
        if missing:
            raise KeyError(f"no material {missing[0]!r} in this world's table")
        return np.array([index[n] for n in names], dtype=np.uint8)

    per = {
        "surface": ids([p.surface for p in profiles]),
        "parking": ids([p.parking_surface for p in profiles]),
        "sidewalk": ids([p.sidewalk_surface for p in profiles]),
        "verge": ids([p.verge if p.verge != "none" else params.ground for p in profiles]),
        "lot": ids([lot.surface for lot in lots]) if lots else np.zeros(0, dtype=np.uint8),
    }
    return index, per


def rasterise(
    network: RoadNetwork, size_m: float, cell_m: float, rng: np.random.Generator, params: SurfaceParams
) -> Surface:
    """The ground rasters of a ``size_m`` square world whose south-west corner is the origin."""
    n = int(np.ceil(size_m / cell_m))
    shape = (n, n)
    origin = (0.0, 0.0)
    lines = _centrelines(network, cell_m / 3, params.cap_reach_m)
    road_margin, owner = _nearest_road(lines, shape, origin, cell_m)

    # Per-cell attributes of the owning road: edges first, then one profile per turning bulb (no paint there).
    prof = [e.profile for e in network.edges] + [network.bulb_profile(node) for node in network.bulbs]
    idx = lines.edge[owner]
    on_edge = idx < len(network.edges)
    lanes = np.array([p.lanes for p in prof], dtype=np.int64)[idx]
    lane_w = np.array([p.lane_w for p in prof], dtype=np.float32)[idx]
    parking = np.array([p.parking for p in prof])[idx] & on_edge
    shoulder = np.array([p.shoulder_w > 0 and not p.parking for p in prof])[idx] & on_edge
    oneway = np.array([p.oneway for p in prof])[idx]
    marked = np.array([p.markings for p in prof])[idx] & on_edge
    sidewalk_w = np.array([p.sidewalk_w for p in prof], dtype=np.float32)[idx]
    roadside_w = np.array([p.roadside_w for p in prof], dtype=np.float32)[idx]
    verge_w = roadside_w - sidewalk_w
    curb = np.array([p.curb_height for p in prof])[idx]
    index, per = _material_ids(params, prof, network.lots)

    xc = (origin[0] + (np.arange(n) + 0.5) * cell_m).astype(np.float32)[None, :]
    yc = (origin[1] + (np.arange(n) + 0.5) * cell_m).astype(np.float32)[:, None]
    dx = xc - lines.x[owner].astype(np.float32)
    dy = yc - lines.y[owner].astype(np.float32)
    tx, ty = lines.tx[owner].astype(np.float32), lines.ty[owner].astype(np.float32)
    v = dx * -ty + dy * tx
    s = lines.s[owner].astype(np.float32) + dx * tx + dy * ty
    del dx, dy, tx, ty, owner

    carriageway = road_margin < 0
    margin = road_margin
    lot_cells = np.zeros(shape, dtype=bool)
    if network.lots:
        lot_dist, lot_of, bays = _lot_rasters(network.lots, shape, origin, cell_m)
        lot_cells = (lot_dist < 0) & ~carriageway
        margin = np.minimum(road_margin, lot_dist)
    road = margin < 0
    labels = np.full(shape, Label.TERRAIN, dtype=np.uint8)
    labels[(margin >= verge_w) & (margin < roadside_w)] = Label.SIDEWALK
    labels[road] = Label.ROAD
    labels[road & parking & (np.abs(v) > lanes * lane_w / 2)] = Label.PARKING
    labels[lot_cells] = Label.PARKING
    junction = _junction_mask(network, shape, origin, cell_m)
    paint = carriageway & marked & ~junction & _markings(v, s, lanes, lane_w, parking | shoulder, oneway)
    labels[paint] = Label.LANE_MARKING
    del v, s, lanes, lane_w, parking, shoulder, oneway, marked, junction, paint

    material = np.full(shape, index[params.ground], dtype=np.uint8)
    verge = (labels == Label.TERRAIN) & (margin >= 0) & (margin < verge_w)
    material[verge] = per["verge"][idx[verge]]
    for label, key in ((Label.SIDEWALK, "sidewalk"), (Label.ROAD, "surface"), (Label.PARKING, "parking")):
        where = labels == label
        material[where] = per[key][idx[where]]
    if network.lots:
        material[lot_cells] = per["lot"][lot_of[lot_cells]]
        labels[bays & lot_cells] = Label.LANE_MARKING
    material[labels == Label.LANE_MARKING] = index[params.paint]
    del idx

    # Height: a gentle undulation shared by everything, curbs, and a little relief off the road.
    base = params.hill_m * smooth_noise(rng, shape, cell_m, 220.0) + params.undulation_m * smooth_noise(
        rng, shape, cell_m, 70.0
    )
    if params.grade > 0:
        c, s_ = np.cos(params.grade_dir_rad), np.sin(params.grade_dir_rad)
        base = base + (params.grade * (c * (xc - size_m / 2) + s_ * (yc - size_m / 2))).astype(np.float32)
    bumps = params.relief_m * smooth_noise(rng, shape, cell_m, 30.0)
    ramp = np.clip((margin - roadside_w) / 3.0, 0.0, 1.0)
    height = base + np.where(road, 0.0, curb) + np.where(road, 0.0, bumps * ramp)
    del bumps, ramp, base, curb
    if params.cross_fall > 0:
        # Banking: the carriageway rises from its curb line towards the centreline. The signed distance to the
        # curb line is continuous across junctions, so the crown has no steps where one road meets another.
        height += np.where(carriageway, params.cross_fall * -road_margin, 0.0)
    # Surface roughness per cell (smooth asphalt, rougher grass): real ground is never a perfect plane, and a
    # perfect plane scanned by sensor-fixed rings gives scan matching a pull towards zero motion.
    roughness = np.array([m.roughness_m for m in params.materials])
    rough_sd = roughness[material].astype(np.float32)
    height += rough_sd * rng.standard_normal(shape, dtype=np.float32)

    intensity = np.empty(shape, dtype=np.float32)
    for k, mat in enumerate(params.materials):
        where = material == k
        patch = smooth_noise(rng, shape, cell_m, mat.wavelength_m)
        intensity[where] = mat.reflectivity + mat.spread * patch[where]
    np.clip(intensity, 0.02, 1.0, out=intensity)
    names = tuple(m.name for m in params.materials)
    return Surface(
        origin, cell_m, labels, height.astype(np.float32), intensity, margin.astype(np.float32), material, names
    )
