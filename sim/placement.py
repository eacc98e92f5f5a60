"""Where the 3-D objects of a world stand: buildings set back from the road, street lights, signs, trees,
hedges, fences and parked cars, placed along the road network and in its parking lots, and checked against the
ground rasters. How densely is ``SceneParams``.

Everything is derived from one random generator, so a world is the same for the same seed. Candidates are laid
out along every road side at once (vectorised); only buildings, which must not overlap each other, go through a
short sequential loop against a coarse occupancy raster.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim import polyline
from sim.labels import REFLECTIVITY, Label
from sim.network import BAY_DEPTH_M, BAY_W_M, PARKING_STRIP_M, RoadNetwork
from sim.params import SceneParams
from sim.scene import Scene, SceneBuilder
from sim.surface import Surface

F = NDArray[np.float64]


def _material(rng: np.random.Generator, label: int, count: int) -> F:
    refl = REFLECTIVITY[label]
    return np.clip(refl.mean + refl.spread * rng.standard_normal(count), 0.03, 1.0)


def _side_samples(network: RoadNetwork, spacing: float, rng: np.random.Generator) -> tuple[F, F, NDArray[np.int64]]:
    """Points every ~``spacing`` m along both sides of every road: centreline xy, outward unit normal, edge."""
    xy, normal, edges = [], [], []
    for k, edge in enumerate(network.edges):
        if edge.length < spacing:
            continue
        start = rng.uniform(0, spacing)
        at = np.arange(start, edge.length, spacing)
        pts = polyline.sample_at(edge.points, at)
        nrm = polyline.left_normals(polyline.resample(edge.points, 1.0))
        idx = np.clip(np.round(at).astype(np.int64), 0, len(nrm) - 1)
        for side in (1.0, -1.0):
            xy.append(pts)
            normal.append(side * nrm[idx])
            edges.append(np.full(len(at), k))
    if not xy:
        empty = np.zeros((0, 2))
        return empty, empty, np.zeros(0, dtype=np.int64)
    return np.concatenate(xy), np.concatenate(normal), np.concatenate(edges)


@dataclass(frozen=True)
class _Turnaround:
    """A turning circle (cul-de-sac bulb) or a roundabout: centre, outer curb radius, sidewalk width behind it."""

    centre: F
    curb_r: float
    walk: float


def _turnarounds(network: RoadNetwork) -> list[_Turnaround]:
    """Every bulb and roundabout of the network.

    Their surroundings need furniture of their own: road-side objects stop short of junctions and bulbs. Measured
    in a suburban cul-de-sac: about 21 objects stood within 40 m of the ego at the bulb, against about 60 on the
    street before it. (KISS-ICP lost track there mainly because the route itself had a cusp; see sim.route._join.)
    """
    out: list[_Turnaround] = []
    for node, radius in network.bulbs.items():
        walk = max((e.profile.roadside_w for e in network.edges if node in (e.a, e.b)), default=0.0)
        out.append(_Turnaround(network.nodes[node], radius, walk))
    for island in network.islands:
        ring = next((e.profile for e in network.edges if e.profile.oneway), None)
        ring_w = 2 * ring.half_w if ring is not None else 7.0
        walk = ring.roadside_w if ring is not None else 2.0
        out.append(_Turnaround(np.asarray(island.centre, dtype=np.float64), island.radius + ring_w, walk))
    return out


def _ring_samples(turnarounds: list[_Turnaround], spacing: float, rng: np.random.Generator) -> tuple[F, F, F, F]:
    """Points every ~``spacing`` m of arc around each turnaround's curb: centre xy, outward unit normal, curb
    radius and sidewalk width (shaped like ``_side_samples`` + ``_half_widths``, the centre standing in for the
    centreline and the curb radius for the half width)."""
    base, normal, radius, walk = [], [], [], []
    for t in turnarounds:
        count = max(int(2 * np.pi * (t.curb_r + t.walk + 5.0) / spacing), 4)
        angles = rng.uniform(0, 2 * np.pi) + np.arange(count) * 2 * np.pi / count
        base.append(np.repeat(t.centre[None, :], count, axis=0))
        normal.append(np.stack([np.cos(angles), np.sin(angles)], axis=1))
        radius.append(np.full(count, t.curb_r))
        walk.append(np.full(count, t.walk))
    if not base:
        empty = np.zeros((0, 2))
        return empty, empty, np.zeros(0), np.zeros(0)
    return np.concatenate(base), np.concatenate(normal), np.concatenate(radius), np.concatenate(walk)


def _add_turnaround_furniture(
    b: SceneBuilder, network: RoadNetwork, surface: Surface, rng: np.random.Generator, style: SceneParams
) -> None:
    """Street lights (or reflector posts where there is no sidewalk) and trees around bulbs and roundabouts."""
    turnarounds = _turnarounds(network)
    base, normal, radius, walk = _ring_samples(turnarounds, 14.0, rng)
    if len(base):
        lit = walk > 0
        xy = base + normal * np.where(lit, radius + 0.6, radius + 0.75)[:, None]
        ok = (surface.margin_at(xy[:, 0], xy[:, 1]) > 0.3) & _inside(surface, xy, 2.0)
        z = surface.height_at(xy[:, 0], xy[:, 1]).astype(np.float64)
        for (x, y), z0, has_light in zip(xy[ok], z[ok], lit[ok], strict=True):
            if has_light:
                b.cylinder(
                    float(x),
                    float(y),
                    0.12,
                    z0,
                    z0 + rng.uniform(5.0, 8.0),
                    Label.POLE,
                    float(_material(rng, Label.POLE, 1)[0]),
                )
            else:
                b.cylinder(float(x), float(y), 0.06, z0, z0 + 1.0, Label.POLE, float(rng.uniform(0.7, 0.95)))
    base, normal, radius, walk = _ring_samples(turnarounds, style.tree_spacing, rng)
    if len(base):
        xy = base + normal * (radius + walk + rng.uniform(1.5, 4.0, len(base)))[:, None]
        ok = (rng.random(len(xy)) < style.tree_chance) & (surface.margin_at(xy[:, 0], xy[:, 1]) > 0.8)
        ok &= _inside(surface, xy, 2.0)
        for x, y in xy[ok]:
            _add_tree(b, rng, float(x), float(y), float(surface.height_at(np.array([x]), np.array([y]))[0]), 1.0)


def _away_from_junctions(network: RoadNetwork, xy: F, extra: float) -> NDArray[np.bool_]:
    keep = np.ones(len(xy), dtype=bool)
    for node, radius in network.junction_radius().items():
        keep &= np.hypot(*(xy - network.nodes[node]).T) > radius + extra
    for node, radius in network.bulbs.items():
        keep &= np.hypot(*(xy - network.nodes[node]).T) > radius + extra
    return keep


def _inside(surface: Surface, xy: F, margin_m: float) -> NDArray[np.bool_]:
    size_x = surface.shape[1] * surface.cell_m
    size_y = surface.shape[0] * surface.cell_m
    ox, oy = surface.origin_xy
    return (
        (xy[:, 0] > ox + margin_m)
        & (xy[:, 0] < ox + size_x - margin_m)
        & (xy[:, 1] > oy + margin_m)
        & (xy[:, 1] < oy + size_y - margin_m)
    )


def _half_widths(network: RoadNetwork, edges: NDArray[np.int64]) -> tuple[F, F, F]:
    """Per side sample: half width to the curb line, half width of the lanes, and the roadside (verge plus
    sidewalk) beyond the curb line."""
    half_w = np.array([e.profile.half_w for e in network.edges])[edges]
    drive = np.array([e.profile.drive_half_w for e in network.edges])[edges]
    walk = np.array([e.profile.roadside_w for e in network.edges])[edges]
    return half_w, drive, walk


def _add_poles(
    b: SceneBuilder, network: RoadNetwork, surface: Surface, rng: np.random.Generator, spacing: float
) -> None:
    """Street lights on the sidewalk (or verge) 0.6 m behind the curb, some carrying a sign."""
    base, normal, edges = _side_samples(network, spacing, rng)
    if not len(base):
        return
    half_w, _, _ = _half_widths(network, edges)
    xy = base + normal * (half_w + 0.6)[:, None]
    ok = _away_from_junctions(network, xy, 1.0) & (surface.margin_at(xy[:, 0], xy[:, 1]) > 0.3)
    ok &= rng.random(len(xy)) < 0.85
    xy, normal = xy[ok], normal[ok]
    z = surface.height_at(xy[:, 0], xy[:, 1]).astype(np.float64)
    tops = rng.uniform(5.0, 8.0, len(xy))
    for (x, y), z0, top, refl in zip(xy, z, tops, _material(rng, Label.POLE, len(xy)), strict=True):
        b.cylinder(x, y, 0.12, z0, z0 + top, Label.POLE, refl)
    signs = rng.random(len(xy)) < 0.3
    for (x, y), (nx, ny), z0 in zip(xy[signs], normal[signs], z[signs], strict=True):
        yaw = float(np.arctan2(ny, nx))
        b.box(
            x - 0.1 * nx,
            y - 0.1 * ny,
            0.04,
            0.35,
            yaw,
            z0 + 2.2,
            z0 + 2.9,
            Label.TRAFFIC_SIGN,
            float(_material(rng, Label.TRAFFIC_SIGN, 1)[0]),
        )


def _add_tree(b: SceneBuilder, rng: np.random.Generator, x: float, y: float, z0: float, scale: float) -> None:
    trunk_h = rng.uniform(1.8, 3.0) * scale
    crown_r = rng.uniform(1.4, 3.0) * scale
    crown_h = crown_r * rng.uniform(0.8, 1.4)
    b.cylinder(
        x,
        y,
        rng.uniform(0.12, 0.3) * scale,
        z0,
        z0 + trunk_h + crown_h * 0.5,
        Label.TRUNK,
        float(_material(rng, Label.TRUNK, 1)[0]),
    )
    b.ellipsoid(
        x, y, z0 + trunk_h + crown_h, crown_r, crown_h, Label.VEGETATION, float(_material(rng, Label.VEGETATION, 1)[0])
    )


def _add_street_trees(
    b: SceneBuilder, network: RoadNetwork, surface: Surface, rng: np.random.Generator, style: SceneParams
) -> None:
    """Trees on wide sidewalks, or on the verge just behind a narrow one."""
    base, normal, edges = _side_samples(network, style.tree_spacing, rng)
    if not len(base):
        return
    half_w, _, walk = _half_widths(network, edges)
    behind = np.where(walk >= 3.0, walk - 1.0, walk + rng.uniform(1.5, 4.0, len(walk)))
    xy = base + normal * (half_w + behind)[:, None]
    ok = _away_from_junctions(network, xy, 2.0) & (rng.random(len(xy)) < style.tree_chance)
    ok &= surface.margin_at(xy[:, 0], xy[:, 1]) > 0.8
    for x, y in xy[ok]:
        _add_tree(b, rng, float(x), float(y), float(surface.height_at(np.array([x]), np.array([y]))[0]), 1.0)


def _add_parked_cars(
    b: SceneBuilder, network: RoadNetwork, surface: Surface, rng: np.random.Generator, chance: float
) -> None:
    """Cars in the parking strips, nose to tail with gaps."""
    base, normal, edges = _side_samples(network, 6.5, rng)
    if not len(base) or chance <= 0:
        return
    parking = np.array([e.profile.parking for e in network.edges])[edges]
    _, drive, _ = _half_widths(network, edges)
    xy = base + normal * (drive + PARKING_STRIP_M / 2)[:, None]
    ok = parking & _away_from_junctions(network, xy, 4.0) & (rng.random(len(xy)) < chance)
    rows, cols = surface.cell_index(xy[:, 0], xy[:, 1])
    ok &= surface.labels[rows, cols] == Label.PARKING
    for (x, y), (nx, ny) in zip(xy[ok], normal[ok], strict=True):
        add_car(
            b,
            rng,
            float(x),
            float(y),
            float(np.arctan2(nx, -ny)),
            float(surface.height_at(np.array([x]), np.array([y]))[0]),
            Label.CAR,
        )


def add_car(b: SceneBuilder, rng: np.random.Generator, x: float, y: float, yaw: float, z0: float, label: int) -> None:
    """A car as two boxes: the body (with ground clearance) and a narrower cabin."""
    length = rng.uniform(3.9, 4.8)
    width = rng.uniform(1.7, 1.9)
    refl = float(_material(rng, label, 1)[0])
    b.box(x, y, length / 2, width / 2, yaw, z0 + 0.25, z0 + 0.95, label, refl)
    b.box(
        x - 0.15 * length * np.cos(yaw),
        y - 0.15 * length * np.sin(yaw),
        length * 0.27,
        width * 0.45,
        yaw,
        z0 + 0.95,
        z0 + rng.uniform(1.4, 1.6),
        label,
        refl,
    )


def _footprint_points(cx: float, cy: float, hx: float, hy: float, yaw: float, step: float) -> F:
    u = np.linspace(-hx, hx, max(int(2 * hx / step), 1) + 1)
    v = np.linspace(-hy, hy, max(int(2 * hy / step), 1) + 1)
    uu, vv = (a.ravel() for a in np.meshgrid(u, v))
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([cx + c * uu - s * vv, cy + s * uu + c * vv], axis=1)


def _add_buildings(
    b: SceneBuilder, network: RoadNetwork, surface: Surface, rng: np.random.Generator, style: SceneParams
) -> None:
    """Blocks facing the road behind the sidewalk; each footprint must clear every road, sidewalk and building."""
    spacing = float(np.mean(style.building_spacing))
    base, normal, edges = _side_samples(network, spacing, rng)
    half_w, _, walk = _half_widths(network, edges)
    # Houses around cul-de-sacs and roundabouts too, facing the turning circle.
    ring_base, ring_normal, ring_r, ring_walk = _ring_samples(_turnarounds(network), spacing, rng)
    base, normal = np.concatenate([base, ring_base]), np.concatenate([normal, ring_normal])
    half_w, walk = np.concatenate([half_w, ring_r]), np.concatenate([walk, ring_walk])
    if not len(base):
        return
    occupied = np.zeros((surface.shape[0] // 4 + 1, surface.shape[1] // 4 + 1), dtype=bool)  # 1 m cells
    cell = surface.cell_m * 4
    refl_all = _material(rng, Label.BUILDING, len(base))
    for i in rng.permutation(len(base)):
        if rng.random() > style.building_chance:
            continue
        depth = rng.uniform(*style.building_depth)
        width = min(rng.uniform(*style.building_width), rng.uniform(*style.building_spacing) * 1.1)
        setback = rng.uniform(*style.building_setback)
        offset = half_w[i] + walk[i] + setback + depth / 2
        cx, cy = base[i] + normal[i] * offset
        yaw = float(np.arctan2(normal[i][1], normal[i][0]))
        pts = _footprint_points(float(cx), float(cy), depth / 2, width / 2, yaw, 1.0)
        if not _inside(surface, pts, 5.0).all():
            continue
        if (surface.margin_at(pts[:, 0], pts[:, 1]) < walk[i] + 0.4).any():
            continue
        r = np.floor((pts[:, 1] - surface.origin_xy[1]) / cell).astype(np.intp)
        c = np.floor((pts[:, 0] - surface.origin_xy[0]) / cell).astype(np.intp)
        if occupied[r, c].any():
            continue
        grown = _footprint_points(float(cx), float(cy), depth / 2 + 1.5, width / 2 + 1.5, yaw, 1.0)
        gr = np.clip(np.floor((grown[:, 1] - surface.origin_xy[1]) / cell).astype(np.intp), 0, occupied.shape[0] - 1)
        gc = np.clip(np.floor((grown[:, 0] - surface.origin_xy[0]) / cell).astype(np.intp), 0, occupied.shape[1] - 1)
        occupied[gr, gc] = True
        z0 = float(surface.height_at(pts[:, 0], pts[:, 1]).min()) - 0.1
        height = rng.uniform(*style.building_height)
        b.box(float(cx), float(cy), depth / 2, width / 2, yaw, z0, z0 + height, Label.BUILDING, float(refl_all[i]))
        if rng.random() < 0.35:  # an annex or a storey set back: breaks up flat facades
            b.box(
                float(cx),
                float(cy),
                depth * 0.3,
                width * 0.3,
                yaw,
                z0 + height,
                z0 + height + rng.uniform(2, 5),
                Label.BUILDING,
                float(refl_all[i]),
            )


def _add_rail_fence(b: SceneBuilder, rng: np.random.Generator, x: float, y: float, yaw: float, z0: float) -> None:
    """A 7.2 m post-and-rail fence segment across ``yaw`` (the road normal): posts every 2.4 m and two rails.

    The posts matter beyond looks: along an open rural road they are what pins scan matching down along the road.
    """
    refl = float(_material(rng, Label.FENCE, 1)[0])
    along = np.array([-np.sin(yaw), np.cos(yaw)])
    for k in (-1.5, -0.5, 0.5, 1.5):
        px, py = np.array([x, y]) + k * 2.4 * along
        b.cylinder(float(px), float(py), 0.07, z0, z0 + 1.25, Label.FENCE, refl)
    for rail_z in (0.45, 0.95):
        b.box(x, y, 0.03, 3.6, yaw, z0 + rail_z, z0 + rail_z + 0.12, Label.FENCE, refl)


def _add_delineators(b: SceneBuilder, network: RoadNetwork, surface: Surface, rng: np.random.Generator) -> None:
    """Reflector posts every 25 m on both verges of roads without sidewalks (rural roads and tracks)."""
    base, normal, edges = _side_samples(network, 25.0, rng)
    if not len(base):
        return
    half_w, _, _ = _half_widths(network, edges)
    no_sidewalk = np.array([e.profile.sidewalk_w == 0 for e in network.edges])[edges]
    xy = base + normal * (half_w + 0.75)[:, None]
    ok = no_sidewalk & _away_from_junctions(network, xy, 2.0) & (surface.margin_at(xy[:, 0], xy[:, 1]) > 0.3)
    z = surface.height_at(xy[ok, 0], xy[ok, 1]).astype(np.float64)
    for (x, y), z0 in zip(xy[ok], z, strict=True):
        b.cylinder(float(x), float(y), 0.06, float(z0), float(z0) + 1.0, Label.POLE, float(rng.uniform(0.7, 0.95)))


def _add_fences(
    b: SceneBuilder, network: RoadNetwork, surface: Surface, rng: np.random.Generator, chance: float
) -> None:
    """Fence or hedge runs behind the verge of some road sides, in segments with gaps."""
    base, normal, edges = _side_samples(network, 8.0, rng)
    if not len(base) or chance <= 0:
        return
    half_w, _, walk = _half_widths(network, edges)
    side_key = edges * 2 + (normal[:, 0] > 0)
    chosen = np.unique(side_key)
    keep_sides = chosen[rng.random(len(chosen)) < chance]
    xy = base + normal * (half_w + walk + 2.5)[:, None]
    ok = np.isin(side_key, keep_sides) & _away_from_junctions(network, xy, 3.0) & (rng.random(len(xy)) < 0.8)
    ok &= surface.margin_at(xy[:, 0], xy[:, 1]) > 1.5
    for (x, y), (nx, ny) in zip(xy[ok], normal[ok], strict=True):
        yaw = float(np.arctan2(ny, nx))
        z0 = float(surface.height_at(np.array([x]), np.array([y]))[0])
        if rng.random() < 0.5:
            _add_rail_fence(b, rng, float(x), float(y), yaw, z0)
        else:
            b.box(
                float(x),
                float(y),
                0.6,
                3.6,
                yaw,
                z0,
                z0 + rng.uniform(1.2, 2.2),
                Label.VEGETATION,
                float(_material(rng, Label.VEGETATION, 1)[0]),
            )


def _add_open_vegetation(
    b: SceneBuilder, surface: Surface, rng: np.random.Generator, per_ha: float, size_m: float
) -> None:
    """Bushes and trees scattered over open terrain (kept off roads and sidewalks)."""
    count = int(per_ha * size_m * size_m / 10_000)
    xy = rng.uniform(surface.origin_xy[0] + 5, surface.origin_xy[0] + size_m - 5, (count, 2))
    ok = surface.margin_at(xy[:, 0], xy[:, 1]) > 4.0
    for x, y in xy[ok]:
        z0 = float(surface.height_at(np.array([x]), np.array([y]))[0])
        if rng.random() < 0.5:
            _add_tree(b, rng, float(x), float(y), z0, rng.uniform(0.8, 1.4))
        else:
            r = rng.uniform(0.6, 1.6)
            b.ellipsoid(
                float(x),
                float(y),
                z0 + r * 0.6,
                r,
                r * 0.7,
                Label.VEGETATION,
                float(_material(rng, Label.VEGETATION, 1)[0]),
            )


def _add_lot_furniture(
    b: SceneBuilder, network: RoadNetwork, surface: Surface, rng: np.random.Generator, chance: float
) -> None:
    """Cars nose-in in a share ``chance`` of each parking lot's bays, and a light at each far corner."""
    for lot in network.lots:
        c, s = np.cos(lot.yaw), np.sin(lot.yaw)
        bays = int(2 * lot.half_len // BAY_W_M)
        u = -lot.half_len + (np.arange(bays) + 0.5) * BAY_W_M
        rows = [lot.half_depth - BAY_DEPTH_M / 2] + ([-lot.half_depth + BAY_DEPTH_M / 2] if lot.rows > 1 else [])
        for w in rows:
            taken = rng.random(bays) < chance
            for uk in u[taken]:
                x, y = lot.centre[0] + c * uk - s * w, lot.centre[1] + s * uk + c * w
                yaw = lot.yaw + np.pi / 2 + (np.pi if rng.random() < 0.5 else 0.0)
                z0 = float(surface.height_at(np.array([x]), np.array([y]))[0])
                add_car(b, rng, float(x), float(y), float(yaw), z0, Label.CAR)
        for side in (-1.0, 1.0):
            uk, w = side * (lot.half_len + 0.6), lot.half_depth + 0.6
            x, y = lot.centre[0] + c * uk - s * w, lot.centre[1] + s * uk + c * w
            if surface.margin_at(np.array([x]), np.array([y]))[0] <= 0.3:
                continue
            z0 = float(surface.height_at(np.array([x]), np.array([y]))[0])
            refl = float(_material(rng, Label.POLE, 1)[0])
            b.cylinder(float(x), float(y), 0.12, z0, z0 + rng.uniform(6.0, 9.0), Label.POLE, refl)


def furnish(
    network: RoadNetwork, surface: Surface, rng: np.random.Generator, size_m: float, style: SceneParams
) -> Scene:
    """All static objects of a world."""
    b = SceneBuilder()
    _add_buildings(b, network, surface, rng, style)
    _add_poles(b, network, surface, rng, style.pole_spacing)
    _add_street_trees(b, network, surface, rng, style)
    _add_parked_cars(b, network, surface, rng, style.parked_chance)
    _add_fences(b, network, surface, rng, style.fence_chance)
    _add_delineators(b, network, surface, rng)
    _add_turnaround_furniture(b, network, surface, rng, style)
    _add_open_vegetation(b, surface, rng, style.bush_per_ha, size_m)
    for island in network.islands:
        _add_tree(
            b,
            rng,
            island.centre[0],
            island.centre[1],
            float(surface.height_at(np.array([island.centre[0]]), np.array([island.centre[1]]))[0]),
            1.3,
        )
    if network.lots:  # last: the named styles have none, and their objects stay as they were
        _add_lot_furniture(b, network, surface, rng, style.parked_chance)
    return b.build()
