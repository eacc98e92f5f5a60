"""Checkpoint folders: atomic, complete, pickle-free, and refused loudly when damaged."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.worldmodel.roads import road_dataset
from worldmodel.checkpoint import read_checkpoint, resolve_checkpoint
from worldmodel.errors import CheckpointError
from worldmodel.model import WorldModel
from worldmodel.sources import ArrayBatchSource
from worldmodel.train import TrainConfig, train_world_model


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    past, full, _ = road_dataset(2, seed=0)
    config = TrainConfig(preset="tiny", steps=2, batch_size=1, checkpoint_every=1, num_threads=1)
    train_world_model(ArrayBatchSource(past, full), config, tmp_path / "run")
    return tmp_path / "run"


def test_latest_names_the_newest_and_no_temporary_folders_remain(run_dir: Path) -> None:
    assert resolve_checkpoint(run_dir) == run_dir / "step-00000002"
    assert sorted(p.name for p in run_dir.iterdir()) == ["latest", "step-00000001", "step-00000002"]
    loaded = read_checkpoint(run_dir)
    assert loaded.step == 2 and loaded.model.name == "tiny" and loaded.train["steps"] == 2


def test_swapped_weights_are_detected(run_dir: Path) -> None:
    newest = run_dir / "step-00000002"
    (newest / "ema.safetensors").write_bytes((run_dir / "step-00000001" / "ema.safetensors").read_bytes())
    with pytest.raises(CheckpointError, match="does not match version"):
        WorldModel.load(run_dir)


def test_torn_weights_are_a_checkpoint_error(run_dir: Path) -> None:
    path = run_dir / "step-00000002" / "ema.safetensors"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(CheckpointError):
        WorldModel.load(run_dir, verify=False)


def test_missing_file_and_bad_json_are_checkpoint_errors(run_dir: Path) -> None:
    (run_dir / "step-00000002" / "optimizer.safetensors").unlink()
    with pytest.raises(CheckpointError, match="lacks optimizer"):
        read_checkpoint(run_dir, resumable=True)
    # What serves needs the EMA weights only (a published version holds no optimizer state).
    assert read_checkpoint(run_dir).step == 2
    (run_dir / "step-00000001" / "state.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="unreadable JSON"):
        read_checkpoint(run_dir / "step-00000001")


def test_latest_cannot_point_outside_the_run_folder(run_dir: Path) -> None:
    (run_dir / "latest").write_text("../../etc\n")
    with pytest.raises(CheckpointError, match="not a checkpoint folder"):
        resolve_checkpoint(run_dir)
