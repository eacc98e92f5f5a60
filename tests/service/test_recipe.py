"""One training recipe: the settings, ingestion and the benchmark share its defaults; every service run's
TrainConfig comes from it; a geometry mismatch is a typed error; a too-short log says so through the CLI."""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest

from cli import main
from perception.geometry import DEFAULT_GEOMETRY, SampleGeometry
from perception.ingest import IngestConfig
from replay.buffer import ReplayBuffer
from service.ingestion import get_ingest_config, ingest_into_buffer
from service.settings import Settings, load_settings
from service.training import augmentation, build_train_config, check_buffer_geometry, get_train_recipe
from tests.perception.test_ingest import write_drive
from worldmodel.errors import GeometryMismatchError
from worldmodel.presets import get_preset
from worldmodel.recipe import DEFAULT_RECIPE, PAPER_RECIPE, TrainRecipe, trained_geometry


def test_default_settings_describe_the_default_recipe_and_ingestion(data_dir: Path) -> None:
    settings = load_settings(data_dir=data_dir)
    assert get_train_recipe(settings) == DEFAULT_RECIPE
    # One set of ingestion defaults; the service adds its thread budget for KISS-ICP (threads.ingestion).
    assert get_ingest_config(settings) == replace(IngestConfig(), icp_threads=settings.threads.ingestion)
    assert settings.threads.ingestion == 1
    assert get_preset(DEFAULT_RECIPE.preset).grid_size == DEFAULT_GEOMETRY.grid_size == settings.perception.grid_size
    assert DEFAULT_RECIPE.geometry == SampleGeometry(64, 48.0, 10.0, 25.0)
    assert PAPER_RECIPE.geometry.grid_size == get_preset(PAPER_RECIPE.preset).grid_size == 256


def test_every_perception_setting_reaches_the_ingest_config(data_dir: Path) -> None:
    settings = load_settings(
        data_dir=data_dir,
        perception={"grid_size": 128, "extent_m": 60.0, "past_m": 12.0, "future_m": 30.0, "memory_m": 90.0,
                    "stride_m": 3.0, "min_observed_fraction": 0.2, "max_range_m": 70.0, "min_range_m": 3.0,
                    "voxel_size_m": 0.4, "deskew": True, "poses": "log", "max_chunk_bytes": 1234,
                    "max_compression_ratio": 50.0, "road_labels": [7]},
    )  # fmt: skip
    config = get_ingest_config(settings, stride_m=None, future_m=31.0)
    assert (config.grid.size, config.grid.extent_m, config.past_m, config.future_m) == (128, 60.0, 12.0, 31.0)
    assert (config.memory_m, config.stride_m, config.min_observed_fraction) == (90.0, 3.0, 0.2)
    assert (config.max_range_m, config.min_range_m, config.voxel_size_m, config.deskew) == (70.0, 3.0, 0.4, True)
    assert (config.odometry, config.max_chunk_bytes, config.max_ratio) == ("log", 1234, 50.0)
    assert tuple(config.label_map.road) == (7,)


def test_extrinsics_keep_the_text_the_user_gave(data_dir: Path) -> None:
    text = "0.123456789, 0, 1.8, 0, 0, 33.333333"  # more digits than a 6-significant-figure rewrite keeps
    settings = load_settings(data_dir=data_dir, perception={"extrinsics": text})
    assert settings.perception.extrinsics == text
    extrinsics = get_ingest_config(settings).extrinsics
    assert extrinsics is not None and (extrinsics.x, extrinsics.yaw) == (0.123456789, 33.333333)


def test_train_config_comes_from_the_recipe(data_dir: Path) -> None:
    settings = load_settings(
        data_dir=data_dir,
        worldmodel={"preset": "tiny", "lr": 1e-3, "batch_size": 4, "warmup_fraction": 0.2, "likelihood": "dmol",
                    "device": "cpu", "num_threads": 1},
    )  # fmt: skip
    config = build_train_config(settings, steps=50, seed=7, checkpoint_every=25)
    assert (config.preset, config.steps, config.batch_size, config.lr) == ("tiny", 50, 4, 1e-3)
    assert (config.warmup_steps, config.seed, config.checkpoint_every) == (10, 7, 25)
    assert config.architecture().likelihood == "dmol" and config.architecture().grid_size == 64
    assert config.geometry == DEFAULT_GEOMETRY and (config.device, config.num_threads) == ("cpu", 1)
    assert trained_geometry(config.model_dump(mode="json")) == DEFAULT_GEOMETRY
    assert trained_geometry({}) is None


