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

    def __init__(self, seed: int = 0, length_m: float = 120.0, ground_spacing_m: float = 0.5) -> None:
        rng = np.random.default_rng(seed)
        self.rng = np.random.default_rng(seed + 1)
        n_poles = int(length_m / 4)
        px = rng.uniform(-20, length_m + 20, n_poles)
        side = rng.choice([-1.0, 1.0], n_poles)
        self.poles = np.stack([px, centre_y(px) + side * rng.uniform(6, 12, n_poles)], axis=1)
        # Buildings: boxes beside the road with gaps between them; their corners pin ICP along the road.
        boxes = []
        x = -30.0
        while x < length_m + 30:
            w = rng.uniform(5, 12)
            for s in (-1.0, 1.0):
                if rng.random() < 0.8:
                    near = s * rng.uniform(11, 15)
                    boxes.append((x, x + w, near, near + s * rng.uniform(5, 10)))
            x += w + rng.uniform(2, 6)
        self.boxes = boxes
        cx = rng.uniform(0, length_m, int(length_m / 15))
        self.cars = np.stack([cx, centre_y(cx) + rng.choice([-1, 1], len(cx)) * 2.8], axis=1)
        self._world_points(length_m, ground_spacing_m)

    def pose(self, x: float) -> NDArray[np.float64]:
        yaw = np.arctan2(4.0 / 25.0 * np.cos(x / 25.0), 1.0)
        pose = np.eye(4)
        c, s = np.cos(yaw), np.sin(yaw)
        pose[:2, :2] = [[c, -s], [s, c]]
        pose[:3, 3] = (x, float(centre_y(np.array([x]))[0]), SENSOR_HEIGHT_M)
        return pose

    def _world_points(self, length_m: float, ground_spacing_m: float) -> None:
        """One fixed world cloud (x, y, z, intensity, label): every scan sees the same surfaces, as a lidar does."""
        rng = self.rng
        # Uniformly scattered, not a lattice: a lattice aliases ICP at multiples of its spacing.
        n = int((length_m + 90) * 90 / ground_spacing_m**2)
        gx = rng.uniform(-45, length_m + 45, n)
        gy = centre_y(gx) + rng.uniform(-45, 45, n)
        road = is_road(gx, gy)
        marking = road & (np.abs(gy - centre_y(gx)) < 0.15)
        parts = [(
            gx, gy, np.where(road, 0.0, CURB_M),
            np.where(marking, 0.85, np.where(road, 0.15, 0.35)) + rng.normal(0, 0.02, gx.size),
            np.where(marking, 60, np.where(road, 40, 48)),
        )]
        for px, py in self.poles:
            k = 60
            ang = rng.uniform(0, 2 * np.pi, k)
            parts.append((px + 0.3 * np.cos(ang), py + 0.3 * np.sin(ang), rng.uniform(CURB_M, 5, k),
                          np.full(k, 0.5), np.full(k, 80)))
        for x0, x1, y0, y1 in self.boxes:
            yc = float(centre_y(np.array([(x0 + x1) / 2]))[0])
            lo, hi = yc + min(y0, y1), yc + max(y0, y1)
            k = 150
            for fx, fy in (
                (rng.uniform(x0, x1, k), np.full(k, lo)),
                (rng.uniform(x0, x1, k), np.full(k, hi)),
                (np.full(k, x0), rng.uniform(lo, hi, k)),
                (np.full(k, x1), rng.uniform(lo, hi, k)),
            ):
                parts.append((fx, fy, rng.uniform(CURB_M, 8, k), np.full(k, 0.4), np.full(k, 50)))
        for cx, cy in self.cars:
            k = 200
            parts.append((cx + rng.uniform(-2, 2, k), cy + rng.uniform(-0.9, 0.9, k), rng.uniform(0.3, 1.5, k),
                          np.full(k, 0.3), np.full(k, 10)))
        self.points = np.stack([np.concatenate([p[i] for p in parts]) for i in range(3)], axis=1)
        self.intensity = np.clip(np.concatenate([p[3] for p in parts]), 0, 1).astype(np.float32)
        self.labels = np.concatenate([p[4] for p in parts]).astype(np.uint32)

    def scan(self, pose: NDArray[np.float64], labels: bool = True, max_range_m: float = 35.0) -> dict[str, Any]:
        """The world points within range of the sensor, in the sensor frame, as PointCloud2 columns."""
        d = np.hypot(self.points[:, 0] - pose[0, 3], self.points[:, 1] - pose[1, 3])
        near = d < max_range_m
        world = np.concatenate([self.points[near], np.ones((int(near.sum()), 1))], axis=1)
        local = world @ np.linalg.inv(pose).T
        columns: dict[str, Any] = {
            "x": local[:, 0].astype(np.float32),
            "y": local[:, 1].astype(np.float32),
            "z": local[:, 2].astype(np.float32),
            "intensity": self.intensity[near],
        }
        if labels:
            columns["label"] = self.labels[near]
        return columns


def write_drive(path: Path, n_frames: int = 60, step_m: float = 1.0, labels: bool = True, seed: int = 0,
                ground_spacing_m: float = 0.5) -> tuple[Path, Scene, list[NDArray[np.float64]]]:
    """A ROS 2 MCAP of a drive along the scene's road with ground-truth odometry."""
    scene = Scene(seed, length_m=n_frames * step_m, ground_spacing_m=ground_spacing_m)
    poses = [scene.pose(i * step_m) for i in range(n_frames)]
    clouds = [scene.scan(p, labels) for p in poses]
    write_pointcloud2_log(path, clouds, hz=10.0, poses=poses)
    return path, scene, poses
