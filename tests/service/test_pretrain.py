"""Pretraining (``service.pretrain``) and its export as base models (``service.base_export``), at tiny sizes:
two short simulated drives, a few steps per model, one short held-out drive."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from service.base_export import export_base_models
from service.base_models import MANIFEST, read_manifest, register_base_models, verify_files
from service.pretrain import (
    RECORD,
    WORLD_MODEL_RUN,
    HeldOutDrive,
    PretrainMismatchError,
    PretrainPlan,
    PretrainRecord,
    run_pretraining,
)
from service.runtime import open_runtime
from service.settings import Settings
from worldmodel.checkpoint import latest_checkpoint
from worldmodel.model import WorldModel

PLAN = PretrainPlan(
    drives=2,
    worlds=("grid", "suburban"),
    duration_s=12.0,
    world_size_m=400.0,  # under half the default area to rasterise; a 12 s drive needs ~120 m
    preset="tiny",
    world_steps=6,
    eval_every=3,
    checkpoint_every=2,
    labeller_steps=4,
    stage1_steps=2,
    held_out=(HeldOutDrive(world="rural", seed=900_003),),
    held_out_duration_s=12.0,
    held_out_states=4,
    eval_samples=2,
)


def _settings(tmp: Path) -> Settings:
    # Stage 1 trains two steps here: ranking its prior modes on the product's 256 holdout pairs would cost more
    # than the rest of stage 1; its quality has its own tests.
    values = {
        "data_dir": tmp / "unused",
        "worldmodel": {"num_threads": 1},
        "threads": {"worker": 1},
        "pseudo_gt": {"mode_score_states": 4},
    }
    return Settings.model_validate(values)


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One uninterrupted pretraining run, shared by the tests below."""
    out = tmp_path_factory.mktemp("pretrain") / "run"
    run_pretraining(_settings(out.parent), PLAN, out)
    return out


def _ema(run: Path) -> dict[str, torch.Tensor]:
    checkpoint = latest_checkpoint(run / WORLD_MODEL_RUN)
    assert checkpoint is not None
    return load_file(checkpoint / "ema.safetensors")


@pytest.mark.slow
def test_the_run_records_every_stage_and_a_learning_curve(straight_run: Path) -> None:
    record = PretrainRecord.model_validate_json((straight_run / RECORD).read_bytes())
    assert record.drives == ["grid-1000.mcap", "suburban-1001.mcap"]
    assert record.labeller is not None and record.labeller["train_logs"] == 1 and record.labeller["held_out_logs"] == 1
    assert record.stage1 is not None and record.stage1["regenerated"]["processed"] > 100
    assert record.world_model is not None and record.world_model["step"] == 6
    assert [p["step"] for p in record.curve] == [3, 6]
    point = record.curve[-1]["held_out"]["rural-900003"]
    assert point["states"] == 4 and 0.0 <= point["nearest_observed_cell"] <= 100.0
    assert set(record.wall_s) >= {"drives", "labeller", "stage1", "world_model", "world_model_eval"}


@pytest.mark.slow
def test_an_interrupted_and_resumed_run_ends_with_the_uninterrupted_weights(straight_run: Path, tmp_path: Path) -> None:
    # The same run again from its finished drives, labeller and stage 1; its first sitting dies after the world
    # model's sixth step, before that step's checkpoint is written (as a kill would), so the second sitting
    # resumes from the checkpoint of step 4, inside a scoring segment, and trains steps 5-6 again.
    resumed = tmp_path / "run"
    shutil.copytree(straight_run, resumed, ignore=shutil.ignore_patterns(WORLD_MODEL_RUN))
    record = json.loads((resumed / RECORD).read_text())
    record.update(world_model=None, curve=[])
    (resumed / RECORD).write_text(json.dumps(record))
    settings = _settings(tmp_path)

    class Interrupted(Exception):
        pass

    def die_at_six(stage: str, done: int, total: int) -> None:
        if stage == "world model" and done == 6:
            raise Interrupted

    with pytest.raises(Interrupted):
        run_pretraining(settings, PLAN, resumed, die_at_six)
    first_sitting = latest_checkpoint(resumed / WORLD_MODEL_RUN)
    assert first_sitting is not None and first_sitting.name == "step-00000004"
    run_pretraining(settings, PLAN, resumed)
    straight, again = _ema(straight_run), _ema(resumed)
    assert straight.keys() == again.keys()
    for key in straight:
        torch.testing.assert_close(again[key], straight[key], rtol=0, atol=1e-5, msg=key)


@pytest.mark.slow
def test_a_run_of_another_plan_is_not_resumed(straight_run: Path) -> None:
    other = PLAN.model_copy(update={"labeller_steps": PLAN.labeller_steps + 1})
    with pytest.raises(PretrainMismatchError, match="labeller_steps"):
        run_pretraining(_settings(straight_run.parent), other, straight_run)


@pytest.mark.slow
def test_export_writes_base_models_that_an_empty_registry_takes_once(straight_run: Path, tmp_path: Path) -> None:
    base = tmp_path / "base"
    manifest = export_base_models(_settings(tmp_path), straight_run, base)
    kinds = {m.kind for m in manifest.models}
    assert "world-model" in kinds and "pseudo-gt" in kinds
    wm = manifest.entry("world-model")
    assert wm is not None and wm.metrics["steps"] == 6
    # fp16 was kept only if it scored as fp32 did on the held-out drive.
    dtypes = {t.dtype for t in load_file(base / "world-model" / "ema.safetensors").values()}
    assert dtypes == {torch.float16} or dtypes == {torch.float32}
    for entry in read_manifest(base).models:
        verify_files(base, entry)
    assert "pwm pretrain" in (base / "MODEL_CARD.md").read_text()

    settings = Settings.model_validate({"data_dir": tmp_path / "var", "base_models": {"enabled": True, "path": base}})
    with open_runtime(settings) as rt:
        first = register_base_models(settings, rt.registry)
        again = register_base_models(settings, rt.registry)
        current = rt.registry.current("world-model")
    assert first["world-model"] == wm.version and first["pseudo-gt"] is not None
    assert again == {"road-labeller": None, "pseudo-gt": None, "world-model": None}
    assert current is not None and current.version == wm.version and current.metrics["base"]["shipped"] is True
    model = WorldModel.load(current.path)
    worlds = model.sample(torch.zeros(6, 64, 64).numpy() + 0.5, n=2, seed=1)
    assert worlds.shape == (2, 2, 64, 64)


@pytest.mark.slow
def test_a_corrupt_base_file_leaves_that_kind_to_train_from_scratch(
    straight_run: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    base = tmp_path / "base"
    export_base_models(_settings(tmp_path), straight_run, base)
    weights = base / "world-model" / "ema.safetensors"
    data = bytearray(weights.read_bytes())
    data[-100] ^= 0xFF
    weights.write_bytes(bytes(data))
    settings = Settings.model_validate({"data_dir": tmp_path / "var", "base_models": {"enabled": True, "path": base}})
    with open_runtime(settings) as rt:
        got = register_base_models(settings, rt.registry)
        assert rt.registry.list("world-model") == []
        assert rt.registry.current("pseudo-gt") is not None  # the undamaged kinds still register
    assert got["world-model"] is None
    lines = [r.getMessage() for r in caplog.records if "base world-model not used" in r.getMessage()]
    assert len(lines) == 1 and "sha256" in lines[0]
    assert json.loads((base / MANIFEST).read_text())["format"] == "pwm-base/1"
