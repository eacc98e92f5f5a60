"""Ingestion end to end on real MCAP logs of a synthetic drive: poses, windows, road agreement, partial logs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from perception.grid import Channel, GridSpec
from perception.ingest import IngestConfig, ingest_log
from tests.perception.mcap_fixtures import truncate_file, write_pointcloud2_log

ROAD_HALF_WIDTH_M = 4.0
CURB_M = 0.15
SENSOR_HEIGHT_M = 1.7


def centre_y(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """The road's centre line: a gentle S-bend so yaw changes along the drive."""
    return 4.0 * np.sin(x / 25.0)


def is_road(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.bool_]:
    return np.abs(y - centre_y(x)) < ROAD_HALF_WIDTH_M


class Scene:
    """A street: asphalt between raised sidewalks, poles, parked cars and building walls (so ICP is constrained)."""

    def __init__(self, seed: int = 0, length_m: float = 120.0) -> None:
        rng = np.random.default_rng(seed)
        self.rng = np.random.default_rng(seed + 1)
        n_poles = int(length_m / 4)
        px = rng.uniform(-20, length_m + 20, n_poles)
        side = rng.choice([-1.0, 1.0], n_poles)
        self.poles = np.stack([px, centre_y(px) + side * rng.uniform(6, 12, n_poles)], axis=1)
        # Building walls: segments parallel-ish to the road with gaps, at 14-18 m lateral.
        walls = []
        x = -30.0
        while x < length_m + 30:
            w = rng.uniform(6, 14)
            for s in (-1.0, 1.0):
                if rng.random() < 0.8:
                    walls.append((x, x + w, s * rng.uniform(14, 18)))
            x += w + rng.uniform(1, 4)
        self.walls = walls
        cx = rng.uniform(0, length_m, int(length_m / 15))
        self.cars = np.stack([cx, centre_y(cx) + rng.choice([-1, 1], len(cx)) * 2.8], axis=1)

    def pose(self, x: float) -> NDArray[np.float64]:
        yaw = np.arctan2(4.0 / 25.0 * np.cos(x / 25.0), 1.0)
        pose = np.eye(4)
        c, s = np.cos(yaw), np.sin(yaw)
        pose[:2, :2] = [[c, -s], [s, c]]
        pose[:3, 3] = (x, float(centre_y(np.array([x]))[0]), SENSOR_HEIGHT_M)
        return pose

    def scan(self, pose: NDArray[np.float64], n_ground: int = 12000, labels: bool = True) -> dict[str, Any]:
        """World-consistent points around the sensor, returned in the sensor frame as PointCloud2 columns."""
        rng = self.rng
        ox, oy = pose[0, 3], pose[1, 3]
        r = np.sqrt(rng.uniform(2.5**2, 35.0**2, n_ground))
        a = rng.uniform(-np.pi, np.pi, n_ground)
        gx, gy = ox + r * np.cos(a), oy + r * np.sin(a)
        road = is_road(gx, gy)
        gz = np.where(road, 0.0, CURB_M)
        marking = road & (np.abs(gy - centre_y(gx)) < 0.15)
        g_label = np.where(marking, 60, np.where(road, 40, 48))
        g_int = np.where(marking, 0.85, np.where(road, 0.15, 0.35)) + rng.normal(0, 0.02, n_ground)
        parts = [(gx, gy, gz, g_int, g_label)]
        near = np.hypot(self.poles[:, 0] - ox, self.poles[:, 1] - oy) < 35
        for px, py in self.poles[near]:
            k = 40
            ang = rng.uniform(0, 2 * np.pi, k)
            parts.append((px + 0.15 * np.cos(ang), py + 0.15 * np.sin(ang), rng.uniform(CURB_M, 5, k),
                          np.full(k, 0.5), np.full(k, 80)))
        for x0, x1, lateral in self.walls:
            if x1 < ox - 35 or x0 > ox + 35:
                continue
            k = 400
            wx = rng.uniform(x0, x1, k)
            wy = centre_y(wx) + lateral
            keep = np.hypot(wx - ox, wy - oy) < 35
            parts.append((wx[keep], wy[keep], rng.uniform(CURB_M, 8, keep.sum()), np.full(keep.sum(), 0.4),
                          np.full(keep.sum(), 50)))
        near = np.hypot(self.cars[:, 0] - ox, self.cars[:, 1] - oy) < 35
        for cx, cy in self.cars[near]:
            k = 200
            parts.append((cx + rng.uniform(-2, 2, k), cy + rng.uniform(-0.9, 0.9, k), rng.uniform(0.3, 1.5, k),
                          np.full(k, 0.3), np.full(k, 10)))
        xs, ys, zs, it, lb = (np.concatenate([p[i] for p in parts]) for i in range(5))
        world = np.stack([xs, ys, zs, np.ones_like(xs)], axis=1)
        local = world @ np.linalg.inv(pose).T
        columns: dict[str, Any] = {
            "x": local[:, 0].astype(np.float32),
            "y": local[:, 1].astype(np.float32),
            "z": local[:, 2].astype(np.float32),
            "intensity": np.clip(it, 0, 1).astype(np.float32),
        }
        if labels:
            columns["label"] = lb.astype(np.uint32)
        return columns


def write_drive(path: Path, n_frames: int = 60, step_m: float = 1.0, labels: bool = True, seed: int = 0,
                n_ground: int = 12000) -> tuple[Path, Scene, list[NDArray[np.float64]]]:
    """A ROS 2 MCAP of a drive along the scene's road with ground-truth odometry."""
    scene = Scene(seed, length_m=n_frames * step_m)
    poses = [scene.pose(i * step_m) for i in range(n_frames)]
    clouds = [scene.scan(p, n_ground, labels) for p in poses]
    write_pointcloud2_log(path, clouds, hz=10.0, poses=poses)
    return path, scene, poses
