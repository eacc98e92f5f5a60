"""Shared simulated logs for the sim tests: small worlds, short drives, so the whole folder stays fast."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim.log import SimConfig, SimSummary, simulate_log

SMALL = {"size_m": 300.0, "duration_s": 3.0, "columns": 720, "moving_cars": 6}


@pytest.fixture(scope="session")
def small_config() -> SimConfig:
    return SimConfig(seed=5, world="grid", beams=32, **SMALL)


@pytest.fixture(scope="session")
def small_log(tmp_path_factory: pytest.TempPathFactory, small_config: SimConfig) -> tuple[Path, SimSummary]:
    path = tmp_path_factory.mktemp("sim") / "small.mcap"
    return path, simulate_log(path, small_config)
