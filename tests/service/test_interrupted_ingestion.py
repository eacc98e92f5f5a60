"""A worker stopped in the middle of an ingestion leaves the log waiting, not failed (found walking through a fresh
``make run`` and Ctrl-C: the dashboard showed the drive as failed with "WorkerStoppingError" while its job was back
in the queue), keeps the samples it stored, and the next worker finishes the log."""

from __future__ import annotations

import threading
from pathlib import Path

from service.assembly import build_worker
from service.embedded import queue_local_log
from sim.log import SimConfig, simulate_log
from tests.service.conftest import loop_settings, wait_for


def test_a_stopped_ingestion_is_queued_with_its_samples_and_resumes_to_ok(
    data_dir: Path, sqlite_url: str, tmp_path: Path
) -> None:
    settings = loop_settings(data_dir, sqlite_url, scheduler={"enabled": False}, replay={"insert_batch": 4})
    drive = tmp_path / "drive.mcap"
    simulate_log(drive, SimConfig(seed=4, world="grid", duration_s=10.0, beams=16, columns=360, moving_cars=0))
    worker, rt = build_worker(settings, name="first", policy=False)
    stop = threading.Event()
    thread = threading.Thread(target=worker.run, kwargs={"stop": stop}, daemon=True)
    try:
        log_id, job_id, _ = queue_local_log(rt, drive)
        thread.start()
        wait_for(lambda: len(rt.buffer.ids(log_id=log_id)) > 0, 60, "the first samples to be stored")
        stop.set()
        thread.join(timeout=60)
        assert not thread.is_alive()
        interrupted = rt.buffer.log(log_id)
        assert (interrupted.status, interrupted.error) == ("queued", None)
        assert rt.queue.get(job_id).status == "queued"
        kept = len(rt.buffer.ids(log_id=log_id))
        assert kept > 0

        assert build_worker(settings, name="second", policy=False)[0].run(until_idle=True) >= 1
        finished = rt.buffer.log(log_id)
        assert finished.status == "ok" and finished.error is None
        assert len(rt.buffer.ids(log_id=log_id)) >= kept and finished.samples == len(rt.buffer.ids(log_id=log_id))
    finally:
        stop.set()
        rt.close()
