"""The truth attachment read back: the world's rasters and their transform, or None for a real drive."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap_ros2.writer import Writer

from perception.grid import Channel, GridSpec
from sim import messages
from sim.errors import SimError
from sim.log import SimConfig, SimSummary
from sim.truth import read_truth
from sim.world import generate_world


def test_truth_matches_the_world(small_log: tuple[Path, SimSummary], small_config: SimConfig) -> None:
    path, _ = small_log
    truth = read_truth(path)
    world = generate_world(small_config.world, small_config.seed, small_config.size_m, small_config.cell_m)
    assert truth is not None
    assert np.array_equal(truth.road, world.road_raster)
    assert np.array_equal(truth.intensity, world.intensity_raster)
    assert truth.origin_xy == world.raster_origin_xy and truth.cell_m == world.raster_cell_m
    assert truth.style == "grid" and truth.seed == small_config.seed
    grid = GridSpec(64, 40.0)
    pose = (150.0, 150.0, 0.7)
    expected = world.true_state(pose, grid)
    got = truth.true_road(pose, grid)
    for channel in (Channel.ROAD, Channel.INTENSITY, Channel.OBSERVED):
        assert np.array_equal(got[channel], expected[channel])


def test_a_log_without_truth_gives_none(tmp_path: Path) -> None:
    path = tmp_path / "real.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        schema = writer.register_msgdef(messages.POINTCLOUD2, messages.POINTCLOUD2_DEF)
        xyz = np.zeros((3, 3), dtype=np.float32)
        cloud = messages.pointcloud2(1, "lidar", xyz, np.zeros(3, np.float32), np.zeros(3, np.uint32))
        writer.write_message("/lidar/points", schema, cloud, log_time=1)
        writer.finish()
    assert read_truth(path) is None


def test_a_damaged_file_is_a_sim_error(tmp_path: Path) -> None:
    path = tmp_path / "junk.mcap"
    path.write_bytes(b"\x89MCAP0\r\n" + b"\x00garbage" * 10)
    with pytest.raises(SimError):
        read_truth(path)
    with pytest.raises(SimError):
        read_truth(tmp_path / "missing.mcap")