def test_a_preset_whose_grid_is_not_the_perception_grid_is_refused(data_dir: Path) -> None:
    settings = load_settings(data_dir=data_dir, perception={"grid_size": 128})
    with pytest.raises(GeometryMismatchError, match="expects 64"):
        get_train_recipe(settings)
    with pytest.raises(GeometryMismatchError):
        TrainRecipe(preset="bev256-paper")  # the default 64-cell geometry
    augment = DEFAULT_RECIPE.augmenter()
    assert augment is not None
    with pytest.raises(GeometryMismatchError, match="128x128"):
        augment(np.zeros((12, 128, 128), np.float32), np.random.default_rng(0))


def test_augmentation_can_be_switched_off(data_dir: Path) -> None:
    settings = load_settings(data_dir=data_dir, worldmodel={"augment": {"enabled": False}})
    assert augmentation(settings) is None and get_train_recipe(settings).augment is None
    shifted = load_settings(data_dir=data_dir, worldmodel={"augment": {"max_translation_m": 4.0}})
    assert get_train_recipe(shifted).augment.max_translation_m == 4.0  # type: ignore[union-attr]


def _settings(data_dir: Path, **perception: object) -> Settings:
    windows = {"past_m": 10.0, "future_m": 10.0, "stride_m": 3.0, "poses": "log", **perception}
    return load_settings(data_dir=data_dir, perception=windows)


def test_training_refuses_a_buffer_ingested_with_another_geometry(tmp_path: Path, data_dir: Path) -> None:
    path, _, _ = write_drive(tmp_path / "street.mcap", n_frames=40)
    settings = _settings(data_dir)
    with ReplayBuffer(settings.resolved_database_url, settings.blob_dir) as buffer:
        report = ingest_into_buffer(path, buffer, settings)
        assert report.samples > 0
        (record,) = buffer.logs()
        recorded = SampleGeometry(**record.info["geometry"])
        assert recorded == SampleGeometry(64, 48.0, 10.0, 10.0)
        check_buffer_geometry(buffer, recorded)  # the same geometry trains
        with pytest.raises(GeometryMismatchError, match=r"street\.mcap: 64 cells over 48 m"):
            check_buffer_geometry(buffer, SampleGeometry(64, 80.0, 10.0, 10.0))


def test_pwm_ingest_says_a_log_is_too_short(tmp_path: Path, data_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path, _, _ = write_drive(tmp_path / "short.mcap", n_frames=30)
    (data_dir / "pwm.yaml").write_text(json.dumps({"data_dir": str(data_dir), "perception": {"poses": "log"}}))
    code = main(["--config", str(data_dir / "pwm.yaml"), "ingest", str(path), "--past-m", "20", "--future-m", "20"])
    assert code == 0
    line = capsys.readouterr().out
    assert "too_short, 0 samples" in line and "shorter than one sample needs (40 m" in line
    with ReplayBuffer(load_settings(data_dir / "pwm.yaml").resolved_database_url, data_dir / "blobs") as buffer:
        (record,) = buffer.logs()
        assert record.status == "too_short" and record.error is not None and "shorter than one sample" in record.error
        assert (
            record.info["status"] == "too_short"
            and asdict(SampleGeometry(64, 48.0, 20.0, 20.0)) == record.info["geometry"]
        )


def test_training_on_states_of_another_grid_is_a_geometry_error(tmp_path: Path) -> None:
    from worldmodel.sources import ArrayBatchSource
    from worldmodel.train import train_world_model

    states = np.zeros((2, 6, 128, 128), np.float32)
    config = TrainRecipe(preset="tiny").train_config(steps=1, device="cpu", num_threads=1)
    with pytest.raises(GeometryMismatchError, match="128x128-cell states but the model takes 64x64"):
        train_world_model(ArrayBatchSource(states, states), config, tmp_path / "run")
