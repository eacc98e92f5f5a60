"""World-frame accumulation: crops agree with direct ego-frame rasterisation; windows add and subtract exactly."""

from __future__ import annotations

import numpy as np
import pytest

from perception.accumulate import WindowSum, frame_counts, world_cell_m
from perception.bev import ClassifiedPoints, Count, compose_state, rasterise
from perception.grid import Channel, GridSpec

GRID = GridSpec(64, 80.0)


def _cloud(seed: int, n: int = 4000) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    pts = np.stack([rng.uniform(-45, 45, n), rng.uniform(-45, 45, n), rng.uniform(-2, 1, n)], axis=1)
    classes = rng.integers(1, 4, n).astype(np.uint8)
    return pts, classes, rng.random(n) < 0.5, rng.random(n).astype(np.float32)


def _transform(xy_yaw: tuple[float, float, float]) -> np.ndarray:
    x, y, yaw = xy_yaw
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    pose[:2, 3] = (x, y)
    return pose


@pytest.mark.parametrize("pose", [(0.0, 0.0, 0.0), (1234.5, -987.25, 0.0), (10.0, 5.0, np.pi / 2)])
def test_crop_conserves_counts_and_matches_direct_rasterisation(pose: tuple[float, float, float]) -> None:
    pts, classes, ground, intensity = _cloud(0, n=60000)
    world = pts @ _transform(pose)[:3, :3].T + _transform(pose)[:3, 3]
    window = WindowSum(world_cell_m(GRID))
    window.sync([0], {0: frame_counts(ClassifiedPoints(world, classes, ground, intensity), world_cell_m(GRID))})
    cropped = window.crop(pose, 0.0, GRID)
    direct = rasterise(ClassifiedPoints(pts, classes, ground, intensity), GRID)
    # Points inside the square: the same totals per class (cells can differ only at fine-cell boundaries).
    for plane in (Count.ROAD, Count.OTHER, Count.DYNAMIC):
        assert cropped[plane].sum() == pytest.approx(direct[plane].sum(), abs=0.02 * direct[plane].sum())
    total_c = cropped[: Count.INTENSITY_N].sum(axis=0)
    total_d = direct[: Count.INTENSITY_N].sum(axis=0)
    assert np.mean((total_c > 0) == (total_d > 0)) > 0.99
    # Per cell, fine cells move at most across one boundary: the count fields correlate strongly.
    assert np.corrcoef(cropped[Count.ROAD].ravel(), direct[Count.ROAD].ravel())[0, 1] > 0.6


def test_window_subtracts_frames_exactly() -> None:
    cell = world_cell_m(GRID)
    frames = {}
    for i in range(3):
        pts, classes, ground, intensity = _cloud(i)
        frames[i] = frame_counts(ClassifiedPoints(pts + [i * 5.0, 0, 0], classes, ground, intensity), cell)
    window, fresh = WindowSum(cell), WindowSum(cell)
    window.sync([0, 1], frames)
    window.sync([1, 2], frames)
    fresh.sync([1, 2], frames)
    a, b = window.crop((5.0, 0.0, 0.3), 0.0, GRID), fresh.crop((5.0, 0.0, 0.3), 0.0, GRID)
    assert np.allclose(a, b, atol=1e-6)
    assert window.members == {1, 2}
    window.sync([], frames)
    assert window.crop((0.0, 0.0, 0.0), 0.0, GRID).sum() == 0.0


def test_crop_heights_are_relative_to_the_ego() -> None:
    cell = world_cell_m(GRID)
    pts = np.array([[3.0, 3.0, 101.0], [3.0, 3.0, 101.0]])
    window = WindowSum(cell)
    window.sync(
        [0], {0: frame_counts(ClassifiedPoints(pts, np.array([1, 1], np.uint8), np.array([True, True]), None), cell)}
    )
    state = compose_state(window.crop((0.0, 0.0, 0.0), 102.0, GRID))
    assert state[Channel.ELEVATION].max() == pytest.approx((-1.0 + 5) / 10)
