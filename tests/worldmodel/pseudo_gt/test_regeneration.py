"""Stage 1 through the service: training from a real replay buffer, registration, and versioned regeneration
of x_star (idempotent, stale tracking, bad blobs skipped) on a real SQLite file and a real PostgreSQL."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import select

from perception.sample import BevSample, SampleMeta
from replay.schema import SampleRow
from service.runtime import Runtime, open_runtime
from service.settings import Settings, load_settings
from service.training import TrainRequest
from worldmodel.pseudo_gt import PseudoGroundTruth, Stage1Config, train_stage1
from worldmodel.pseudo_gt.config import StructureConfig, TextureConfig, TrainConfig

from .toy_worlds import ToySource, toy_pairs

pytest.importorskip("replay.buffer", reason="replay.buffer is not there yet")

GRID = 64  # the smallest grid the buffer accepts
SMALL = Stage1Config(
    structure=StructureConfig(grid_size=GRID, base_width=4, max_width=16, code_dim=32, z_dim=8, n_modes=4),
    texture=TextureConfig(grid_size=GRID, gen_width=4, gen_depth=2, disc_width=4, disc_depth=2, max_width=16),
    train=TrainConfig(structure_steps=2, texture_steps=2, structure_batch=4, texture_batch=4),
)
N_SAMPLES = 6


@pytest.fixture(scope="module")
def stage1_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small stage-1 checkpoint trained on toy worlds, shared by the regeneration tests."""
    x_past, x_full, _ = toy_pairs(8, GRID, seed=1)
    root = tmp_path_factory.mktemp("stage1")
    return train_stage1(ToySource(x_past, x_full), SMALL, root, score_states=4).path


def _samples(n: int, seed: int) -> list[BevSample]:
    x_past, x_full, _ = toy_pairs(n, GRID, seed=seed)
    return [
        BevSample(
            x_past=x_past[i],
            x_full=x_full[i],
            trajectory=np.zeros((4, 3), np.float32),
            meta=SampleMeta("toy", i, 1_000 * i, (float(i), 0.0, 0.0), "labels", "log"),
        )
        for i in range(n)
    ]


def _settings(data_dir: Path, url: str, **overrides: Any) -> Settings:
    # Two training steps need no 256 holdout pairs to rank the prior modes (the product's count): that scoring
    # would be nearly all of a service training's time here; its quality has its own tests.
    pseudo_gt = {"mode_score_states": 4, **overrides.pop("pseudo_gt", {})}
    return load_settings(
        None,
        data_dir=data_dir,
        database_url=url,
        worldmodel={"device": "cpu"},
        pseudo_gt=pseudo_gt,
        # The toy log trains (no split held out of it), and no continual round runs here to need a validation one.
        replay={"val_fraction": 0.0, "seed": 0},
        scheduler={"enabled": False},
        **overrides,
    )


@contextmanager
def _filled_runtime(settings: Settings) -> Iterator[tuple[Runtime, list[int]]]:
    """The settings' runtime, its buffer holding ``N_SAMPLES`` toy samples of one log, and their ids; closed when
    the block ends."""
    with open_runtime(settings) as rt:
        log = rt.buffer.register_log("ab" * 32, "toy.mcap", 123)
        ids = rt.buffer.add(log.id, _samples(N_SAMPLES, seed=2))
        yield rt, list(ids)


def test_regeneration_writes_versioned_x_star_and_a_second_stale_run_writes_nothing(
    data_dir: Path, db_url: str, stage1_folder: Path
) -> None:
    from service.pseudo_gt import regenerate

    settings = _settings(data_dir, db_url)
    with _filled_runtime(settings) as (rt, ids):
        buffer = rt.buffer
        model = PseudoGroundTruth.load(stage1_folder)
        assert sorted(buffer.stale_ids(model.version)) == sorted(ids)
        updates: list[dict[str, Any]] = []

        first = regenerate(rt, version=str(stage1_folder), on_progress=updates.append)
        assert first["version"] == model.version
        assert (first["candidates"], first["processed"], first["skipped"]) == (N_SAMPLES, N_SAMPLES, [])
        assert updates[-1] == {"stage": "pseudo-gt", "phase": "regenerate", "done": N_SAMPLES, "total": N_SAMPLES}
        assert list(buffer.stale_ids(model.version)) == []

        batch = buffer.get(ids)
        expected = model.fill(np.asarray(batch.x_full, np.float32))
        # x_target is now x_star, stored at the buffer's 8-bit precision (steps of 1/254).
        np.testing.assert_allclose(np.asarray(batch.x_target), expected, atol=0.5 / 254 + 1e-6)

        second = regenerate(rt, version=str(stage1_folder))
        assert (second["candidates"], second["processed"]) == (0, 0)

        again = regenerate(rt, mode="all", version=str(stage1_folder))
        assert (again["candidates"], again["processed"]) == (N_SAMPLES, N_SAMPLES)
        np.testing.assert_array_equal(np.asarray(buffer.get(ids).x_target), np.asarray(batch.x_target))
        assert sorted(buffer.stale_ids("another-version")) == sorted(ids)


