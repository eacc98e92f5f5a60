"""The perception settings carry IngestConfig's field names, so the ingestion config is built from them by name;
the documented YAML name ``perception.poses`` still reads as ``odometry``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from service.ingestion import get_ingest_config
from service.settings import load_settings


@pytest.mark.parametrize("key", ["odometry", "poses"])
def test_odometry_reads_under_its_name_and_the_documented_one(tmp_path: Path, key: str) -> None:
    config = tmp_path / "pwm.yaml"
    config.write_text(json.dumps({"data_dir": str(tmp_path), "perception": {key: "log", "max_ratio": 40.0}}))
    settings = load_settings(config)
    assert settings.perception.odometry == "log"
    ingest = get_ingest_config(settings)
    assert (ingest.odometry, ingest.max_ratio) == ("log", 40.0)


def test_every_perception_field_a_config_field_of_its_name_is_passed_through(tmp_path: Path) -> None:
    settings = load_settings(None, data_dir=tmp_path)
    ingest = get_ingest_config(settings)
    composed = {"grid_size", "extent_m", "road_labels", "dynamic_labels", "dropped_labels", "extrinsics"}
    for name, value in settings.perception.model_dump().items():
        if name not in composed:
            assert getattr(ingest, name) == value, name
