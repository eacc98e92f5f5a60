"""Uploads first (issue 27): a training round's job gives way to a queued ingestion at once, writing a checkpoint,
and resumes from it afterwards; the worker claims ingestion before older round jobs."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from service.assembly import build_worker
from service.embedded import queue_local_log
from service.job_payloads import FineTunePayload
from service.jobs import JobKind
from service.registry import WORLD_MODEL
from sim.log import SimConfig, simulate_log
from tests.service.conftest import loop_settings, wait_for
from tests.service.test_idle_training import _fill, _train

STALE = 246  # samples the x_star regeneration test's pass rewrites
STEPS = 40  # many tiny steps: a fine-tune that would run far longer than the ingestion it must let through


def test_a_fine_tune_yields_to_a_queued_upload_and_resumes_from_its_checkpoint(
    data_dir: Path, sqlite_url: str, tmp_path: Path
) -> None:
    settings = loop_settings(
        data_dir,
        sqlite_url,
        scheduler={"steps_per_round": STEPS, "checkpoint_every": 10_000, "enabled": False},
    )
    drive = tmp_path / "upload.mcap"
    # The smallest world the simulator makes (its raster time grows with the area); a 3 s drive needs ~30 m of it.
    upload = SimConfig(seed=3, world="grid", duration_s=3.0, beams=16, columns=360, moving_cars=0, size_m=200.0)
    simulate_log(drive, upload)
    worker, rt = build_worker(settings, name="only-worker", policy=False)  # pwm run's one worker
    stop = threading.Event()
    thread = threading.Thread(target=worker.run, kwargs={"stop": stop}, daemon=True)
    try:
        _fill(rt)
        parent, parent_path = _train(rt, 2, data_dir / "parent")
        rt.registry.register(WORLD_MODEL, parent, parent_path, "tiny")  # promoted: the fine-tune has a parent
        payload = FineTunePayload(round=1, since_seq=0, until_seq=0, reason="idle round", idle=True)
        tune = rt.queue.enqueue(JobKind.FINE_TUNE, payload.dump(), unique_on="round")
        thread.start()
        wait_for(lambda: (rt.queue.get(tune.id).progress.get("step") or 0) >= 5, 30, "the fine-tune to train")

        _, ingest_id, _ = queue_local_log(rt, drive)
        queued_at = time.monotonic()
        claimed = wait_for(lambda: rt.queue.get(ingest_id).status != "queued", 20, "the upload's ingestion to start")
        waited = time.monotonic() - queued_at
        assert claimed, "claimed"
        assert waited < 5.0, f"the upload waited {waited:.1f} s"  # the product's bound is 30 s

        # While the ingestion runs, the fine-tune is given back and waits: read the fine-tune first, then the
        # ingestion; an ingestion still running at the second read was running at the first one too.
        while True:
            tune_status = rt.queue.get(tune.id).status
            ingest_status = rt.queue.get(ingest_id).status
            if ingest_status != "running":
                break
            assert tune_status == "queued", "the fine-tune ran beside the ingestion"
            time.sleep(0.05)
        assert ingest_status == "done"
        # Given back (not failed, its attempt not counted) with a checkpoint at the step it stopped at.
        yielded = rt.queue.get(tune.id)
        assert yielded.status in ("queued", "running", "done") and yielded.error is None
        run_dir = next((settings.checkpoint_dir).rglob(f"round-0001-job-{tune.id}"))
        stopped_at = max(int(p.name.split("-")[-1]) for p in run_dir.glob("step-*"))
        assert 5 <= stopped_at < STEPS

        done = wait_for(
            lambda: (j := rt.queue.get(tune.id)).status in ("done", "failed") and j,
            60,
            f"the fine-tune {rt.queue.get(tune.id)} {rt.queue.get(ingest_id)}",
        )
        assert done.status == "done", done.error
        assert rt.queue.get(ingest_id).status == "done"
        # Resumed, not restarted: the second piece ran only the steps left after the checkpoint.
        assert done.result["train"]["steps"] == STEPS
        assert done.result["steps_run"] == STEPS - stopped_at
        assert done.attempts == 1  # the yield gave its attempt back
    finally:
        stop.set()
        thread.join(timeout=30)
        rt.close()


def test_a_worker_that_takes_no_ingestion_never_yields(data_dir: Path, sqlite_url: str) -> None:
    settings = loop_settings(data_dir, sqlite_url)
    worker, rt = build_worker(settings, name="trainer", kinds=[JobKind.FINE_TUNE], policy=False)
    try:
        rt.queue.enqueue(JobKind.INGEST, {"log_id": 1, "path": "/nonexistent.mcap"})
        assert not worker._urgent_waiting()  # giving way would not start the ingestion any sooner
    finally:
        rt.close()


def test_a_training_worker_gives_way_to_an_ingestion_orphaned_past_its_lease(data_dir: Path, sqlite_url: str) -> None:
    """The fault benchmark's SIGSTOP fault: a worker froze mid-ingestion while the other trained. The trainer only
    gave way to *queued* ingestion, so the frozen worker's job (still ``running``, its lease run out) waited for the
    trainer's whole round. A job claimable again must count as waiting too; one under a live lease must not."""
    settings = loop_settings(data_dir, sqlite_url)
    worker, rt = build_worker(settings, name="trainer", policy=False)
    try:
        job = rt.queue.enqueue(JobKind.INGEST, {"log_id": 1, "path": "/nonexistent.mcap"})
        assert rt.queue.claim("frozen", [JobKind.INGEST], lease_s=30.0) is not None
        worker._urgent_checked = float("-inf")
        assert not worker._urgent_waiting()  # its worker is alive: giving way would not start it sooner
        assert rt.queue.claimable_count([JobKind.INGEST]) == 0

        # The frozen worker's lease runs out: a short one, as if granted by its last heartbeat before SIGSTOP.
        rt.queue.heartbeat(job.id, "frozen", lease_s=0.05)
        time.sleep(0.1)
        worker._urgent_checked = float("-inf")
        assert rt.queue.claimable_count([JobKind.INGEST]) == 1
        assert worker._urgent_waiting()
        taken = rt.queue.claim("trainer", [JobKind.INGEST], lease_s=30.0)
        assert taken is not None and taken.id == job.id and taken.attempts == 2
    finally:
        rt.close()


