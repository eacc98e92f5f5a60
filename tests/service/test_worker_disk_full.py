"""A worker whose disk fills (issue 31), on a real small filesystem. While it publishes a checkpoint: the job goes back
to the queue uncounted, nothing half-published or registered, the promoted model unchanged; once space is freed
the same job publishes from the checkpoint it had written, without training again. While it ingests: the log waits
queued (not failed) and, once space is freed, holds each of its samples once."""

from __future__ import annotations

import threading
from pathlib import Path

from sqlalchemy import func, select

from durable import TMP_PREFIX
from replay.queries import log_record
from replay.schema import SampleRow
from service.assembly import build_worker
from service.embedded import queue_local_log
from service.job_payloads import FineTunePayload
from service.jobs import JobKind
from service.registry import WORLD_MODEL
from service.retention import folder_bytes
from service.training import world_model_root
from service.worker import POSTPONED, POSTPONED_BECAUSE
from tests.service.conftest import SimLogs, loop_settings, wait_for
from tests.service.test_idle_training import _fill, _train
from tests.small_disk import small_disk


def test_a_checkpoint_publish_into_a_full_disk_is_postponed_and_resumes_once_space_is_freed(tmp_path: Path) -> None:
    with small_disk(tmp_path / "disk", 96 * 2**20) as disk:
        # The data folder on the small disk; the database beside it, as a PostgreSQL server's would be.
        settings = loop_settings(
            disk.path, f"sqlite:///{tmp_path / 'pwm.db'}", scheduler={"checkpoint_every": 10_000, "enabled": False}
        )
        worker, rt = build_worker(settings, name="full-worker", policy=False)
        stop = threading.Event()
        thread = threading.Thread(target=worker.run, kwargs={"stop": stop}, daemon=True)
        try:
            _fill(rt)
            parent, parent_path = _train(rt, 2, tmp_path / "parent")
            rt.registry.register(WORLD_MODEL, parent, parent_path, "tiny")  # promoted: the round's parent
            payload = FineTunePayload(round=1, since_seq=0, until_seq=0, reason="idle round", idle=True)
            tune = rt.queue.enqueue(JobKind.FINE_TUNE, payload.dump(), unique_on="round")
            # Room for the run's final checkpoint (weights, EMA and optimizer state, the parent's size), not for its
            # published copy beside it (config, EMA and state: about a quarter of that).
            disk.fill(leave_bytes=folder_bytes(parent_path) * 9 // 8)
            thread.start()

            postponed = wait_for(
                lambda: (j := rt.queue.get(tune.id)).status == "queued" and j.progress.get(POSTPONED) and j,
                60,
                "the fine-tune to meet the full disk",
            )
            assert postponed.error is None and postponed.attempts == 0  # not a failure, not an attempt
            because = postponed.progress[POSTPONED_BECAUSE]
            assert because.startswith("disk full: ") and "step-00000004" in because  # copying the final checkpoint
            assert [m.version for m in rt.registry.list(WORLD_MODEL)] == [parent]
            current = rt.registry.current(WORLD_MODEL)
            assert current is not None and current.version == parent
            root = world_model_root(settings)
            published = [p for p in root.iterdir() if p.is_dir() and p.name not in ("rounds", "runs")]
            assert published == [] and not list(root.rglob(f"{TMP_PREFIX}*"))  # nothing half-published

            disk.free()
            done = wait_for(
                lambda: (j := rt.queue.get(tune.id)).status in ("done", "failed") and j, 60, "the fine-tune to end"
            )
            assert done.status == "done", done.error
            assert done.result["steps_run"] == 0  # published from the checkpoint it wrote before the disk filled
            version = done.result["version"]
            assert {m.version: m.status for m in rt.registry.list(WORLD_MODEL)} == {
                parent: "promoted",
                version: "candidate",
            }
            published_dir, run_step = Path(done.result["path"]), next(root.glob("rounds/*/step-*"))
            names = sorted(p.name for p in published_dir.iterdir() if p.is_file())
            assert names == ["config.json", "ema.safetensors", "state.json"]  # what serving and --init-from read
            assert (published_dir / "ema.safetensors").read_bytes() == (run_step / "ema.safetensors").read_bytes()
        finally:
            stop.set()
            thread.join(timeout=30)
            rt.close()


def test_an_ingestion_into_a_full_disk_waits_queued_and_stores_each_sample_once_after(
    tmp_path: Path, sim_logs: SimLogs
) -> None:
    with small_disk(tmp_path / "disk", 64 * 2**20) as disk:
        settings = loop_settings(disk.path, f"sqlite:///{tmp_path / 'pwm.db'}", scheduler={"enabled": False})
        worker, rt = build_worker(settings, name="full-worker", policy=False)
        stop = threading.Event()
        thread = threading.Thread(target=worker.run, kwargs={"stop": stop}, daemon=True)
        try:
            log_id, job_id, _ = queue_local_log(rt, sim_logs.train[0])
            disk.fill()  # the log is stored; its samples' blobs find no room
            thread.start()

            postponed = wait_for(
                lambda: (j := rt.queue.get(job_id)).status == "queued" and j.progress.get(POSTPONED) and j,
                60,
                "the ingestion to meet the full disk",
            )
            assert postponed.error is None and postponed.attempts == 0
            record = log_record(rt.factory, log_id)
            assert record is not None and (record.status, record.error) == ("queued", None)  # waiting, not failed

            disk.free()
            done = wait_for(lambda: (j := rt.queue.get(job_id)).status in ("done", "failed") and j, 60, "the ingestion")
            assert done.status == "done", done.error
            record = log_record(rt.factory, log_id)
            assert record is not None and record.status == "ok" and record.samples > 0
            with rt.factory() as session:
                frames = session.execute(
                    select(SampleRow.frame_index, func.count())
                    .where(SampleRow.log_id == log_id)
                    .group_by(SampleRow.frame_index)
                ).all()
            assert len(frames) == record.samples and all(n == 1 for _, n in frames)
        finally:
            stop.set()
            thread.join(timeout=30)
            rt.close()
