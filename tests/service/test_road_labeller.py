"""The learned road labeller in the service: label source recorded and reported, the geometric fallback before any
labeller exists, the held-out gate, ingestion with the promoted labeller, and re-labelling that touches only the
samples another labeller (or the fallback) labelled. Real simulated drives, a real SQLite buffer, real training."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from replay.buffer import ReplayBuffer
from replay.db import session_factory
from service.errors import NotFoundError
from service.ingestion import file_sha256, ingest_into_buffer
from service.registry import ModelRegistry
from service.road_labeller import (
    ROAD_LABELLER,
    labelled_logs,
    labeller_root,
    promoted_labeller,
    relabel_buffer,
    train_road_labeller,
)
from service.runtime import open_buffer, open_runtime
from service.settings import Settings
from service.uploads import upload_key
from storage.seaweedfs import SeaweedServer
from tests.service.conftest import loop_settings


@dataclass(frozen=True)
class Drives:
    labelled: list[Path]
    unlabelled: Path


def _drive(path: Path, seed: int, **config: Any) -> Path:
    """A short simulated grid drive at ``path`` (``config`` over the small defaults)."""
    from sim.log import SimConfig, simulate_log

    small = {"world": "grid", "duration_s": 6.0, "beams": 16, "columns": 720, "moving_cars": 2, "size_m": 300.0}
    simulate_log(path, SimConfig(seed=seed, **{**small, **config}))
    return path


@pytest.fixture(scope="module")
def drives(tmp_path_factory: pytest.TempPathFactory) -> Drives:
    root = tmp_path_factory.mktemp("labeller-drives")
    labelled = [_drive(root / f"labelled-{seed}.mcap", seed) for seed in (11, 12)]
    return Drives(labelled, _drive(root / "unlabelled-13.mcap", 13, labels=False))


def _settings(tmp_path: Path, **labeller: object) -> Settings:
    # Poses from the simulator's odometry: these tests are about labels, and KISS-ICP (tested in tests/perception)
    # would be a third of their time, once per ingestion and re-labelling.
    return loop_settings(
        tmp_path,
        f"sqlite:///{tmp_path / 'pwm.db'}",
        perception={"odometry": "log"},
        road_labeller={"mode": "auto", "steps": 4, "batch": 2, "crop": 32, "every": 10, **labeller},
    )


def _registry(buffer: ReplayBuffer) -> ModelRegistry:
    return ModelRegistry(session_factory(buffer.engine))


def _sources(buffer: ReplayBuffer) -> dict[tuple[str, str | None], int]:
    return {(s.source, s.labeller_version): s.samples for s in buffer.stats().label_sources}


def _make_labeller(settings: Settings, registry: ModelRegistry, seed: int) -> str:
    """A real (briefly trained) labeller checkpoint, registered and promoted through the registry's own API,
    as `POST /v1/models/{version}/promote` would: the re-labelling tests need versions, not quality, so the net is
    the narrowest RoadNet (it classifies every frame of every re-labelled log)."""
    from perception.road_features import FEATURES, FeatureSpec
    from worldmodel.road_labeller.checkpoint import LabellerCheckpoint, save_labeller
    from worldmodel.road_labeller.network import RoadNetConfig
    from worldmodel.road_labeller.training import LabelledCells, LabellerTrainConfig, train_road_net

    spec = FeatureSpec()
    rng = np.random.default_rng(seed)
    cells = LabelledCells(
        rng.random((2, len(FEATURES), spec.side, spec.side)).astype(np.float16),
        (rng.random((2, spec.side, spec.side)) > 0.5).astype(np.uint8),
        np.ones((2, spec.side, spec.side), bool),
    )
    config = RoadNetConfig(widths=(2, 2))
    net = train_road_net(cells, LabellerTrainConfig(steps=1, batch=1, crop=16, seed=seed), config)
    ckpt = LabellerCheckpoint(config, spec, net.state_dict())
    version, folder = save_labeller(labeller_root(settings), ckpt)
    registry.register(ROAD_LABELLER, version, folder, "roadnet", auto_promote=False)
    registry.promote(version, ROAD_LABELLER)
    return version


def test_an_unlabelled_log_before_any_labeller_is_labelled_geometrically_and_says_so(
    tmp_path: Path, drives: Drives
) -> None:
    settings = _settings(tmp_path)
    with open_buffer(settings) as buffer:
        assert promoted_labeller(_registry(buffer), settings) is None
        report = ingest_into_buffer(drives.unlabelled, buffer, settings)
        labelled = ingest_into_buffer(drives.labelled[0], buffer, settings)
        assert report.labels == "geometric" and report.labeller_version is None and report.samples > 0
        assert labelled.labels == "labels"
        assert _sources(buffer) == {("geometric", None): report.samples, ("labels", None): labelled.samples}
        metas = buffer.get(buffer.ids()).metas
        assert {m.labels_source for m in metas} == {"geometric", "labels"}


def test_the_gate_rejects_a_labeller_that_does_not_beat_the_geometric_classifier(
    tmp_path: Path, drives: Drives
) -> None:
    settings = _settings(tmp_path, min_gain=1000.0)  # no labeller beats geometry by 1000 IoU points
    with open_runtime(settings) as rt:
        buffer, registry = rt.buffer, rt.registry
        for path in drives.labelled:
            ingest_into_buffer(path, buffer, settings)
        summary = train_road_labeller(rt)
        assert summary["promoted"] is False and "does not beat the geometric" in summary["reason"]
        version = registry.get(summary["version"], ROAD_LABELLER)
        assert version.status == "rejected" and registry.current(ROAD_LABELLER) is None
        held = version.metrics["held_out"]
        assert 0 <= held["learned"]["iou"] <= 100 and 0 <= held["geometric"]["iou"] <= 100
        assert held["learned"]["cells"] == held["geometric"]["cells"] > 0  # scored on the same held-out cells
        assert ingest_into_buffer(drives.unlabelled, buffer, settings).labels == "geometric"


def test_no_labelled_log_is_a_clear_error(tmp_path: Path, drives: Drives) -> None:
    settings = _settings(tmp_path)
    with open_runtime(settings) as rt:
        ingest_into_buffer(drives.unlabelled, rt.buffer, settings)
        with pytest.raises(NotFoundError, match="no labelled log"):
            train_road_labeller(rt)


def test_a_new_labeller_version_relabels_only_the_samples_it_affects(tmp_path: Path, drives: Drives) -> None:
    settings = _settings(tmp_path)
    with open_runtime(settings) as rt:
        buffer, registry = rt.buffer, rt.registry
        ingest_into_buffer(drives.labelled[0], buffer, settings)
        ingest_into_buffer(drives.unlabelled, buffer, settings)
        logs = {r.original_name: r.id for r in buffer.logs()}
        lab_ids = buffer.ids(log_id=logs[drives.labelled[0].name])
        unl_ids = buffer.ids(log_id=logs[drives.unlabelled.name])
        before = buffer.get(lab_ids + unl_ids)
        buffer.set_pseudo_gt(unl_ids[0], before.x_full[len(lab_ids)], "stage1-a")

        v1 = _make_labeller(settings, registry, seed=1)
        first = relabel_buffer(rt)
        assert first == {"version": v1, "logs": 1, "logs_missing": 0, "samples": len(unl_ids)}
        after = buffer.get(lab_ids + unl_ids)
        assert {m.labeller_version for m in after.metas[len(lab_ids) :]} == {v1}
        assert {m.labels_source for m in after.metas[len(lab_ids) :]} == {"learned"}
        np.testing.assert_array_equal(after.x_past[: len(lab_ids)], before.x_past[: len(lab_ids)])  # untouched
        assert buffer.stale_ids("stage1-a")[0] == lab_ids[0] and unl_ids[0] in buffer.stale_ids("stage1-a")
        assert relabel_buffer(rt)["samples"] == 0  # nothing stale: nothing to do

        v2 = _make_labeller(settings, registry, seed=2)
        assert v2 != v1
        assert relabel_buffer(rt)["samples"] == len(unl_ids)
        assert _sources(buffer) == {("labels", None): len(lab_ids), ("learned", v2): len(unl_ids)}
        assert buffer.ids() == sorted(lab_ids + unl_ids)  # same ids: re-labelled in place, nothing added
        assert buffer.check().ok


def test_ingestion_uses_the_promoted_labeller_and_records_its_version(
    tmp_path: Path, drives: Drives, capsys: pytest.CaptureFixture[str]
) -> None:
    settings = _settings(tmp_path)
    with open_buffer(settings) as buffer:
        registry = _registry(buffer)
        version = _make_labeller(settings, registry, seed=3)
        labeller = promoted_labeller(registry, settings)
        report = ingest_into_buffer(drives.unlabelled, buffer, settings, road_labeller=labeller)
        assert report.labels == "learned" and report.labeller_version == version
        assert _sources(buffer) == {("learned", version): report.samples}
        geometric = _settings(tmp_path, mode="geometric")
        assert promoted_labeller(registry, geometric) is None  # the setting turns the learned labeller off
    # pwm ingest --out-dir labels as the buffer does (found walking through the guide: it took the geometric
    # classifier whatever was promoted).
    from cli import main
    from tests.service.conftest import write_config

    config = write_config(settings, tmp_path / "pwm.yaml")
    assert main(["--config", str(config), "ingest", str(drives.unlabelled), "--out-dir", str(tmp_path / "npz")]) == 0
    assert f"labels learned {version}," in capsys.readouterr().out
    assert sorted((tmp_path / "npz").glob("*.npz"))


def test_cli_trains_the_labeller_and_refuses_world_model_flags(
    tmp_path: Path, drives: Drives, capsys: pytest.CaptureFixture[str]
) -> None:
    from cli import main

    settings = _settings(tmp_path)
    with open_buffer(settings) as buffer:
        ingest_into_buffer(drives.labelled[0], buffer, settings)
    config = tmp_path / "pwm.yaml"
    config.write_text(
        json.dumps(
            {
                "data_dir": str(tmp_path),
                "database_url": f"sqlite:///{tmp_path / 'pwm.db'}",
                "road_labeller": {"steps": 3, "batch": 2, "crop": 32, "every": 10},
            }
        )
    )
    args = ["--config", str(config), "train", "--stage", "road-labeller"]
    assert main([*args, "--log", str(drives.labelled[1]), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["train_logs"] + summary["held_out_logs"] == 2
    assert set(summary["held_out"]) == {"learned", "geometric", "current_iou"}
    assert main([*args, "--preset", "tiny"]) == 2
    assert "--preset do not apply to --stage road-labeller" in capsys.readouterr().err
    assert main([*args, "--log", str(drives.unlabelled)]) == 2
    assert "has no per-point labels" in capsys.readouterr().err


def test_the_idle_trigger_looks_at_most_once_per_interval(tmp_path: Path, drives: Drives) -> None:
    from service.jobs import JobQueue
    from service.road_labeller import LabellerTrigger

    settings = _settings(tmp_path, check_every_s=60.0)
    now = [0.0]
    with open_buffer(settings) as buffer:
        for path in drives.labelled:
            ingest_into_buffer(path, buffer, settings)
        registry = _registry(buffer)
        queue = JobQueue(session_factory(buffer.engine))
        trigger = LabellerTrigger(buffer, registry, queue, settings, clock=lambda: now[0])
        assert trigger.tick() is None  # labeller training waits for a first world model
        # A world model is promoted (a registry row is all the trigger reads of it).
        registry.register("world-model", "bev64-test", tmp_path, "bev64-cpu")
        now[0] = 30.0
        assert trigger.tick() is None  # due now, but the last look was 30 s ago
        assert queue.list(kind=ROAD_LABELLER) == []
        now[0] = 61.0
        job = trigger.tick()
        assert job is not None and job.kind == ROAD_LABELLER and job.payload["key"] == "train:2"


def test_label_source_weights_reject_unknown_sources_and_negative_weights(tmp_path: Path) -> None:
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="unknown label source"):
        loop_settings(tmp_path, "sqlite://", worldmodel={"label_source_weights": {"lidar": 1.0}})
    with pytest.raises(ValidationError, match="non-negative"):
        loop_settings(tmp_path, "sqlite://", worldmodel={"label_source_weights": {"geometric": -0.5}})
    ok = loop_settings(tmp_path, "sqlite://", worldmodel={"label_source_weights": {"geometric": 0.0}})
    assert ok.worldmodel.label_source_weights == {"geometric": 0.0}


def test_a_host_without_the_uploading_replicas_disk_trains_and_relabels_from_the_bucket(
    tmp_path: Path, drives: Drives, s3_url: str, seaweedfs: SeaweedServer
) -> None:
    """Hosts sharing a bucket: the logs were uploaded to (and ingested on) host A, whose recorded paths host B does
    not have; B's road labeller fetches them from the bucket's uploads/ as an ingestion job does."""
    storage = {
        "url": s3_url,
        "endpoint_url": seaweedfs.endpoint_url,
        "access_key_id": seaweedfs.access_key_id,
        "secret_access_key": seaweedfs.secret_access_key,
        "region": seaweedfs.region,
    }

    def host(name: str) -> Settings:
        return loop_settings(
            tmp_path / name,
            f"sqlite:///{tmp_path / 'pwm.db'}",
            perception={"odometry": "log"},
            road_labeller={"mode": "auto", "steps": 4, "batch": 2, "crop": 32, "every": 10},
            storage=storage,
        )

    settings_a, settings_b = host("host-a"), host("host-b")
    with open_runtime(settings_a) as rt_a:
        assert rt_a.uploads is not None
        for drive in [*drives.labelled, drives.unlabelled]:
            sha = file_sha256(drive)
            accepted = settings_a.upload_dir / upload_key(sha)  # where replica A checked it before the bucket
            accepted.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(drive, accepted)
            ingest_into_buffer(accepted, rt_a.buffer, settings_a)
            with accepted.open("rb") as stream:
                rt_a.uploads.put_stream(upload_key(sha), stream, expected_sha256=sha)
    shutil.rmtree(settings_a.upload_dir)  # host A's disk is not host B's

    with open_runtime(settings_b) as rt_b:
        assert rt_b.uploads is not None
        buffer, registry = rt_b.buffer, rt_b.registry
        assert labelled_logs(buffer, settings_b) == ([], [])  # the recorded paths are nowhere on this host
        looked = labelled_logs(buffer, settings_b, rt_b.uploads, fetch=False)
        assert len(looked[0]) + len(looked[1]) == 2 and not any(p.exists() for p in looked[0] + looked[1])
        without_bucket = replace(rt_b, uploads=None)
        with pytest.raises(NotFoundError, match="no labelled log"):
            train_road_labeller(without_bucket)
        summary = train_road_labeller(rt_b)
        assert summary["train_logs"] + summary["held_out_logs"] == 2
        assert sorted(p.name for p in settings_b.upload_dir.glob("*.mcap")) == sorted(
            upload_key(file_sha256(d)) for d in drives.labelled
        )  # fetched, checked against their sha256, into B's own upload folder

        version = _make_labeller(settings_b, registry, seed=4)
        unlabelled = next(r for r in buffer.logs() if r.sha256 == file_sha256(drives.unlabelled))
        unl_ids = buffer.ids(log_id=unlabelled.id)
        assert relabel_buffer(without_bucket)["logs_missing"] == 1  # without the bucket: no file
        relabelled = relabel_buffer(rt_b)
        assert relabelled == {"version": version, "logs": 1, "logs_missing": 0, "samples": len(unl_ids)}
        assert _sources(buffer)[("learned", version)] == len(unl_ids)


def _second_unlabelled(tmp_path: Path) -> Path:
    return _drive(tmp_path / "unlabelled-14.mcap", 14, labels=False)


def test_relabelling_stops_between_logs_when_asked_and_the_next_pass_does_the_rest(
    tmp_path: Path, drives: Drives
) -> None:
    # Issue 31: a re-labelling pass re-ingests every stale log and used to run to its end, so an upload (or a
    # job orphaned by a frozen worker) waited for all of them. Asked between logs, never before the first.
    settings = _settings(tmp_path)
    with open_runtime(settings) as rt:
        ingest_into_buffer(drives.unlabelled, rt.buffer, settings)
        ingest_into_buffer(_second_unlabelled(tmp_path), rt.buffer, settings)
        version = _make_labeller(settings, rt.registry, seed=1)
        asked: list[int] = []

        def stop() -> bool:
            asked.append(len(rt.buffer.relabel_stale_logs(version)))
            return True

        reported: list[tuple[int, int]] = []
        first = relabel_buffer(rt, should_stop=stop, on_progress=lambda done, total: reported.append((done, total)))
        assert first["stopped"] is True and first["logs"] == 1, first
        assert asked == [1]  # asked once, after the first log was done
        assert reported == [(0, 2), (1, 2)]  # its last report says the one log it did (was 0 done)
        assert len(rt.buffer.relabel_stale_logs(version)) == 1
        rest = relabel_buffer(rt, should_stop=lambda: False)
        assert "stopped" not in rest and rest["logs"] == 1 and rest["samples"] > 0
        assert rt.buffer.relabel_stale_logs(version) == []
        assert {source for source, _ in _sources(rt.buffer)} == {"learned"}
        assert rt.buffer.check().ok


def test_a_labeller_job_gives_way_once_during_its_training_then_trains_and_relabels_to_the_end(
    tmp_path: Path, drives: Drives
) -> None:
    # Issue 31 (seen in `make run`): an upload waited 1 min 42 s behind a labeller job's collection and training,
    # which asked whether to give way only before it began. Now it asks as it goes, and gives way once.
    from service.handlers import handle_road_labeller
    from service.job_payloads import RoadLabellerPayload
    from service.jobs import JobKind
    from service.worker import YIELDS, JobContext, JobYieldedError, yields_of

    settings = _settings(tmp_path)
    with open_runtime(settings) as rt:
        for path in drives.labelled:
            ingest_into_buffer(path, rt.buffer, settings)
        job = rt.queue.enqueue(JobKind.ROAD_LABELLER, RoadLabellerPayload(key="train:test").dump())
        asked: list[str] = []

        def context(waiting_from: int) -> JobContext:
            held = rt.queue.get(job.id)

            def upload_waiting() -> bool:
                asked.append(str(held.progress.get("stage", "")))
                return len(asked) >= waiting_from

            return JobContext(held, settings, rt.queue, "w", _urgent=upload_waiting)

        assert rt.queue.claim("w", [JobKind.ROAD_LABELLER], lease_s=60) is not None
        with pytest.raises(JobYieldedError, match="gave way to queued ingestion at train 1 of 4"):
            handle_road_labeller(context(waiting_from=3), rt)  # the upload arrives once both logs are collected
        assert rt.registry.current(ROAD_LABELLER) is None  # nothing half-trained was registered
        rt.queue.release(job.id, "w", progress={YIELDS: 1})
        again = rt.queue.claim("w", [JobKind.ROAD_LABELLER], lease_s=60)
        assert again is not None and yields_of(again) == 1
        asked.clear()
        result = handle_road_labeller(context(waiting_from=1), rt)  # uploads keep waiting: it trains all the same
        assert result["promoted"] in (True, False) and result["train_logs"] >= 1 and result["version"]
        assert asked == []  # gave way once: not asked again during the training
