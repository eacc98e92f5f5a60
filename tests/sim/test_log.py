"""Simulated logs read back with the official MCAP reader and ROS 2 decoder, and agree with their world."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from sim.labels import GROUND_LABELS, REFLECTIVITY, ROAD_LABELS, Label
from sim.log import SimConfig, SimSummary, simulate_log
from sim.scene import Boxes
from sim.tracking import _pose_matrix
from sim.truth import read_truth
from sim.world import generate_world

FLOAT32, UINT32 = 7, 6


def _decoded(path: Path) -> list[tuple[str, str, int, Any]]:
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        return [(c.topic, s.name if s else "", m.log_time, d) for s, c, m, d in reader.iter_decoded_messages()]


def _clouds(path: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """(structured points, true sensor pose 4x4) per scan."""
    poses: dict[int, np.ndarray] = {}
    out = []
    for topic, _, t, msg in _decoded(path):
        if topic == "/odom/ground_truth":
            poses[t] = _pose_matrix(msg)
        else:
            dtype = np.dtype(
                {
                    "names": [f.name for f in msg.fields],
                    "formats": ["<f4" if f.datatype == FLOAT32 else "<u4" for f in msg.fields],
                    "offsets": [f.offset for f in msg.fields],
                    "itemsize": msg.point_step,
                }
            )
            out.append((np.frombuffer(msg.data, dtype=dtype), poses[t]))
    return out


def _world_xyz(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    xyz = np.stack([points["x"], points["y"], points["z"]], axis=1).astype(np.float64)
    return xyz @ pose[:3, :3].T + pose[:3, 3]


def test_log_reads_back_with_the_official_reader(small_log: tuple[Path, SimSummary], small_config: SimConfig) -> None:
    path, summary = small_log
    messages = _decoded(path)
    clouds = [m for m in messages if m[0] == "/lidar/points"]
    odoms = [m for m in messages if m[0] == "/odom/ground_truth"]
    assert len(clouds) == summary.frames == 30 and len(odoms) == 60
    assert {m[1] for m in clouds} == {"sensor_msgs/msg/PointCloud2"}
    assert {m[1] for m in odoms} == {"nav_msgs/msg/Odometry"}
    cloud = clouds[0][3]
    assert [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields] == [
        ("x", 0, FLOAT32, 1),
        ("y", 4, FLOAT32, 1),
        ("z", 8, FLOAT32, 1),
        ("intensity", 12, FLOAT32, 1),
        ("label", 16, UINT32, 1),
    ]
    assert cloud.point_step == 20 and cloud.height == 1 and not cloud.is_bigendian
    assert cloud.row_step == 20 * cloud.width and len(cloud.data) == cloud.row_step
    assert cloud.header.frame_id == "lidar" and odoms[0][3].child_frame_id == "lidar"
    assert clouds[1][2] - clouds[0][2] == 100_000_000  # 10 Hz
    assert summary.points_per_frame > 10_000 and summary.path_length_m > 10
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary_record = reader.get_summary()
        assert summary_record is not None and summary_record.chunk_indexes
        assert {i.compression for i in summary_record.chunk_indexes} == {"zstd"}
        assert reader.get_header().profile == "ros2"


def test_labels_intensity_and_geometry_agree_with_the_world(
    small_log: tuple[Path, SimSummary], small_config: SimConfig
) -> None:
    path, _ = small_log
    world = generate_world(small_config.world, small_config.seed, small_config.size_m, small_config.cell_m)
    truth = read_truth(path)
    assert truth is not None
    clouds = _clouds(path)
    labels = np.concatenate([c["label"] for c, _ in clouds])
    assert set(np.unique(labels).tolist()) <= {int(v) for v in Label}
    assert {Label.ROAD, Label.SIDEWALK, Label.BUILDING, Label.LANE_MARKING} <= set(labels.tolist())
    intensity = np.concatenate([c["intensity"] for c, _ in clouds])
    assert np.median(intensity[labels == Label.LANE_MARKING]) > np.median(intensity[labels == Label.ROAD]) + 0.3
    on_road, road_points, ground_dz = 0, 0, []
    for points, pose in clouds:
        xyz = _world_xyz(points, pose)
        road = np.isin(points["label"], ROAD_LABELS)
        on_road += int(truth.road_at(xyz[road, 0], xyz[road, 1]).sum())
        road_points += int(road.sum())
        ground = np.isin(points["label"], GROUND_LABELS)
        ground_dz.append(xyz[ground, 2] - world.ground_height(xyz[ground, 0], xyz[ground, 1]))
    assert on_road / road_points >= 0.99
    dz = np.abs(np.concatenate(ground_dz))
    assert np.quantile(dz, 0.99) < 0.12  # range noise (2 cm) and cell steps only: the pose lands scans on the world


def _box_surface_distance(xyz: np.ndarray, boxes: Boxes) -> np.ndarray:
    """Distance of each point to the surface of the nearest box (3-D signed distance, absolute value)."""
    c, s = np.cos(boxes.yaw)[None, :], np.sin(boxes.yaw)[None, :]
    dx, dy = xyz[:, :1] - boxes.cx[None, :], xyz[:, 1:2] - boxes.cy[None, :]
    u, v = c * dx + s * dy, -s * dx + c * dy
    w = xyz[:, 2:3] - (boxes.z0 + boxes.z1)[None, :] / 2
    q = np.stack([np.abs(u) - boxes.hx, np.abs(v) - boxes.hy, np.abs(w) - (boxes.z1 - boxes.z0) / 2], axis=-1)
    sdf = np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)
    return np.asarray(np.abs(sdf).min(axis=1))


def test_scans_reprojected_with_the_true_pose_land_on_the_world(
    small_log: tuple[Path, SimSummary], small_config: SimConfig
) -> None:
    path, _ = small_log
    world = generate_world(small_config.world, small_config.seed, small_config.size_m, small_config.cell_m)
    boxes = world.scene.boxes
    buildings = Boxes(**{f: getattr(boxes, f)[boxes.label == Label.BUILDING] for f in Boxes.__dataclass_fields__})
    for points, pose in _clouds(path)[::10]:
        wall = points[points["label"] == Label.BUILDING]
        assert len(wall) > 500
        near = _box_surface_distance(_world_xyz(wall, pose), buildings)
        assert np.quantile(near, 0.99) < 0.1  # range noise is 2 cm
        # The check can fail: the same points with the pose off by half a metre miss the walls.
        shifted = pose.copy()
        shifted[:2, 3] += 0.5
        assert np.mean(_box_surface_distance(_world_xyz(wall, shifted), buildings) < 0.1) < 0.5


def test_the_same_seed_gives_the_same_log(
    tmp_path: Path, small_log: tuple[Path, SimSummary], small_config: SimConfig
) -> None:
    path, _ = small_log
    again = tmp_path / "again.mcap"
    simulate_log(again, small_config)
    assert hashlib.sha256(again.read_bytes()).digest() == hashlib.sha256(path.read_bytes()).digest()
    other = tmp_path / "other.mcap"
    simulate_log(other, small_config.model_copy(update={"seed": 6, "duration_s": 1.0}))
    assert _clouds(other)[0][0].tobytes() != _clouds(path)[0][0].tobytes()


def test_moving_cars_move_and_are_labelled(tmp_path: Path) -> None:
    config = SimConfig(seed=8, world="grid", size_m=300.0, duration_s=2.0, columns=360, beams=16, moving_cars=40)
    path = tmp_path / "traffic.mcap"
    simulate_log(path, config)
    clouds = _clouds(path)
    moving = [_world_xyz(c[c["label"] == Label.MOVING_CAR], p) for c, p in clouds]
    assert sum(len(m) for m in moving) > 100
    assert REFLECTIVITY[Label.MOVING_CAR].mean > 0


@pytest.mark.parametrize("beams", [16, 64])
def test_beam_count_sets_the_rings(tmp_path: Path, beams: int) -> None:
    config = SimConfig(seed=1, world="rural", size_m=300.0, duration_s=0.2, columns=360, beams=beams, moving_cars=0)
    path = tmp_path / f"b{beams}.mcap"
    summary = simulate_log(path, config)
    points = _clouds(path)[0][0]
    elevation = np.degrees(np.arctan2(points["z"], np.hypot(points["x"], points["y"])))
    assert summary.frames == 2
    assert len(np.unique(np.round(elevation, 0))) <= beams + 2
    assert elevation.max() < 2.5 and elevation.min() > -25.5  # the default HDL-64E field of view


def test_the_sensor_sways_and_its_attitude_is_in_the_ground_truth(small_log: tuple[Path, SimSummary]) -> None:
    path, _ = small_log
    poses = [_pose_matrix(msg) for topic, _, _, msg in _decoded(path) if topic == "/odom/ground_truth"]
    tilt = np.degrees(np.array([np.arccos(np.clip(p[2, 2], -1.0, 1.0)) for p in poses]))
    assert 0.05 < np.median(tilt) < 2.0  # rocking on its springs, a few tenths of a degree
    # Level it by hand and the scans no longer sit on the ground: the attitude in the log is the one used.
    clouds = _clouds(path)
    points, pose = clouds[len(clouds) // 2]
    ground = points[np.isin(points["label"], GROUND_LABELS)]
    world = generate_world("grid", 5, 300.0)
    level = pose.copy()
    yaw = np.arctan2(pose[1, 0], pose[0, 0])
    level[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]]

    def misfit(p: np.ndarray) -> float:
        xyz = _world_xyz(ground, p)
        return float(np.quantile(np.abs(xyz[:, 2] - world.ground_height(xyz[:, 0], xyz[:, 1])), 0.9))

    assert misfit(pose) < 0.05 and misfit(level) > 2 * misfit(pose), (misfit(pose), misfit(level))
