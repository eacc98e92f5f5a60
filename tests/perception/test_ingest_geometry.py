"""Ingestion's geometry: the defaults are the recipe's, and a log too short for one sample says so."""

from __future__ import annotations

from pathlib import Path

import pytest

from perception.geometry import DEFAULT_GEOMETRY, PAPER_GEOMETRY, SampleGeometry
from perception.grid import GridSpec
from perception.ingest import IngestConfig, ingest_log
from tests.perception.test_ingest import write_drive


def test_ingest_defaults_are_the_default_geometry() -> None:
    config = IngestConfig()
    assert config.grid == GridSpec(64, 48.0) == DEFAULT_GEOMETRY.grid
    assert (config.past_m, config.future_m) == (DEFAULT_GEOMETRY.past_m, DEFAULT_GEOMETRY.future_m) == (10.0, 25.0)
    assert config.min_path_m == 35.0
    assert PAPER_GEOMETRY.grid == GridSpec(256, 80.0) and PAPER_GEOMETRY.min_path_m == 160.0


def test_geometry_refuses_unsupported_grids_and_empty_windows() -> None:
    with pytest.raises(ValueError, match="grid size"):
        SampleGeometry(grid_size=100)
    with pytest.raises(ValueError, match="positive"):
        SampleGeometry(future_m=0.0)


def test_a_log_too_short_for_one_sample_is_reported_as_such(tmp_path: Path) -> None:
    path, _, _ = write_drive(tmp_path / "short.mcap", n_frames=30)  # about 29 m of path
    run = ingest_log(path, IngestConfig(grid=GridSpec(64, 80.0), odometry="log", past_m=20.0, future_m=20.0))
    assert list(run) == []
    report = run.report
    assert report.status == "too_short" and report.samples == 0
    assert report.min_path_m == 40.0 and 28.0 < report.path_length_m < 30.0
    assert report.error is not None and "40 m" in report.error and f"{report.path_length_m:.1f} m" in report.error


def test_the_default_geometry_makes_samples_from_the_same_short_log(tmp_path: Path) -> None:
    path, _, _ = write_drive(tmp_path / "short.mcap", n_frames=45)  # about 44 m: enough for 10 m + 25 m
    run = ingest_log(path, IngestConfig(odometry="log", stride_m=2.0))
    samples = list(run)
    assert run.report.status == "ok" and run.report.error is None
    assert len(samples) == run.report.samples >= 3
    assert samples[0].x_past.shape == (6, 64, 64)
