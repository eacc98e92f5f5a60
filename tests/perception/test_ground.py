"""Geometric road classifier on hand-built sweeps: road stops at curbs, walls and bright grass."""

from __future__ import annotations

import numpy as np

from perception.ground import GroundRules, classify_geometric
from perception.labels import PointClass


def _street(seed: int = 0, grass_right: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sensor at 1.7 m over asphalt |y| < 4; 0.15 m curbs to sidewalks; a wall at y = 10; truth per point."""
    rng = np.random.default_rng(seed)
    n = 30000
    x, y = rng.uniform(-30, 30, n), rng.uniform(-15, 15, n)
    road = np.abs(y) < 4
    z = np.where(road, -1.7, -1.55)
    intensity = np.where(road, 0.15, 0.3)
    if grass_right:
        grass = y < -4
        z = np.where(grass, -1.7, z)  # level with the road, but bright
        intensity = np.where(grass, 0.8, intensity)
    wall_n = 3000
    wx, wy, wz = rng.uniform(-30, 30, wall_n), np.full(wall_n, 10.0), rng.uniform(-1.5, 4, wall_n)
    pts = np.stack([np.r_[x, wx], np.r_[y, wy], np.r_[z, wz]], axis=1)
    return pts, np.r_[intensity, np.full(wall_n, 0.4)].astype(np.float32), np.r_[road, np.zeros(wall_n, bool)]


def test_road_grows_over_asphalt_and_stops_at_curbs_and_walls() -> None:
    pts, intensity, truth = _street()
    classes, ground = classify_geometric(pts, intensity)
    is_road = classes == PointClass.ROAD
    in_range = np.hypot(pts[:, 0], pts[:, 1]) <= GroundRules().max_range_m
    precision = np.mean(truth[is_road])
    recall = np.mean(is_road[truth & in_range])
    assert precision > 0.97 and recall > 0.85
    assert not is_road[-3000:].any()  # the wall
    assert ground[~truth[: len(truth)] & (pts[:, 2] < -1.5)].mean() > 0.8  # sidewalks are ground, not road


def test_bright_level_ground_is_not_road() -> None:
    pts, intensity, truth = _street(1, grass_right=True)
    classes, _ = classify_geometric(pts, intensity)
    grass = (pts[:, 1] < -4.5) & (pts[:, 2] < -1.6)
    assert np.mean(classes[grass] == PointClass.ROAD) < 0.05
    assert np.mean(classes[truth] == PointClass.ROAD) > 0.8


def test_empty_and_far_sweeps() -> None:
    classes, ground = classify_geometric(np.zeros((0, 3)), None)
    assert len(classes) == 0 and len(ground) == 0
    far = np.array([[100.0, 0.0, -1.7]])
    classes, _ = classify_geometric(far, None)
    assert classes.tolist() == [PointClass.DROPPED]