def test_missing_and_corrupt_blobs_are_reported_and_skipped_not_fatal(
    data_dir: Path, sqlite_url: str, stage1_folder: Path
) -> None:
    from replay.blobs import BlobStore
    from replay.db import make_engine, session_factory
    from replay.schema import SampleRow
    from service.pseudo_gt import regenerate

    settings = _settings(data_dir, sqlite_url)
    with _filled_runtime(settings) as (rt, ids):
        buffer = rt.buffer
        engine = make_engine(sqlite_url)
        with session_factory(engine)() as session:
            keys = dict(session.execute(select(SampleRow.id, SampleRow.blob_key).where(SampleRow.id.in_(ids))).all())
        engine.dispose()
        store = BlobStore(settings.blob_dir)
        missing, corrupt = ids[1], ids[3]
        store.path(keys[missing]).unlink()
        path = store.path(keys[corrupt])
        path.write_bytes(path.read_bytes()[:40] + b"\x00garbage")

        report = regenerate(rt, version=str(stage1_folder))
        assert report["processed"] == N_SAMPLES - 2
        assert sorted(item["id"] for item in report["skipped"]) == sorted([missing, corrupt])
        assert all(item["reason"] for item in report["skipped"])
        version = PseudoGroundTruth.load(stage1_folder).version
        assert sorted(buffer.stale_ids(version)) == sorted([missing, corrupt])  # retried next time


def test_service_training_registers_promotes_and_fine_tunes_from_a_version(data_dir: Path, sqlite_url: str) -> None:
    from service.pseudo_gt import regenerate
    from service.pseudo_gt import train_stage1 as service_train

    settings = _settings(data_dir, sqlite_url, pseudo_gt={"structure_batch": 2, "texture_batch": 2})
    with _filled_runtime(settings) as (rt, ids):
        registry = rt.registry
        updates: list[dict[str, Any]] = []
        first = service_train(rt, TrainRequest(steps=1), on_progress=updates.append)
        assert Path(first["path"]).is_dir() and first["parent"] is None
        assert set(first["losses"]) >= {"structure", "texture_mse"}
        assert np.isfinite(first["losses"]["structure"])
        assert {u["phase"] for u in updates} == {"structure", "texture"}
        assert updates[-1]["step"] == updates[-1]["steps"] == 1

        second = service_train(rt, TrainRequest(steps=1, init_from=first["version"]))
        assert second["parent"] == first["version"] and second["version"] != first["version"]
        promoted = registry.current("pseudo-gt")
        assert promoted is not None and promoted.version == second["version"]
        assert {m.version for m in registry.list("pseudo-gt")} == {first["version"], second["version"]}

        report = regenerate(rt)  # the promoted version by default
        assert report["version"] == second["version"] and report["processed"] == len(ids)


def test_cli_regenerate_prints_one_json_report(
    data_dir: Path, sqlite_url: str, stage1_folder: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from cli import main

    settings = _settings(data_dir, sqlite_url)
    with _filled_runtime(settings) as (_, ids):
        pass  # the command opens the buffer itself
    argv = ["--data-dir", str(data_dir), "--database-url", sqlite_url, "pseudo-gt", "regenerate"]
    assert main([*argv, "--model-version", str(stage1_folder), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert (report["mode"], report["processed"], report["skipped"]) == ("stale", len(ids), [])

    # Another data folder with no stage-1 model at all: one line and exit code 2.
    other = data_dir / "empty"
    other.mkdir()
    assert main(["--data-dir", str(other), "pseudo-gt", "regenerate", "--all"]) == 2
    assert "no pseudo-ground-truth model" in capsys.readouterr().err


def test_service_settings_reach_stage1_restarts_averaging_and_snapshot_selection(
    data_dir: Path, sqlite_url: str
) -> None:
    from service.pseudo_gt import train_stage1 as service_train

    pseudo_gt = {
        "structure_batch": 2,
        "texture_batch": 2,
        "structure_restarts": 2,
        "texture_ema": 0.5,
        "texture_select_every": 1,
    }
    settings = _settings(data_dir, sqlite_url, pseudo_gt=pseudo_gt)
    with _filled_runtime(settings) as (rt, _):
        buffer = rt.buffer
        val_log = buffer.register_log("cd" * 32, "val.mcap", 456, split="val")
        buffer.add(val_log.id, _samples(4, seed=8))  # the holdout the candidates and snapshots are scored on
        result = service_train(rt, TrainRequest(steps=2))
        folder = Path(result["path"])
        state = json.loads((folder / "state.json").read_text())
        assert len(state["structure_candidate_scores"]) == 2
        assert [step for step, _ in state["texture_snapshot_scores"]] == [1, 2]
        assert (folder / "generator-raw.safetensors").is_file()
        assert result["mode"] == state["mode"]
        # Holdout draws score models; they are not training use, so the val split stays never sampled.
        val_ids = buffer.ids(split="val")
        with buffer.engine.connect() as conn:
            counts = conn.execute(select(SampleRow.times_sampled).where(SampleRow.id.in_(val_ids))).scalars()
            assert len(val_ids) == 4 and set(counts) == {0}