def test_x_star_regeneration_yields_to_a_queued_upload_and_resumes_without_training_stage1_again(
    data_dir: Path, sqlite_url: str, tmp_path: Path
) -> None:
    """A round's pseudo-GT job regenerates every stale x_star (the whole buffer after a new stage 1): it used not
    to give way, so an upload waited for the whole pass. Now it stops between batches, gives the upload the worker,
    and its next piece regenerates only what is still stale, with the stage 1 the first piece trained."""
    from service.job_payloads import PseudoGtPayload
    from service.registry import PSEUDO_GT

    settings = loop_settings(data_dir, sqlite_url, scheduler={"enabled": False}, pseudo_gt={"regenerate_batch": 1})
    drive = tmp_path / "upload.mcap"
    simulate_log(
        drive, SimConfig(seed=4, world="grid", duration_s=3.0, beams=16, columns=360, moving_cars=0, size_m=200.0)
    )
    worker, rt = build_worker(settings, name="only-worker", policy=False)
    stop = threading.Event()
    thread = threading.Thread(target=worker.run, kwargs={"stop": stop}, daemon=True)
    try:
        # Enough samples that the pass outlasts the worker's cached "no upload waiting" (YIELD_CHECK_S) by far: with
        # 86 a fresh-clone run under load finished the pass before it looked again, and the job never gave way.
        _fill(rt, train=STALE - 6, val=6)
        stage1_before = len(rt.registry.list(PSEUDO_GT))
        job = rt.queue.enqueue(JobKind.PSEUDO_GT, PseudoGtPayload(round=1, since_seq=0, until_seq=0, reason="t").dump())
        thread.start()

        def regenerating() -> bool:
            progress = rt.queue.get(job.id).progress
            return "regenerating" in str(progress.get("stage")) and (progress.get("done") or 0) >= 2

        wait_for(regenerating, 60, "the pseudo-GT job to regenerate")
        _, ingest_id, _ = queue_local_log(rt, drive)
        wait_for(lambda: rt.queue.get(ingest_id).status != "queued", 20, "the upload's ingestion to start")
        gave_way = rt.queue.get(job.id)
        assert gave_way.status == "queued" and gave_way.error is None, gave_way  # given back, not failed
        stopped_after = int(gave_way.progress.get("done") or 0)
        assert 2 <= stopped_after < STALE

        done = wait_for(lambda: (j := rt.queue.get(job.id)).status in ("done", "failed") and j, 120, "the job")
        assert done.status == "done", done.error
        assert rt.queue.get(ingest_id).status == "done"
        assert len(rt.registry.list(PSEUDO_GT)) == stage1_before + 1  # stage 1 trained once, by the first piece
        regenerated = done.result["regenerated"]
        assert regenerated["stopped"] is False and regenerated["processed"] <= STALE - stopped_after + 8
        version = done.result["stage1"]["version"]
        assert rt.buffer.stale_ids(version) == [] or all(  # only the upload's new samples may wait for a round
            i > STALE for i in rt.buffer.stale_ids(version)
        )
    finally:
        stop.set()
        thread.join(timeout=30)
        rt.close()
