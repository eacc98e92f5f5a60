"""KISS-ICP tracks a simulated drive: the scenes constrain scan matching (the 60 s figure is in bench_sim)."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim.log import SimConfig, simulate_log
from sim.tracking import track_log


@pytest.mark.slow
def test_kiss_icp_ends_within_1_5_percent_of_the_path(tmp_path: Path) -> None:
    path = tmp_path / "drive.mcap"
    summary = simulate_log(path, SimConfig(seed=7, world="suburban", duration_s=12.0, columns=1024, size_m=400.0))
    result = track_log(path)
    assert result.frames == summary.frames == 120
    assert result.path_length_m == pytest.approx(summary.path_length_m, rel=0.02)
    assert result.path_length_m > 80
    assert result.end_error_fraction < 0.015, result
