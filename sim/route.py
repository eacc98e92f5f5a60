"""Routes through the road network: a random drive in the right-hand lane, smoothed through junctions, with a
speed profile limited by curvature and by acceleration, and the pose at any time along it.

Every vehicle (the ego car and the traffic) drives one of these. At a dead end the route loops anticlockwise
round the turning bulb and comes back; elsewhere it never turns straight back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim import polyline
from sim.errors import SimError
from sim.network import RoadNetwork

F = NDArray[np.float64]
STEP_M = 0.5
SMOOTH_SIGMA_M = 4.0  # rounds junction corners into turns of roughly 6-10 m radius
LATERAL_ACCEL = 3.0  # m/s^2, what a calm driver accepts in a turn
ACCEL, DECEL = 1.5, 2.5  # m/s^2
MIN_SPEED = 0.5  # m/s: a route never stands still (time along it must keep moving)


@dataclass(frozen=True)
class Pose2D:
    x: float
    y: float
    yaw: float
    speed: float


@dataclass
class Route:
    """A drivable path (``STEP_M`` spacing), its headings, and the time at which each point is reached."""

    points: F
    heading: F  # unwrapped, radians
    time_s: F
    speed: F

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1])

    def poses(self, t: F) -> tuple[F, F, F, F]:
        """x, y, yaw, speed at times ``t`` (clamped to the route)."""
        x = np.interp(t, self.time_s, self.points[:, 0])
        y = np.interp(t, self.time_s, self.points[:, 1])
        yaw = np.interp(t, self.time_s, self.heading)
        v = np.interp(t, self.time_s, self.speed)
        return x, y, np.mod(yaw + np.pi, 2 * np.pi) - np.pi, v

    def pose(self, t: float) -> Pose2D:
        x, y, yaw, v = self.poses(np.array([t]))
        return Pose2D(float(x[0]), float(y[0]), float(yaw[0]), float(v[0]))

    def length_until(self, t: float) -> float:
        s = polyline.arc_length(self.points)
        return float(np.interp(t, self.time_s, s))


def _lane_path(network: RoadNetwork, edge: int, forward: bool) -> F:
    e = network.edges[edge]
    pts = e.points if forward else e.points[::-1]
    pts = polyline.resample(pts, 1.0)
    return polyline.offset(pts, -e.profile.lane_offset) if e.profile.lane_offset > 0 else pts


def _bulb_loop(centre: F, radius: float, arrive_from: F) -> F:
    """A full anticlockwise circle round a turning bulb, starting and ending where the road arrives."""
    start = float(np.arctan2(*(arrive_from - centre)[::-1]))
    angles = start + np.linspace(0.0, 2 * np.pi, max(int(2 * np.pi * radius / 1.0), 12))
    return centre + radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)


def random_walk(
    network: RoadNetwork, rng: np.random.Generator, length_m: float, start: tuple[int, bool] | None = None
) -> F:
    """A path of at least ``length_m`` metres in the right-hand lane, choosing turns at random."""
    incident = network.incident()
    if not network.edges:
        raise SimError("the road network has no roads")
    if start is None:
        two_way = [k for k, e in enumerate(network.edges) if not e.profile.oneway and e.length > 40]
        k0 = int(rng.choice(two_way)) if two_way else 0
        start = (k0, bool(rng.random() < 0.5))
    edge, forward = start
    parts: list[F] = []
    total = 0.0
    for _ in range(10_000):
        path = _lane_path(network, edge, forward)
        parts.append(path)
        total += polyline.length(path)
        if total >= length_m:
            break
        e = network.edges[edge]
        node = e.b if forward else e.a
        options = [(k, fwd) for k, fwd in incident[node] if k != edge]
        if not options:  # dead end: round the bulb and come back
            radius = network.bulbs.get(node, e.profile.half_w + 3.0) - e.profile.half_w * 0.6
            loop = _bulb_loop(network.nodes[node], max(radius, 3.0), path[-1])
            parts.append(loop)
            total += polyline.length(loop)
            forward = not forward
            continue
        edge, forward = options[int(rng.integers(len(options)))]
    return np.concatenate(parts)


def speed_profile(points: F, cruise: F, v_min: float, v_max: float, start_speed: float | None = None) -> F:
    """Speeds along ``points``: cruise speed, slowed for curvature, then limited by acceleration and braking.

    With ``start_speed`` the vehicle starts at that speed (pulling away from rest) and accelerates from there.
    """
    kappa = polyline.curvature(points)
    v = np.minimum(cruise, np.sqrt(LATERAL_ACCEL / np.maximum(kappa, 1e-6)))
    v = np.clip(v, v_min, v_max)
    if start_speed is not None:
        v[0] = max(start_speed, MIN_SPEED)
    ds = np.diff(polyline.arc_length(points))
    for i in range(1, len(v)):  # forward: cannot speed up faster than ACCEL
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * ACCEL * ds[i - 1]))
    for i in range(len(v) - 2, -1, -1):  # backward: must brake in time for what comes
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * DECEL * ds[i]))
    return np.maximum(v, MIN_SPEED)


def plan_route(
    network: RoadNetwork,
    rng: np.random.Generator,
    duration_s: float,
    v_min: float = 5.0,
    v_max: float = 15.0,
    start: tuple[int, bool] | None = None,
    start_speed: float | None = None,
) -> Route:
    """A route the vehicle can drive for at least ``duration_s`` seconds between ``v_min`` and ``v_max`` m/s
    (after pulling away from ``start_speed`` when given)."""
    raw = random_walk(network, rng, length_m=duration_s * v_max + 60.0, start=start)
    pts = polyline.smooth(raw, SMOOTH_SIGMA_M, STEP_M)
    s = polyline.arc_length(pts)
    # Cruise speed drifts slowly along the route (a new target about every 150 m).
    knots = np.arange(0.0, s[-1] + 150.0, 150.0)
    cruise = np.interp(s, knots, rng.uniform(max(v_min, 0.6 * v_max), v_max, len(knots)))
    speed = speed_profile(pts, cruise, v_min, v_max, start_speed)
    ds = np.diff(s)
    time_s = np.concatenate([[0.0], np.cumsum(ds / (0.5 * (speed[1:] + speed[:-1])))])
    tan = polyline.tangents(pts)
    heading = np.unwrap(np.arctan2(tan[:, 1], tan[:, 0]))
    return Route(pts, heading, time_s, speed)
