"""The base models shipped in the package (``worldmodel/base/``): they verify and load, stay small, a start
registers them once on an empty registry, a damaged file falls back to training, the setting turns them off,
and the API says which version is the base."""

from __future__ import annotations

import logging
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from service.assembly import build_worker
from service.base_models import (
    PSEUDO_GT,
    ROAD_LABELLER,
    WORLD_MODEL,
    default_base_dir,
    materialise,
    read_manifest,
    verify_files,
)
from service.runtime import open_runtime
from service.settings import Settings
from tests.api.conftest import LiveServer, live_server  # noqa: F401  (the fixture)
from worldmodel.model import WorldModel
from worldmodel.road_labeller.labeller import LearnedRoadLabeller

BASE = default_base_dir()
SIZE_CAP_BYTES = 32 * 2**20


def _settings(data_dir: Path, **base: object) -> Settings:
    return Settings.model_validate(
        {"data_dir": data_dir, "base_models": {"enabled": True, **base}, "threads": {"worker": 1}}
    )


def _start(settings: Settings) -> None:
    """What ``pwm worker`` does when it starts (``pwm run`` starts one too), then stops."""
    worker, runtime = build_worker(settings, name="test")
    runtime.close()
    del worker


def test_the_shipped_weights_verify_load_and_sample(tmp_path: Path) -> None:
    manifest = read_manifest(BASE)
    assert {m.kind for m in manifest.models} >= {WORLD_MODEL, PSEUDO_GT}
    for entry in manifest.models:
        verify_files(BASE, entry)
    wm = manifest.entry(WORLD_MODEL)
    assert wm is not None and wm.preset == "bev64-s2d"
    folder = materialise(BASE, wm, _settings(tmp_path))
    model = WorldModel.load(folder)  # re-hashes the weights against the version
    assert model.version == wm.version and model.grid_size == 64
    state = np.full((3, 64, 64), 0.5, np.float32)
    state[2] = 0.0
    worlds = model.sample(state, n=4, seed=3)
    assert worlds.shape == (4, 2, 64, 64) and np.isfinite(worlds).all()
    # The held-out scores the manifest promises are there for every held-out drive.
    assert wm.metrics["held_out"] and all("unobserved_mean" in s for s in wm.metrics["held_out"].values())
    if manifest.entry(ROAD_LABELLER) is not None:
        LearnedRoadLabeller.load(BASE / ROAD_LABELLER)


def test_the_shipped_stage_1_seeds_a_fine_tune(tmp_path: Path) -> None:
    # A round's stage-1 job fine-tunes from the promoted version: the base must carry what that reads (its
    # discriminator; the optimisers start fresh), or the user's first round fails.
    from worldmodel.pseudo_gt.checkpoint import load_checkpoint
    from worldmodel.pseudo_gt.training import Stage1Trainer

    entry = read_manifest(BASE).entry(PSEUDO_GT)
    assert entry is not None
    folder = materialise(BASE, entry, _settings(tmp_path))
    ckpt = load_checkpoint(folder, training_state=True, optimizers=False)
    assert ckpt.discriminator and not ckpt.optimizers
    trainer = Stage1Trainer(ckpt.config)
    trainer.initialise_from(ckpt)
    assert trainer.parent == entry.version


def test_the_shipped_weights_stay_under_32_mb() -> None:
    total = sum(p.stat().st_size for p in BASE.rglob("*") if p.is_file())
    assert total <= SIZE_CAP_BYTES, f"{total / 2**20:.1f} MiB of base models"


def test_a_start_registers_the_base_once_and_promotes_it(tmp_path: Path) -> None:
    settings = _settings(tmp_path / "var")
    _start(settings)
    _start(settings)  # a second start: nothing new
    manifest = read_manifest(BASE)
    with open_runtime(settings) as rt:
        for entry in manifest.models:
            versions = rt.registry.list(entry.kind)
            assert [v.version for v in versions] == [entry.version]
            assert versions[0].status == "promoted" and versions[0].metrics["base"]["shipped"] is True


def test_a_corrupt_weight_file_falls_back_to_training_from_scratch(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    damaged = tmp_path / "base"
    shutil.copytree(BASE, damaged)
    weights = damaged / WORLD_MODEL / "ema.safetensors"
    weights.write_bytes(weights.read_bytes()[:-1000])  # truncated
    settings = _settings(tmp_path / "var", path=damaged)
    with caplog.at_level(logging.INFO):
        _start(settings)
    with open_runtime(settings) as rt:
        assert rt.registry.list(WORLD_MODEL) == []  # the first round trains one, as without base models
        assert rt.registry.current(PSEUDO_GT) is not None  # the undamaged kinds are still used
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("base world-model not used")]
    assert len(lines) == 1 and "ema.safetensors" in lines[0]


def test_the_setting_turns_the_base_models_off(tmp_path: Path) -> None:
    settings = Settings.model_validate({"data_dir": tmp_path / "var", "base_models": {"enabled": False}})
    _start(settings)
    with open_runtime(settings) as rt:
        assert rt.registry.list() == []


def test_the_api_says_which_version_is_the_shipped_base(
    tmp_path: Path,
    live_server: Callable[..., LiveServer],  # noqa: F811
) -> None:
    settings = _settings(tmp_path / "var")
    _start(settings)
    server = live_server(settings)
    with server.client() as client:
        items = client.get("/v1/models", params={"kind": "world-model"}).json()["items"]
    wm = read_manifest(BASE).entry(WORLD_MODEL)
    assert wm is not None
    assert [(m["version"], m["base"]) for m in items] == [(wm.version, True)]
