"""Stage-1 training end to end at a tiny size: checkpoints (safetensors + JSON), versions, resume, fill."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from perception.grid import Channel
from worldmodel.errors import CheckpointError, InvalidStateError
from worldmodel.pseudo_gt import PseudoGroundTruth, Stage1Config, Stage1Trainer, load_checkpoint, train_stage1
from worldmodel.pseudo_gt.checkpoint import latest_checkpoint, save_checkpoint, stage1_version
from worldmodel.pseudo_gt.config import StructureConfig, TextureConfig, TrainConfig

from .toy_worlds import ToySource, toy_pairs

TINY = Stage1Config(
    structure=StructureConfig(grid_size=16, base_width=8, max_width=16, code_dim=32, z_dim=8, n_modes=4),
    texture=TextureConfig(grid_size=16, gen_width=8, gen_depth=2, disc_width=8, disc_depth=2, max_width=16),
    train=TrainConfig(structure_steps=3, texture_steps=2, structure_batch=4, texture_batch=4),
)


@pytest.fixture
def source() -> ToySource:
    x_past, x_full, _ = toy_pairs(8, 16, seed=0)
    return ToySource(x_past, x_full)


def test_training_writes_a_versioned_folder_of_safetensors_and_json_only(tmp_path: Path, source: ToySource) -> None:
    result = train_stage1(source, TINY, tmp_path)
    assert result.path == tmp_path / result.version
    assert latest_checkpoint(tmp_path) == result.path
    assert sorted(p.name for p in result.path.iterdir()) == [
        "config.json",
        "discriminator.safetensors",
        "optimizer.safetensors",
        "state.json",
        "structure.safetensors",
        "texture.safetensors",
    ]
    assert not list(tmp_path.glob(".tmp-*"))
    state = json.loads((result.path / "state.json").read_text())
    assert state["version"] == result.version and state["steps"] == {"structure": 3, "texture": 2}
    assert result.structure_steps == 3 and result.texture_steps == 2 and result.parent is None


def test_a_loaded_checkpoint_fills_exactly_like_the_trained_weights(tmp_path: Path, source: ToySource) -> None:
    result = train_stage1(source, TINY, tmp_path)
    loaded = PseudoGroundTruth.load(result.path)
    assert loaded.version == result.version and loaded.grid_size == 16
    _, x_full, _ = toy_pairs(3, 16, seed=5)
    first = loaded.fill(x_full)
    assert first.shape == x_full.shape and first.dtype == np.float32
    assert np.array_equal(first, PseudoGroundTruth.load(result.path).fill(x_full))  # deterministic
    assert np.allclose(loaded.fill(x_full[1]), first[1], atol=1e-5)  # batching changes only float rounding
    assert np.all(first[:, Channel.OBSERVED] == 1)
    with pytest.raises(InvalidStateError):
        loaded.fill(np.full((6, 16, 16), np.nan, np.float32))
    with pytest.raises(InvalidStateError):
        loaded.fill(np.zeros((6, 32, 32), np.float32))


def test_the_version_is_a_stable_hash_of_the_weights(tmp_path: Path) -> None:
    a, b = Stage1Trainer(TINY), Stage1Trainer(TINY)  # same seed: identical weights
    assert stage1_version(TINY, a.structure.state_dict(), a.generator.state_dict()) == stage1_version(
        TINY, b.structure.state_dict(), b.generator.state_dict()
    )
    version, path = save_checkpoint(tmp_path, a.checkpoint())
    again, path_again = save_checkpoint(tmp_path, b.checkpoint())
    assert (again, path_again) == (version, path)
    with torch.no_grad():
        next(b.generator.parameters()).add_(1e-3)
    changed, _ = save_checkpoint(tmp_path, b.checkpoint())
    assert changed != version
    assert latest_checkpoint(tmp_path) == tmp_path / changed


def test_resume_continues_the_latest_checkpoint_and_records_its_parent(tmp_path: Path, source: ToySource) -> None:
    first = train_stage1(source, TINY, tmp_path)
    second = train_stage1(source, TINY, tmp_path, resume=True, structure_steps=2, texture_steps=1)
    assert second.parent == first.version and second.version != first.version
    state = load_checkpoint(second.path).state
    assert state["parent"] == first.version
    assert state["steps"] == {"structure": 5, "texture": 3}
    restored = Stage1Trainer(TINY)
    restored.restore(load_checkpoint(second.path, training_state=True))
    step_count = restored.opt_structure.state_dict()["state"][0]["step"]
    assert float(step_count) == 5.0


def test_torn_tampered_or_missing_checkpoints_raise_checkpoint_error(tmp_path: Path, source: ToySource) -> None:
    result = train_stage1(source, TINY, tmp_path)
    structure = result.path / "structure.safetensors"
    original = structure.read_bytes()

    structure.write_bytes(original[: len(original) // 2])
    with pytest.raises(CheckpointError, match="corrupt"):
        PseudoGroundTruth.load(result.path)

    tampered = bytearray(original)
    tampered[-4:] = bytes(4 * [0x7F])  # still a valid file, different weights
    structure.write_bytes(bytes(tampered))
    with pytest.raises(CheckpointError, match="hash"):
        PseudoGroundTruth.load(result.path)

    structure.unlink()
    with pytest.raises(CheckpointError, match="missing"):
        PseudoGroundTruth.load(result.path)
    with pytest.raises(CheckpointError, match="no stage-1 checkpoint"):
        PseudoGroundTruth.load(tmp_path / "nope")
    (tmp_path / "LATEST").write_text("gone\n")
    with pytest.raises(CheckpointError, match="not a checkpoint"):
        latest_checkpoint(tmp_path)


def test_resuming_with_another_architecture_is_refused(tmp_path: Path, source: ToySource) -> None:
    train_stage1(source, TINY, tmp_path)
    wider = Stage1Config(
        structure=StructureConfig(grid_size=16, base_width=4, max_width=16, code_dim=32, z_dim=8, n_modes=4),
        texture=TINY.texture,
        train=TINY.train,
    )
    with pytest.raises(CheckpointError, match="architecture"):
        train_stage1(source, wider, tmp_path, resume=True)


def test_init_from_starts_a_fresh_run_from_another_checkpoints_weights(tmp_path: Path, source: ToySource) -> None:
    first = train_stage1(source, TINY, tmp_path / "a")
    seeded = Stage1Trainer(TINY)
    seeded.initialise_from(load_checkpoint(first.path, training_state=True))
    stored = load_checkpoint(first.path).structure
    assert all(torch.equal(value, stored[name]) for name, value in seeded.structure.state_dict().items())
    assert seeded.opt_structure.state_dict()["state"] == {}  # fresh optimiser moments

    second = train_stage1(source, TINY, tmp_path / "b", init_from=first.path, structure_steps=1, texture_steps=1)
    assert second.parent == first.version and second.version != first.version
    assert load_checkpoint(second.path).state["steps"] == {"structure": 1, "texture": 1}
    with pytest.raises(CheckpointError, match="no stage-1 checkpoint"):
        train_stage1(source, TINY, tmp_path / "c", init_from=tmp_path / "missing")


def test_a_noisy_texture_generator_still_fills_reproducibly(tmp_path: Path, source: ToySource) -> None:
    noisy = Stage1Config(TINY.structure, replace(TINY.texture, noise_channels=1), TINY.train)
    result = train_stage1(source, noisy, tmp_path)
    model = PseudoGroundTruth.load(result.path)
    _, x_full, _ = toy_pairs(3, 16, seed=5)
    first = model.fill(x_full)
    assert np.array_equal(first, PseudoGroundTruth.load(result.path).fill(x_full))
    assert np.allclose(model.fill(x_full[1]), first[1], atol=1e-5)  # each sample's noise comes from its own seed


def test_adding_the_noise_channels_field_kept_the_versions_of_noise_free_models() -> None:
    # Pinned: what stage1_version gave for these weights before TextureConfig had noise_channels (commit
    # 8db2a02). Had the new field entered the hash, every stage-1 checkpoint on disk would fail its version check.
    config = Stage1Config(TINY.structure, TINY.texture)
    weights = ({"w": torch.arange(4.0)}, {"v": torch.ones(2, 3)})
    assert stage1_version(config, *weights) == "720ff216bd0ccc2b"
    noisy = Stage1Config(TINY.structure, replace(TINY.texture, noise_channels=1))
    assert stage1_version(noisy, *weights) != "720ff216bd0ccc2b"


def test_training_scores_the_prior_modes_on_the_holdout(tmp_path: Path, source: ToySource) -> None:
    x_past, x_full, _ = toy_pairs(6, 16, seed=9)
    result = train_stage1(source, TINY, tmp_path, holdout=ToySource(x_past, x_full, seed=1))
    assert len(result.mode_scores) == TINY.structure.n_modes
    assert all(np.isfinite(result.mode_scores)) and all(v > 0 for v in result.mode_scores)
    model = PseudoGroundTruth.load(result.path)
    assert model.mode == result.mode == model.structure.default_mode()  # scores inform, the rule stays
    state = json.loads((result.path / "state.json").read_text())
    assert state["mode"] == result.mode and state["mode_scores"] == pytest.approx(result.mode_scores)
    assert state["structure_candidate_scores"] == [pytest.approx(result.mode_scores[result.mode])]
    # A texture-only continuation scores nothing.
    again = train_stage1(source, TINY, tmp_path, resume=True, structure_steps=0, texture_steps=1)
    assert again.mode_scores == [] and PseudoGroundTruth.load(again.path).mode == result.mode


def test_structure_restarts_keep_the_candidate_that_scores_best_on_the_holdout(
    tmp_path: Path, source: ToySource
) -> None:
    x_past, x_full, _ = toy_pairs(6, 16, seed=9)
    config = replace(TINY, train=replace(TINY.train, structure_restarts=3, seed=5))
    result = train_stage1(source, config, tmp_path / "r", holdout=ToySource(x_past, x_full, seed=1))
    state = json.loads((result.path / "state.json").read_text())
    scores = state["structure_candidate_scores"]
    assert len(scores) == 3 and len(set(scores)) == 3  # three different models were trained
    chosen = int(np.argmin(scores))
    assert state["structure_seed"] == 5 + chosen
    assert result.mode_scores[result.mode] == pytest.approx(scores[chosen])
    assert len(result.losses["structure"]) == TINY.train.structure_steps  # the kept candidate's curve only
    # A continuation trains the one model it resumed: no restarts.
    again = train_stage1(source, config, tmp_path / "r", resume=True, structure_steps=1, texture_steps=0)
    assert json.loads((again.path / "state.json").read_text())["structure_candidate_scores"] == [
        pytest.approx(again.mode_scores[again.mode])
    ]
    with pytest.raises(ValueError, match="structure_restarts"):
        TrainConfig(structure_restarts=0)


def _generator_tensors(ckpt_dir: Path, name: str) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(ckpt_dir / name))


def test_an_averaged_generator_serves_and_training_resumes_from_its_raw_weights(tmp_path: Path) -> None:
    config = replace(TINY, train=replace(TINY.train, texture_ema=0.9, structure_steps=2, texture_steps=4))
    x_past, x_full, _ = toy_pairs(8, 16, seed=0)
    result = train_stage1(ToySource(x_past, x_full), config, tmp_path)
    served = _generator_tensors(result.path, "texture.safetensors")
    raw = _generator_tensors(result.path, "generator-raw.safetensors")
    assert any(not torch.equal(served[k], raw[k]) for k in served if k.endswith("weight"))  # not the last step
    loaded = PseudoGroundTruth.load(result.path)
    assert all(torch.equal(v, served[k]) for k, v in loaded.texture.state_dict().items())  # x_star: the average
    trainer = Stage1Trainer(config)
    trainer.restore(load_checkpoint(result.path, training_state=True))
    assert all(torch.equal(v, raw[k]) for k, v in trainer.generator.state_dict().items())
    assert trainer.generator_ema is not None
    assert all(torch.equal(v, served[k]) for k, v in trainer.generator_ema.state_dict().items())
    # Without an average the folder keeps its old layout, and a trainer with one starts both from its weights.
    plain = train_stage1(ToySource(x_past, x_full), TINY, tmp_path / "plain")
    assert not (plain.path / "generator-raw.safetensors").exists()
    trainer.initialise_from(load_checkpoint(plain.path, training_state=True))
    pairs = zip(trainer.generator.parameters(), trainer.generator_ema.parameters(), strict=True)
    assert all(torch.equal(a, b) for a, b in pairs)
    with pytest.raises(ValueError, match="texture_ema"):
        TrainConfig(texture_ema=1.0)
