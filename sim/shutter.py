"""A rolling-shutter sweep: a spinning lidar fires its columns one after another over the sweep period while the
car moves, and reports every point in the sensor frame of the instant it fired.

The turn is cast in ``SECTORS`` azimuth sectors, each from the sensor pose at the sector's middle time; every point
of a sector is then re-expressed in the sensor frame at its own column's time. The hit points are real surface
points, each seen from where the sensor was when it fired (to within a sector's occlusion pattern), so a sweep
read as one rigid cloud is smeared by the motion and a deskew that knows the per-point times undoes it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from sim.lidar import SENSOR_HEIGHT_M, LidarCaster, Scan
from sim.route import Route
from sim.scene import Boxes
from sim.world import World

SECTORS = 4

F = NDArray[np.float64]


def sensor_poses(
    route: Route, world: World, t: F, pitch: float, roll: float, height_m: float = SENSOR_HEIGHT_M
) -> tuple[F, F]:
    """Rotations (n, 3, 3) Rz(yaw) Ry(pitch) Rx(roll) and positions (n, 3) of the sensor at route times ``t``,
    mounted ``height_m`` above the ground."""
    x, y, yaw, _ = route.poses(t)
    z = world.ground_height(x, y).astype(np.float64) + height_m
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    tilt = np.array([[cp, sp * sr, sp * cr], [0.0, cr, -sr], [-sp, cp * sr, cp * cr]])  # Ry(pitch) Rx(roll)
    rz = np.zeros((len(t), 3, 3))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = cy, -sy, sy, cy, 1.0
    return rz @ tilt, np.stack([x, y, z], axis=1)


def rolling_scan(
    caster: LidarCaster,
    route: Route,
    world: World,
    start_s: float,
    period_s: float,
    rng: np.random.Generator,
    dynamic_at: Callable[[float, tuple[float, float]], Boxes | None],
    pitch: float,
    roll: float,
    height_m: float = SENSOR_HEIGHT_M,
) -> tuple[Scan, NDArray[np.float32]]:
    """One sweep starting at route time ``start_s`` and lasting ``period_s`` from a sensor ``height_m`` above the
    ground: the points, each in the sensor frame of its firing time, and those times in seconds since the sweep
    start."""
    xyz_parts: list[F] = []
    intensity_parts: list[NDArray[np.float32]] = []
    label_parts: list[NDArray[np.uint32]] = []
    time_parts: list[F] = []
    for k in range(SECTORS):
        t_mid = start_s + (k + 0.5) / SECTORS * period_s
        rot, pos = sensor_poses(route, world, np.array([t_mid]), pitch, roll, height_m)
        yaw = float(route.poses(np.array([t_mid]))[2][0])
        sensor = (float(pos[0, 0]), float(pos[0, 1]), float(pos[0, 2]))
        scan = caster.scan(sensor, yaw, rng, dynamic_at(t_mid, sensor[:2]), pitch, roll)
        if scan.azimuth is None:
            raise AssertionError("the caster reports firing azimuths")
        turn = np.mod(scan.azimuth, 2 * np.pi) / (2 * np.pi)  # share of the turn done when the column fired
        keep = (turn >= k / SECTORS) & (turn < (k + 1) / SECTORS)
        fired = turn[keep] * period_s
        world_xyz = scan.xyz[keep].astype(np.float64) @ rot[0].T + pos[0]
        # Into the sensor frame at each point's own firing time: p_sensor = R^T (p_world - position).
        rots, positions = sensor_poses(route, world, start_s + fired, pitch, roll, height_m)
        xyz_parts.append(np.einsum("nji,nj->ni", rots, world_xyz - positions))
        intensity_parts.append(scan.intensity[keep])
        label_parts.append(scan.label[keep])
        time_parts.append(fired)
    scan = Scan(
        np.concatenate(xyz_parts).astype(np.float32),
        np.concatenate(intensity_parts),
        np.concatenate(label_parts),
    )
    return scan, np.concatenate(time_parts).astype(np.float32)
