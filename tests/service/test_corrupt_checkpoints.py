"""Corrupt stored checkpoints (issue 31): the stored copy every other host downloads is checked before a promotion,
and a corrupt one is quarantined rather than promoted; a promoted version whose stored copy turns out corrupt is
quarantined by the host that fails to download it, and the registry falls back to the newest earlier promoted
version that verifies (finally the shipped base), so a server started afterwards has a model to serve."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from replay.db import make_engine, session_factory
from replay.migrate import upgrade
from service.assembly import build_worker
from service.errors import ConflictError
from service.job_payloads import FineTunePayload
from service.jobs import JobKind
from service.model_folders import MODELS, ModelFolders
from service.registry import WORLD_MODEL, CorruptModelError, ModelRegistry
from service.serving import SamplingService
from service.wire_state import stacked_state
from storage import LocalStore, ObjectStore
from tests.api.conftest import Checkpoint, partial_road, train_tiny
from tests.service.conftest import loop_settings
from tests.service.test_idle_training import _fill


def _corrupt(store: ObjectStore, version: str, suffix: str = ".safetensors") -> str:
    """Flip one byte of one stored file of ``version`` (as the fault benchmark does); the file's name."""
    stored = store.child(f"{MODELS}/{WORLD_MODEL}/{version}")
    name = next(o.key for o in stored.list() if o.key.endswith(suffix))
    bad = bytearray(stored.get(name))
    bad[len(bad) // 2] ^= 0xFF
    stored.put(name, bytes(bad))
    return name


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory: pytest.TempPathFactory) -> tuple[Checkpoint, Checkpoint]:
    root = tmp_path_factory.mktemp("corrupt-checkpoints")
    return train_tiny(root / "a", seed=0), train_tiny(root / "b", seed=1)


def _registry(url: str, store: ObjectStore, root: Path) -> ModelRegistry:
    engine = make_engine(url)
    upgrade(engine)
    return ModelRegistry(session_factory(engine), ModelFolders(store, root))


def _folder(path: Path, seed: int) -> Path:
    path.mkdir(parents=True)
    (path / "config.json").write_text(f'{{"seed": {seed}}}')
    (path / "model.safetensors").write_bytes(bytes(range(256)) * (8 + seed))
    return path


def test_a_round_does_not_promote_a_candidate_whose_stored_copy_is_corrupt(data_dir: Path, sqlite_url: str) -> None:
    settings = loop_settings(
        data_dir, sqlite_url, scheduler={"enabled": False}, storage={"url": f"file://{data_dir / 'bucket'}"}
    )
    worker, rt = build_worker(settings, name="gate", policy=False)
    try:
        assert rt.registry.folders is not None
        _fill(rt, train=8, val=4)
        payload = FineTunePayload(round=1, since_seq=0, until_seq=0, reason="test round", idle=False)
        rt.queue.enqueue(JobKind.FINE_TUNE, payload.dump(), unique_on="round")
        worker.run(max_jobs=1)  # the fine-tune: the candidate is published and registered, its evaluation queued
        (candidate,) = rt.registry.list(WORLD_MODEL)
        name = _corrupt(rt.registry.folders.store, candidate.version)
        worker.run(until_idle=True)  # the evaluation, on the host whose own copy is sound

        evaluate = rt.queue.recent(newest_first=True)[0]
        assert evaluate.kind == JobKind.EVALUATE and evaluate.status == "done", (evaluate.status, evaluate.error)
        assert evaluate.result["outcome"] == "quarantined"
        assert name in str(evaluate.result["reason"]) and "sha256" in str(evaluate.result["reason"])
        assert rt.registry.current(WORLD_MODEL) is None  # never served: nothing else was promoted
        refused = rt.registry.get(candidate.version, WORLD_MODEL, local=False)
        assert refused.status == "quarantined" and refused.promoted_at is None
        assert name in refused.metrics["quarantined"]["reason"]
        assert refused.metrics["eval"]["decision"] == "quarantine"
        with pytest.raises(ConflictError):  # nor later, by hand
            rt.registry.promote(candidate.version, WORLD_MODEL)
    finally:
        rt.close()


def test_quarantining_the_promoted_version_falls_back_to_the_newest_earlier_one_that_verifies(
    tmp_path: Path, sqlite_url: str
) -> None:
    store = LocalStore(tmp_path / "bucket")
    trainer = _registry(sqlite_url, store, tmp_path / "a")
    base = trainer.register(
        WORLD_MODEL, "wm-base", _folder(tmp_path / "pkg" / "wm-base", 0), "tiny", metrics={"base": {"shipped": True}}
    )
    for seed in (1, 2, 3):
        trainer.register(WORLD_MODEL, f"wm-{seed}", _folder(tmp_path / "a" / f"wm-{seed}", seed), "tiny")
        trainer.promote(f"wm-{seed}")
    _corrupt(store, "wm-3")
    _corrupt(store, "wm-2", suffix="config.json")

    replica = _registry(sqlite_url, store, tmp_path / "b")
    with pytest.raises(CorruptModelError, match="wm-3"):
        replica.current(WORLD_MODEL)  # the download fails its sha256: quarantined, and wm-1 promoted instead
    current = replica.current(WORLD_MODEL)
    assert current is not None and current.version == "wm-1"
    assert current.metrics["restored"]["instead_of"] == "wm-3"
    assert (Path(current.path) / "model.safetensors").read_bytes() == bytes(range(256)) * 9
    statuses = {m.version: m.status for m in replica.list(WORLD_MODEL)}
    assert statuses == {"wm-base": "retired", "wm-1": "promoted", "wm-2": "quarantined", "wm-3": "quarantined"}

    # wm-1 rots too: nothing stored verifies, so the shipped base (every host has it) is promoted.
    _corrupt(store, "wm-1")
    outcome = trainer.quarantine("wm-1", WORLD_MODEL, reason="bit rot")
    assert outcome.restored is not None and outcome.restored.version == base.version
    assert [m.version for m in trainer.list(WORLD_MODEL) if m.status == "promoted"] == [base.version]


def test_a_server_started_on_a_corrupt_promoted_version_serves_the_earlier_one(
    tmp_path: Path, sqlite_url: str, tiny_models: tuple[Checkpoint, Checkpoint]
) -> None:
    first, second = tiny_models
    store = LocalStore(tmp_path / "bucket")
    trainer = _registry(sqlite_url, store, tmp_path / "trainer")
    trainer.register(WORLD_MODEL, first.version, first.path, "tiny")
    trainer.register(WORLD_MODEL, second.version, second.path, "tiny")
    trainer.promote(second.version)
    _corrupt(store, second.version)

    async def scenario() -> tuple[str | None, str | None, bool]:
        service = SamplingService(_registry(sqlite_url, store, tmp_path / "api"))
        await service.start(watch=False)  # the promoted version fails its sha256 on download: quarantined
        try:
            refused = service.status().last_error
            await service.refresh()  # the next look at the registry (a poll period later under the watcher)
            result = await service.sample(stacked_state(partial_road()), 1, seed=0)
            return refused, result.model_version, service.ready
        finally:
            await service.stop()

    refused, served, ready = asyncio.run(scenario())
    assert refused is not None and second.version in refused and "quarantined" in refused
    assert ready and served == first.version
    current = trainer.current(WORLD_MODEL, local=False)
    assert current is not None and current.version == first.version  # the served version is the promoted one
    assert trainer.get(second.version, local=False).status == "quarantined"
