"""Fixtures shared by the perception tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim.log import SimConfig, simulate_log


@pytest.fixture(scope="session")
def grid_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short simulated ROS 2 drive (4 s, 16 beams, one moving car, the grid world), simulated once for every test
    that re-records it another way (tf-mounted, ROS 1, bags, JSON) and compares. Read-only: tests write elsewhere."""
    path = tmp_path_factory.mktemp("grid-drive") / "drive.mcap"
    # The smallest world the simulator makes: a 4 s drive covers ~40 m of it, and raster time grows with the area.
    config = SimConfig(seed=5, world="grid", duration_s=4.0, beams=16, columns=720, moving_cars=1, size_m=200.0)
    simulate_log(path, config)
    return path
