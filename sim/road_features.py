"""What a layout adds to its street lattice: X crossings pruned to T junctions, roundabouts, cul-de-sacs (some
forking as Y junctions) and parking lots, each only where it keeps clear of the other roads and leaves the network
drivable."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from sim import polyline
from sim.network import BAY_DEPTH_M, Island, ParkingLot, RoadEdge, RoadProfile
from sim.params import LayoutParams
from sim.road_builder import MARGIN_M, STEP_M, RoadBuilder, bent_road

SPUR_BEND = 0.12  # sideways pull of a cul-de-sac spur's midpoint, as a share of its length


def prune(b: RoadBuilder, rng: np.random.Generator, fraction: float, keep: set[int], directed: bool = False) -> None:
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


def _clearance_points(b: RoadBuilder, skip: int | None) -> tuple[cKDTree, NDArray[np.float64], NDArray[np.int64]]:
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


def _clearance_tree(b: RoadBuilder, skip: int) -> tuple[cKDTree, NDArray[np.float64]]:
    tree, widths, _ = _clearance_points(b, skip)
    return tree, widths


def _tangent_at(points: NDArray[np.float64], at: float) -> NDArray[np.float64]:
    s = polyline.arc_length(points)
    i = int(np.clip(np.searchsorted(s, at), 1, len(s) - 1))
    t = points[i] - points[i - 1]
    return np.asarray(t / np.linalg.norm(t), dtype=np.float64)


def add_cul_de_sacs(
    b: RoadBuilder,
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
        pts = bent_road(base, end, rng.uniform(-SPUR_BEND, SPUR_BEND))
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


def _add_roundabout(b: RoadBuilder, node: int, radius: float, ring: RoadProfile) -> bool:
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


def add_roundabouts(
    b: RoadBuilder, rng: np.random.Generator, interior: list[int], layout: LayoutParams, ring: RoadProfile
) -> None:
    """Roundabouts at a share of the inner crossings, at least 150 m apart."""
    rng.shuffle(interior)
    made: list[NDArray[np.float64]] = []
    for n in interior[: max(1, int(len(interior) * layout.roundabout_share))]:
        if any(np.linalg.norm(b.nodes[n] - c) < 150 for c in made):
            continue
        if _add_roundabout(b, n, float(rng.uniform(*layout.roundabout_r_m)), ring):
            made.append(b.nodes[n])


def _lot_fits(b: RoadBuilder, lot: ParkingLot, edge: int, size_m: float) -> bool:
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


def add_parking_lots(b: RoadBuilder, rng: np.random.Generator, count: int, size_m: float) -> None:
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
