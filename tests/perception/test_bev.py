"""BEV counts and states on hand-built points: exact Beta values, unseen 0.5, convention, intensity, path."""

from __future__ import annotations

import numpy as np
import pytest

from perception.bev import BevParams, ClassifiedPoints, Count, compose_state, paint_path, rasterise, squash_intensity
from perception.grid import UNSEEN_ROAD, Channel, GridSpec
from perception.labels import PointClass

GRID = GridSpec(256, 80.0)


def _points(xy: list[tuple[float, float]], z: float = -1.7) -> np.ndarray:
    return np.array([(x, y, z) for x, y in xy], dtype=np.float64)


def test_point_ten_metres_ahead_lands_32_cells_above_centre() -> None:
    pts = _points([(10.0 + 0.01, 0.01)])
    counts = rasterise(ClassifiedPoints(pts, np.array([PointClass.ROAD], np.uint8), np.array([True]), None), GRID)
    rows, cols = np.nonzero(counts[Count.ROAD])
    assert (int(rows[0]), int(cols[0])) == (128 - 32 - 1, 127)  # cell just above row 96; y slightly left
    pts = _points([(0.01, 10.0 + 0.01)])  # 10 m to the left lands 32 cells left of the centre
    counts = rasterise(ClassifiedPoints(pts, np.array([PointClass.ROAD], np.uint8), np.array([True]), None), GRID)
    rows, cols = np.nonzero(counts[Count.ROAD])
    assert (int(rows[0]), int(cols[0])) == (127, 128 - 32 - 1)


def test_beta_counts_exact_and_unseen_exactly_half() -> None:
    # Cell A: 3 road + 1 other + 1 car; cell B: 2 cars; everything else unseen.
    a, b = (5.1, 5.1), (-7.3, 2.2)
    pts = _points([a, a, a, a, a, b, b])
    classes = np.array([1, 1, 1, 2, 3, 3, 3], np.uint8)
    counts = rasterise(ClassifiedPoints(pts, classes, np.zeros(7, bool), None), GRID)
    state = compose_state(counts)
    ra, ca, _ = GRID.cells(pts[:1])
    rb, cb, _ = GRID.cells(pts[5:6])
    # By default vehicles hide the surface: no evidence either way (B stays exactly 0.5 but is observed).
    assert state[Channel.ROAD, ra[0], ca[0]] == pytest.approx((3 + 1) / (4 + 2))
    assert state[Channel.ROAD, rb[0], cb[0]] == 0.5
    assert state[Channel.DYNAMIC, ra[0], ca[0]] == pytest.approx(1 / 5)
    # The paper's convention: cars count as not road.
    paper = compose_state(counts, BevParams(vehicles_as_not_road=True))
    assert paper[Channel.ROAD, ra[0], ca[0]] == pytest.approx((3 + 1) / (5 + 2))
    assert paper[Channel.ROAD, rb[0], cb[0]] == pytest.approx((0 + 1) / (2 + 2))
    assert state[Channel.DYNAMIC, rb[0], cb[0]] == 1.0
    observed = state[Channel.OBSERVED] > 0.5
    assert observed.sum() == 2 and observed[ra[0], ca[0]] and observed[rb[0], cb[0]]
    assert np.all(state[Channel.ROAD][~observed] == UNSEEN_ROAD) and np.all(paper[Channel.ROAD][~observed] == 0.5)
    assert np.all(state[Channel.INTENSITY][~observed] == 0) and state.dtype == np.float32


def test_dropped_and_outside_points_are_ignored() -> None:
    pts = _points([(1.0, 1.0), (50.0, 0.0), (0.0, -45.0)])
    classes = np.array([PointClass.DROPPED, PointClass.ROAD, PointClass.ROAD], np.uint8)
    counts = rasterise(ClassifiedPoints(pts, classes, np.ones(3, bool), None), GRID)
    assert counts.sum() == 0


def test_intensity_mean_squash_and_std_of_road_points_only() -> None:
    params = BevParams()
    c = (3.0, -3.0)
    pts = _points([c, c, c])
    classes = np.array([1, 1, 2], np.uint8)
    intensity = np.array([0.2, 0.4, 0.99], np.float32)  # the not-road point's intensity is not counted
    state = compose_state(rasterise(ClassifiedPoints(pts, classes, np.zeros(3, bool), intensity), GRID), params)
    r, col, _ = GRID.cells(pts[:1])
    expected = float(squash_intensity(np.array([0.3]), params)[0])
    assert state[Channel.INTENSITY, r[0], col[0]] == pytest.approx(expected, rel=1e-5)
    assert state[Channel.INTENSITY_STD, r[0], col[0]] == pytest.approx(0.1, rel=1e-4)
    assert squash_intensity(np.array([0.9]), params)[0] == 1.0  # markings saturate


def test_elevation_is_mean_ground_height_mapped() -> None:
    c = (2.0, 2.0)
    pts = np.array([(*c, -1.0), (*c, -2.0), (*c, 3.0)])
    ground = np.array([True, True, False])
    state = compose_state(rasterise(ClassifiedPoints(pts, np.array([1, 1, 2], np.uint8), ground, None), GRID))
    r, col, _ = GRID.cells(pts[:1])
    assert state[Channel.ELEVATION, r[0], col[0]] == pytest.approx((-1.5 + 5) / 10)


def test_paint_path_marks_a_band_of_observed_road() -> None:
    state = compose_state(np.zeros((len(Count), 256, 256)))
    path = np.array([[-10.0, 0.0], [0.0, 0.0], [10.0, 0.0]])
    paint_path(state, path, GRID, 4)
    painted = state[Channel.ROAD] == 1.0
    assert np.array_equal(painted, state[Channel.OBSERVED] == 1.0)
    rows, cols = np.nonzero(painted)
    assert set(np.unique(cols)) == {126, 127, 128, 129}  # 4 cells wide around the centre column
    assert rows.min() <= 128 - 32 and rows.max() >= 128 + 31
