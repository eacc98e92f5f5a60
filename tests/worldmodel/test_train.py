"""The training loop: overfitting, checkpoints (round trip, exact resume, fine-tuning), skipped updates, DDP."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from tests.api.conftest import free_port
from tests.worldmodel.ddp_worker import ddp_config, ddp_source
from tests.worldmodel.roads import road_dataset
from worldmodel.checkpoint import latest_checkpoint, read_checkpoint
from worldmodel.errors import CheckpointError, GeometryMismatchError, InvalidRequestError
from worldmodel.model import WorldModel
from worldmodel.presets import PRESETS
from worldmodel.sources import ArrayBatchSource
from worldmodel.train import TrainConfig, TrainProgress, TrainResult, train_world_model

REPO = Path(__file__).resolve().parents[2]


def _config(**kw: object) -> TrainConfig:
    base: dict[str, object] = {
        "preset": "tiny",
        "steps": 4,
        "batch_size": 2,
        "lr": 1e-3,
        "warmup_steps": 2,
        "checkpoint_every": 0,
        "num_threads": 1,
    }
    base.update(kw)
    return TrainConfig(**base)  # type: ignore[arg-type]


def _source(n: int = 6, seed: int = 0) -> ArrayBatchSource:
    past, full, _ = road_dataset(n, seed=seed)
    return ArrayBatchSource(past, full, seed=seed, rotate90=True)


def _weights(result: TrainResult, fname: str = "model.safetensors") -> dict[str, torch.Tensor]:
    assert result.checkpoint is not None
    return load_file(result.checkpoint / fname)


def test_tiny_model_overfits_one_sample(tmp_path: Path) -> None:
    past, _, truth = road_dataset(1, seed=3)
    config = _config(steps=150, batch_size=1, lr=1e-2, warmup_steps=5)
    result = train_world_model(ArrayBatchSource(past, truth, seed=0), config, tmp_path)
    assert result.checkpoint is not None
    losses = json.loads((result.checkpoint / "state.json").read_text())["losses"]
    assert len(losses) == 150
    first, last = losses[0], float(np.mean(losses[-10:]))
    assert last <= 0.2 * first, f"loss only went from {first:.3f} to {last:.3f}"
    assert result.skipped_updates == 0


def test_progress_is_reported_and_checkpoints_are_complete(tmp_path: Path) -> None:
    seen: list[TrainProgress] = []
    result = train_world_model(
        _source(), _config(steps=6, log_every=2, checkpoint_every=3), tmp_path, on_progress=seen.append
    )
    assert [p.step for p in seen] == [2, 4, 6]
    assert all(np.isfinite(p.loss) and p.loss > 0 and p.steps == 6 for p in seen)
    assert [c.step for c in result.checkpoints] == [3, 6]
    assert latest_checkpoint(tmp_path) == tmp_path / "step-00000006"
    for name in ("config.json", "model.safetensors", "ema.safetensors", "optimizer.safetensors", "state.json"):
        assert (tmp_path / "step-00000006" / name).is_file()
    assert not list(tmp_path.glob("**/*.pt")) and not list(tmp_path.glob("**/*.pkl"))
    assert result.version is not None and result.version.startswith("tiny-6-")
    assert result.steps_run == 6 and result.step == 6


def test_training_is_seeded(tmp_path: Path) -> None:
    a = train_world_model(_source(), _config(), tmp_path / "a")
    b = train_world_model(_source(), _config(), tmp_path / "b")
    c = train_world_model(_source(), _config(seed=1), tmp_path / "c")
    assert a.version == b.version
    assert a.version != c.version


def test_resume_continues_exactly(tmp_path: Path) -> None:
    straight = train_world_model(_source(), _config(steps=6), tmp_path / "straight")
    train_world_model(_source(), _config(steps=3), tmp_path / "split")
    resumed = train_world_model(_source(), _config(steps=6), tmp_path / "split", resume=True)
    assert resumed.step == 6 and resumed.steps_run == 3
    for fname in ("model.safetensors", "ema.safetensors"):
        w1, w2 = _weights(straight, fname), _weights(resumed, fname)
        for key in w1:
            torch.testing.assert_close(w1[key], w2[key], rtol=0, atol=0, msg=f"{fname}:{key}")
    assert resumed.version == straight.version


def test_resume_refuses_a_different_architecture(tmp_path: Path) -> None:
    train_world_model(_source(), _config(steps=1), tmp_path)
    other = PRESETS["tiny"].model_copy(update={"zdim": 8})
    with pytest.raises(CheckpointError, match="different architecture") as refused:
        train_world_model(_source(), _config(steps=2, model=other), tmp_path, resume=True)
    assert "zdim" in str(refused.value) and "preset" not in str(refused.value)  # the same preset, altered


def test_fine_tuning_from_another_preset_names_the_preset_to_train_with(tmp_path: Path) -> None:
    parent = train_world_model(_source(), _config(steps=1), tmp_path / "parent")
    assert parent.checkpoint is not None
    other = PRESETS["tiny"].model_copy(update={"name": "tiny-wide", "zdim": 8})
    with pytest.raises(CheckpointError, match="train with preset 'tiny' to start from it"):
        train_world_model(_source(), _config(steps=2, model=other), tmp_path / "child", init_from=parent.checkpoint)


def test_init_from_starts_at_the_parents_ema_weights(tmp_path: Path) -> None:
    parent = train_world_model(_source(), _config(steps=3), tmp_path / "parent")
    child = train_world_model(_source(seed=4), _config(steps=0), tmp_path / "child", init_from=parent.run_dir)
    assert child.parent == parent.version
    parent_ema = _weights(parent, "ema.safetensors")
    for key, value in _weights(child, "model.safetensors").items():
        torch.testing.assert_close(value, parent_ema[key], rtol=0, atol=0)
    assert read_checkpoint(child.run_dir).state["parent"] == parent.version


def test_huge_gradient_norms_skip_the_update(tmp_path: Path) -> None:
    start = train_world_model(_source(), _config(steps=0), tmp_path / "start")
    # Every gradient norm of a fresh model is far above 1e-6: every update is skipped, weights stay put.
    skipped = train_world_model(_source(), _config(steps=3, skip_threshold=1e-6), tmp_path / "skip")
    assert skipped.skipped_updates == 3
    before, after = _weights(start), _weights(skipped)
    for key in before:
        torch.testing.assert_close(before[key], after[key], rtol=0, atol=0)


def test_bad_batches_are_typed_errors(tmp_path: Path) -> None:
    past, full, _ = road_dataset(2, seed=0)
    wrong_grid = ArrayBatchSource(past[:, :, :32, :32], full[:, :, :32, :32])
    with pytest.raises(GeometryMismatchError, match="32x32-cell states but the model takes 64x64"):
        train_world_model(wrong_grid, _config(steps=1), tmp_path)
    nan_past = past.copy()
    nan_past[:, 0, 0, 0] = np.nan
    with pytest.raises(InvalidRequestError, match="NaN"):
        train_world_model(ArrayBatchSource(nan_past, full), _config(steps=1), tmp_path)


def test_checkpoint_round_trip_reproduces_samples(tmp_path: Path) -> None:
    result = train_world_model(_source(), _config(steps=5), tmp_path)
    past, _, _ = road_dataset(1, seed=9)
    first = WorldModel.load(tmp_path, device="cpu")
    again = WorldModel.load(result.checkpoint or tmp_path, device="cpu")
    a = first.sample(past[0], n=5, seed=42)
    b = again.sample(past[0], n=5, seed=42)
    np.testing.assert_array_equal(a, b)
    assert first.version == result.version == again.version
    # The served copy is the EMA, not the raw weights.
    raw = load_file((result.checkpoint or tmp_path) / "model.safetensors")
    ema = first.network.state_dict()
    assert any(not torch.equal(raw[k], ema[k]) for k in raw)


@pytest.mark.slow
def test_two_process_ddp_step_matches_a_single_process_step(tmp_path: Path) -> None:
    single = train_world_model(ddp_source(), ddp_config(batch_size=4, steps=2), tmp_path / "single")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_addr",
        "127.0.0.1",
        "--master_port",
        str(free_port()),
        str(REPO / "tests" / "worldmodel" / "ddp_worker.py"),
        str(tmp_path / "ddp"),
        "2",
        "2",
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("rank done step=2") == 2
    ddp_weights = load_file(tmp_path / "ddp" / "step-00000002" / "model.safetensors")
    initial = _weights(train_world_model(ddp_source(), ddp_config(batch_size=4, steps=0), tmp_path / "init"))
    moved = 0
    for key, value in _weights(single).items():
        torch.testing.assert_close(ddp_weights[key], value, rtol=1e-4, atol=2e-5, msg=key)
        moved += int(not torch.allclose(value, initial[key], rtol=0, atol=1e-4))
    assert moved > len(initial) // 2  # the two steps really changed the weights the comparison is about
    state = json.loads((tmp_path / "ddp" / "step-00000002" / "state.json").read_text())
    assert state["world_size"] == 2


def test_channels_last_and_bf16_train_the_same_model(tmp_path: Path) -> None:
    # The throughput options change the memory layout and the forward pass's number format, not what is learned:
    # same data and seed, same losses to rounding (bf16 to its 8-bit mantissa), and checkpoints that load.
    plain = train_world_model(_source(), _config(), tmp_path / "plain")
    layout = train_world_model(_source(), _config(channels_last=True), tmp_path / "layout")
    half = train_world_model(_source(), _config(precision="bf16"), tmp_path / "bf16")
    assert plain.final_loss is not None and layout.final_loss is not None and half.final_loss is not None
    assert layout.final_loss == pytest.approx(plain.final_loss, rel=1e-4)
    assert half.final_loss == pytest.approx(plain.final_loss, rel=0.05)
    assert half.final_loss != plain.final_loss  # bf16 really ran
    for result in (layout, half):
        assert result.checkpoint is not None
        weights = _weights(result)
        assert all(t.is_contiguous() for t in weights.values())
        assert WorldModel.load(result.checkpoint, device="cpu").sample(_source().x_past[0], 2, seed=1).shape[0] == 2


def test_throughput_options_are_validated() -> None:
    with pytest.raises(ValueError, match="precision"):
        _config(precision="fp8")
