"""The retention policy (issue 31, the data folder's size): finished rounds' run folders go, and of each kind only the
promoted version, the shipped base, the best promoted one, those a live job names and the newest ``keep_versions``
others stay, on the local disk and in the bucket; a pruned version's row stays, and reading or rolling back to it is
refused with a clear error."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from service.errors import ConflictError
from service.job_payloads import EvaluatePayload
from service.jobs import JobKind
from service.model_folders import MODELS
from service.registry import WORLD_MODEL, PrunedModelError, is_pruned
from service.retention import apply_retention
from service.runtime import Runtime, open_runtime
from storage import ObjectStore
from tests.service.conftest import loop_settings
from worldmodel.checkpoint_folder import FOLDER_MANIFEST


@pytest.fixture
def rt(data_dir: Path, db_url: str) -> Iterator[Runtime]:
    settings = loop_settings(
        data_dir,
        db_url,
        scheduler={"enabled": False},
        retention={"keep_versions": 1},
        storage={"url": f"file://{data_dir / 'bucket'}"},
    )
    runtime = open_runtime(settings, with_buffer=False)
    yield runtime
    runtime.close()


def _register(rt: Runtime, version: str, gate: float | None = None) -> Path:
    folder = rt.settings.checkpoint_dir / WORLD_MODEL / version
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(f'{{"v": "{version}"}}')
    (folder / "ema.safetensors").write_bytes(version.encode() * 1000)
    metrics = {"eval": {"gate": {"mean_unobserved@2": gate}}} if gate is not None else {}
    rt.registry.register(WORLD_MODEL, version, folder, "tiny", metrics, auto_promote=False)
    return folder


def _stored(rt: Runtime, version: str) -> set[str]:
    assert rt.registry.folders is not None
    return {o.key for o in rt.registry.folders.store.child(f"{MODELS}/{WORLD_MODEL}/{version}").list()}


def test_old_versions_are_pruned_and_the_needed_ones_kept(rt: Runtime) -> None:
    # wm-1 scored best when it was promoted; wm-2..wm-5 were promoted in turn, wm-6 rejected, wm-7 awaits its
    # evaluation, wm-8 is rejected but a queued job names it.
    _register(rt, "wm-1", gate=90.0)
    for n in range(2, 9):
        _register(rt, f"wm-{n}", gate=10.0)
    for n in range(1, 6):
        rt.registry.promote(f"wm-{n}", WORLD_MODEL)
    rt.registry.reject("wm-6", WORLD_MODEL, reason="worse")
    rt.registry.reject("wm-8", WORLD_MODEL, reason="worse")
    rt.queue.enqueue(JobKind.EVALUATE, EvaluatePayload(round=7, version="wm-7").dump(), unique_on="version")
    rt.queue.enqueue(JobKind.EVALUATE, EvaluatePayload(round=8, version="wm-8").dump(), unique_on="version")

    report = apply_retention(rt)

    # Kept: the promoted wm-5, the best wm-1, the candidate wm-7, wm-8 (a queued job), and the one other used last:
    # wm-4, promoted after wm-6 was registered.
    assert sorted(report.versions) == [f"{WORLD_MODEL}/wm-{n}" for n in (2, 3, 6)]
    assert report.freed_bytes == sum(len(f"wm-{n}".encode() * 1000) + len(f'{{"v": "wm-{n}"}}') for n in (2, 3, 6))
    root = rt.settings.checkpoint_dir / WORLD_MODEL
    assert sorted(p.name for p in root.iterdir()) == [f"wm-{n}" for n in (1, 4, 5, 7, 8)]
    for n in (2, 3, 6):
        assert _stored(rt, f"wm-{n}") == set()  # the bucket's copy is gone too
    for n in (1, 4, 5, 7, 8):
        assert _stored(rt, f"wm-{n}") == {"config.json", "ema.safetensors", FOLDER_MANIFEST}
    statuses = {v.version: (v.status, is_pruned(v)) for v in rt.registry.list(WORLD_MODEL)}
    assert statuses == {
        "wm-1": ("retired", False),
        "wm-2": ("retired", True),  # the row stays, with its status, marked pruned
        "wm-3": ("retired", True),
        "wm-4": ("retired", False),
        "wm-5": ("promoted", False),
        "wm-6": ("rejected", True),
        "wm-7": ("candidate", False),
        "wm-8": ("rejected", False),
    }
    # Reading a pruned version's folder, or rolling back to it, is refused with a clear error; a kept one is fine.
    with pytest.raises(PrunedModelError, match="wm-3 was pruned"):
        rt.registry.get("wm-3", WORLD_MODEL)
    assert rt.registry.get("wm-3", WORLD_MODEL, local=False).metrics["pruned"]["freed_bytes"] > 0
    with pytest.raises(PrunedModelError, match="retention.keep_versions"):
        rt.registry.promote("wm-3", WORLD_MODEL)
    assert rt.registry.promote("wm-1", WORLD_MODEL).status == "promoted"  # a rollback to a kept version
    current = rt.registry.current(WORLD_MODEL)
    assert current is not None and current.version == "wm-1"
    # The promoted version is never marked pruned. After the rollback wm-5 is retired and was used last, so wm-4
    # goes; then nothing more.
    with pytest.raises(ConflictError, match="promoted"):
        rt.registry.mark_pruned("wm-1", WORLD_MODEL, 0)
    assert apply_retention(rt).versions == [f"{WORLD_MODEL}/wm-4"]
    assert apply_retention(rt).versions == []


def test_a_rounds_run_folder_stays_while_its_job_can_resume(rt: Runtime) -> None:
    _register(rt, "wm-1")
    rounds = rt.settings.checkpoint_dir / WORLD_MODEL / "rounds"
    jobs = [rt.queue.enqueue(JobKind.FINE_TUNE, {"round": n}, unique_on="round") for n in (1, 2)]
    runs = [rounds / f"round-{n:04d}-job-{job.id}" / "step-00000002" for n, job in zip((1, 2), jobs, strict=True)]
    for run in runs:
        run.mkdir(parents=True)
        (run / "optimizer.safetensors").write_bytes(b"\0" * 4096)
    claimed = rt.queue.claim("w1", [JobKind.FINE_TUNE], lease_s=60.0)
    assert claimed is not None and claimed.id == jobs[0].id
    rt.queue.release(claimed.id, "w1")  # it yielded to an upload: queued again, and resumes from its run folder
    assert apply_retention(rt).runs == []
    assert all(run.is_dir() for run in runs)

    first = rt.queue.claim("w1", [JobKind.FINE_TUNE], lease_s=60.0)
    second = rt.queue.claim("w1", [JobKind.FINE_TUNE], lease_s=60.0)
    assert first is not None and second is not None
    rt.queue.finish(first.id, "w1", {"version": "wm-1"})
    rt.queue.fail(second.id, "w1", "out of memory")  # a failed job keeps its own, for a retry to resume
    report = apply_retention(rt)
    assert report.runs == [str(runs[0].parent)] and report.freed_bytes == 4096
    assert not runs[0].parent.exists() and runs[1].is_dir()
    assert [p.name for p in rounds.iterdir()] == [runs[1].parent.name]


def test_pruning_a_version_in_a_bucket_removes_its_objects(object_store: ObjectStore, tmp_path: Path) -> None:
    from service.model_folders import ModelFolders

    folders = ModelFolders(object_store, tmp_path / "checkpoints")
    source = tmp_path / "wm-1"
    source.mkdir()
    (source / "config.json").write_text("{}")
    (source / "ema.safetensors").write_bytes(b"w" * (9 * 1024 * 1024))  # a multipart upload on S3
    folders.publish(WORLD_MODEL, "wm-1", source)
    folders.publish(WORLD_MODEL, "wm-2", source)
    assert folders.delete(WORLD_MODEL, "wm-1") == 3
    assert list(object_store.child(f"{MODELS}/{WORLD_MODEL}/wm-1").list()) == []
    assert not object_store.exists(f"{MODELS}/{WORLD_MODEL}/wm-1/{FOLDER_MANIFEST}")
    # A host asking for it afterwards finds no version rather than part of one; the other version is whole.
    assert folders.local(WORLD_MODEL, "wm-1", str(tmp_path / "gone")) == tmp_path / "gone"
    assert (folders.local(WORLD_MODEL, "wm-2", "") / "ema.safetensors").stat().st_size == 9 * 1024 * 1024
    assert folders.delete(WORLD_MODEL, "wm-1") == 0


def test_a_killed_writers_stale_temporary_is_removed_and_a_live_one_kept(rt: Runtime) -> None:
    """A worker SIGKILLed while writing a checkpoint leaves ``.tmp-step-...`` (a whole checkpoint's bytes) that no
    later write reuses; the fault benchmark found one after a kill during publishing. Retention removes such a
    temporary once it is an hour old, and never one still being written."""
    import os
    import time

    from durable.atomic import TMP_PREFIX
    from service.retention import STALE_TEMP_S

    root = rt.settings.checkpoint_dir
    crashed = root / "world-model" / "rounds" / "round-0003-job-9" / f"{TMP_PREFIX}step-00000004-4242-deadbeef"
    crashed.mkdir(parents=True)
    (crashed / "model.safetensors").write_bytes(b"\0" * 4096)
    live = root / "pseudo-gt" / f"{TMP_PREFIX}v1-4343-cafef00d"
    live.mkdir(parents=True)
    (live / "model.safetensors").write_bytes(b"\0" * 100)
    old = time.time() - STALE_TEMP_S - 60
    for path in (crashed, crashed / "model.safetensors", live):
        os.utime(path, (old, old))  # the live one's folder is old too, but a file in it changed just now

    report = apply_retention(rt)

    assert not crashed.exists() and crashed.parent.is_dir()  # the run folder itself is retention's other rule's
    assert (live / "model.safetensors").is_file()
    assert report.freed_bytes >= 4096 and report.temporaries == [str(crashed)]
