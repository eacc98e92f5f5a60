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
SMOOTH_SIGMA_M = 1.5  # evens out the curvature where straight lanes meet the Hermite turns of ``_join``
SHARP_BEND = np.deg2rad(20.0)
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


def _bulb_turn(centre: F, radius: float, heading: F) -> F:
    """Half a circle anticlockwise round a turning bulb: in on the right of the centre (tangent ``heading``),
    out on the left (tangent ``-heading``), about every metre."""
    start = float(np.arctan2(heading[1], heading[0])) - np.pi / 2
    angles = start + np.linspace(0.0, np.pi, max(int(np.pi * radius / 1.0), 8))
    return centre + radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)


def _trim(path: F, start_m: float, end_m: float) -> F:
    """``path`` without its first ``start_m`` and last ``end_m`` metres (each at most a third of it)."""
    total = polyline.length(path)
    start_m, end_m = min(start_m, total / 3), min(end_m, total / 3)
    if start_m <= 0 and end_m <= 0:
        return path
    at = np.arange(start_m, total - end_m, 1.0)
    return polyline.sample_at(path, np.append(at, total - end_m))


def _direction(a: F, b: F) -> F:
    d = b - a
    return d / max(float(np.linalg.norm(d)), 1e-9)


def _signed_angle(a: F, b: F) -> float:
    return float(np.arctan2(a[0] * b[1] - a[1] * b[0], a[0] * b[0] + a[1] * b[1]))


def _hermite(p0: F, t0: F, p1: F, t1: F) -> F:
    """Interior points (about every metre) of the cubic Hermite curve from ``p0`` heading ``t0`` to ``p1``
    heading ``t1``: a turn with continuous heading, never a cusp."""
    chord = float(np.linalg.norm(p1 - p0))
    count = max(int(np.ceil(1.5 * chord)), 2)
    u = np.linspace(0.0, 1.0, count + 1)[1:-1, None]
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    return np.asarray(h00 * p0 + h10 * chord * t0 + h01 * p1 + h11 * chord * t1, dtype=np.float64)


def _join(parts: list[F], following: F, trim_end_m: float, trim_start_m: float) -> None:
    """Append ``following`` to ``parts`` through a smooth turn: the last part loses its final ``trim_end_m``,
    ``following`` its first ``trim_start_m``, and a Hermite curve bridges the gap.

    Lane paths meet at the junction node offset to their own right-hand lanes, so butting them together leaves a
    step (a right turn even doubles back on itself). Smoothing alone turned that into a cusp the ego spun through
    at over 300 degrees per second (measured), which no car does and which KISS-ICP cannot follow.
    """
    previous = _trim(parts[-1], 0.0, trim_end_m)
    following = _trim(following, trim_start_m, 0.0)
    parts[-1] = previous
    if len(previous) >= 2 and len(following) >= 2:
        t0, t1 = _direction(previous[-2], previous[-1]), _direction(following[0], following[1])
        parts.append(_hermite(previous[-1], t0, following[0], t1))
    parts.append(following)


def random_walk(
    network: RoadNetwork, rng: np.random.Generator, length_m: float, start: tuple[int, bool] | None = None
) -> F:
    """A path of at least ``length_m`` metres in the right-hand lane, choosing turns at random and turning
    smoothly through junctions (see ``_join``)."""
    incident = network.incident()
    if not network.edges:
        raise SimError("the road network has no roads")
    if start is None:
        two_way = [k for k, e in enumerate(network.edges) if not e.profile.oneway and e.length > 40]
        k0 = int(rng.choice(two_way)) if two_way else 0
        start = (k0, bool(rng.random() < 0.5))
    junctions = network.junction_radius()
    edge, forward = start
    parts: list[F] = [_lane_path(network, edge, forward)]
    for _ in range(10_000):
        if sum(polyline.length(p) for p in parts) >= length_m:
            break
        e = network.edges[edge]
        node = e.b if forward else e.a
        options = [(k, fwd) for k, fwd in incident[node] if k != edge]
        if not options:  # dead end: round the bulb and come back
            bulb_r = network.bulbs.get(node, e.profile.half_w + 3.0)
            radius = max(bulb_r - e.profile.half_w * 0.6, 3.0)
            arriving = parts[-1]
            turn = _bulb_turn(network.nodes[node], radius, _direction(arriving[-2], arriving[-1]))
            _join(parts, turn, trim_end_m=bulb_r, trim_start_m=0.0)
            forward = not forward
            _join(parts, _lane_path(network, edge, forward), trim_end_m=0.0, trim_start_m=bulb_r)
            continue
        edge, forward = options[int(rng.integers(len(options)))]
        following = _lane_path(network, edge, forward)
        arriving = parts[-1]
        bend = abs(_signed_angle(_direction(arriving[-2], arriving[-1]), _direction(following[0], following[1])))
        # A bend in the road (a degree-2 node) turns as wide as a junction does once it is sharp.
        trim = junctions.get(node, network.edges[edge].profile.half_w + 3.0 if bend > SHARP_BEND else 2.0)
        _join(parts, following, trim_end_m=trim, trim_start_m=trim)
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
