"""Sweep feature grids for the learned road labeller, on hand-built sweeps: cells, targets and the way cell
decisions become point classes."""

from __future__ import annotations

import numpy as np

from perception.labels import PointClass
from perception.road_features import FEATURES, FeatureSpec, point_classes, road_targets, sweep_cells
from perception.sweeps import PathMemory


def _street(n: int = 20000, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Asphalt |y| < 4 at -1.7 m, 0.15 m curbs up to sidewalks; truth per point."""
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(-30, 30, n), rng.uniform(-15, 15, n)
    road = np.abs(y) < 4
    z = np.where(road, -1.7, -1.55)
    intensity = np.where(road, 0.1, 0.35).astype(np.float32)
    return np.stack([x, y, z], axis=1), intensity, road


def test_feature_grid_shape_and_channels_describe_the_street() -> None:
    pts, intensity, _ = _street()
    spec = FeatureSpec(cell_m=0.5, range_m=20.0)
    cells = sweep_cells(pts, intensity, None, spec)
    assert cells.features.shape == (len(FEATURES), 80, 80)
    f = {name: cells.features[i] for i, name in enumerate(FEATURES)}
    half = 40
    road_cell, walk_cell = (half + 10, half + 2), (half + 10, half + 14)  # x = 5 m; y = 1 m and 7 m
    assert f["occupied"][road_cell] == 1 and f["occupied"][walk_cell] == 1
    assert abs(f["ground_height"][road_cell]) < 0.02  # the road is the local ground level
    assert abs(f["ground_height"][walk_cell] - 0.15) < 0.02  # the sidewalk one curb above it
    assert abs(f["intensity"][road_cell] - 0.1) < 1e-3 and abs(f["intensity"][walk_cell] - 0.35) < 1e-3
    assert f["forward"][road_cell] > 0 and abs(f["lateral"][road_cell] - 1.25 / 20.0) < 1e-6
    assert f["path_distance"][half, half] == 0 and f["path_distance"][road_cell] > 0
    beyond = np.hypot(pts[:, 0], pts[:, 1]) > spec.range_m
    assert (cells.cell[beyond] == -1).all() and (cells.cell[~beyond] >= 0).all()


def test_road_targets_follow_the_majority_of_labelled_ground_points() -> None:
    pts, intensity, road = _street()
    cells = sweep_cells(pts, intensity, None, FeatureSpec(range_m=20.0))
    classes = np.where(road, PointClass.ROAD, PointClass.OTHER).astype(np.uint8)
    target, mask = road_targets(cells, classes)
    half = 40
    assert target[half + 10, half + 2] == 1 and target[half + 10, half + 14] == 0
    assert mask[half + 10, half + 2] and not mask[0, 0]  # corner cells lie beyond range: no labels there
    dropped = np.full(len(pts), PointClass.DROPPED, dtype=np.uint8)
    assert not road_targets(cells, dropped)[1].any()  # dropped points label nothing


def test_point_classes_mark_only_band_points_of_road_cells_as_road() -> None:
    pts = np.array([[5.0, 1.0, -1.7], [5.1, 1.1, -1.0], [5.0, 7.0, -1.55], [30.0, 0.0, -1.7]])
    cells = sweep_cells(pts, None, None, FeatureSpec(range_m=20.0))
    road_cells = np.zeros((80, 80), dtype=bool)
    road_cells[50, 42] = True  # the cell of the first two points
    classes, _ = point_classes(cells, road_cells, len(pts))
    assert classes.tolist() == [PointClass.ROAD, PointClass.OTHER, PointClass.OTHER, PointClass.DROPPED]


def test_path_memory_keeps_the_recent_path_in_the_sensor_frame() -> None:
    memory = PathMemory(path_m=5.0)
    for x in np.arange(0.0, 20.0, 1.0):
        pose = np.eye(4)
        pose[0, 3] = x
        memory.add(pose)
    pose = np.eye(4)
    pose[0, 3] = 19.0
    c, s = np.cos(np.pi / 2), np.sin(np.pi / 2)
    pose[:2, :2] = [[c, -s], [s, c]]  # now heading world +y, so the path (along world x) lies to its left
    local = memory.in_frame(pose)
    assert len(local) <= 7  # about 5 m of 1 m steps
    np.testing.assert_allclose(local[-1], [0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(local[-2], [0.0, 1.0], atol=1e-9)  # one metre back along world x: sensor +y


def test_without_the_geometric_vote_only_that_channel_changes() -> None:
    pts, intensity, _ = _street()
    spec = FeatureSpec(range_m=20.0)
    full = sweep_cells(pts, intensity, None, spec)
    lean = sweep_cells(pts, intensity, None, spec, geometric=False)
    vote = FEATURES.index("geometric_road")
    assert full.features[vote].max() > 0 and not lean.features[vote].any()
    others = [i for i in range(len(FEATURES)) if i != vote]
    assert np.array_equal(full.features[others], lean.features[others])
    assert np.array_equal(full.cell, lean.cell) and np.array_equal(full.in_band, lean.in_band)
    assert np.array_equal(full.flat, lean.flat)
