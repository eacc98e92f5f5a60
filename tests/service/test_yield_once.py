"""A job that gives way to an upload and keeps no partial state gives way once (found by review: an evaluation
restarted from scratch at every queued upload, so a fleet uploading more often than an evaluation takes kept every
candidate from its gate), and a job that gave way does not count as run in ``Worker.run(max_jobs=...)``."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from service.assembly import build_worker
from service.handlers import handle_evaluate, handle_pseudo_gt
from service.job_payloads import EvaluatePayload, PseudoGtPayload
from service.jobs import JobKind
from service.registry import PSEUDO_GT, WORLD_MODEL
from service.worker import YIELDS, JobContext, JobYieldedError, Worker, yields_of
from tests.service.conftest import loop_settings
from tests.service.test_idle_training import _fill, _train


def test_an_evaluation_gives_way_once_then_scores_to_the_end(data_dir: Path, sqlite_url: str) -> None:
    settings = loop_settings(data_dir, sqlite_url, scheduler={"enabled": False, "eval_samples": 2})
    _, rt = build_worker(settings, name="evaluator", policy=False)
    try:
        _fill(rt, train=8, val=4)
        version, path = _train(rt, 2, data_dir / "candidate")
        rt.registry.register(WORLD_MODEL, version, path, "tiny", auto_promote=False)
        job = rt.queue.enqueue(JobKind.EVALUATE, EvaluatePayload(version=version, round=1).dump())
        claimed = rt.queue.claim("evaluator", [JobKind.EVALUATE], lease_s=60)
        assert claimed is not None and yields_of(claimed) == 0

        def context(upload_waiting: bool) -> JobContext:
            held = rt.queue.get(job.id)
            return JobContext(held, settings, rt.queue, "evaluator", _urgent=lambda: upload_waiting)

        with pytest.raises(JobYieldedError, match="evaluation gave way"):
            handle_evaluate(context(upload_waiting=True), rt)
        rt.queue.release(job.id, "evaluator", progress={YIELDS: 1})
        again = rt.queue.claim("evaluator", [JobKind.EVALUATE], lease_s=60)
        assert again is not None and again.id == job.id and yields_of(again) == 1
        result = handle_evaluate(context(upload_waiting=True), rt)  # an upload waits again: scored all the same
        assert result["outcome"] == "promoted" and result["gate"]  # scored on the validation states, then gated
    finally:
        rt.close()


def test_stage1_training_gives_way_once_and_trains_to_the_end_the_next_time(data_dir: Path, sqlite_url: str) -> None:
    # Issue 31: a round's stage-1 training did not give way at all (tens of seconds an upload waited).
    settings = loop_settings(data_dir, sqlite_url, scheduler={"enabled": False})
    _, rt = build_worker(settings, name="w", policy=False)
    try:
        _fill(rt, train=8, val=4)
        before = len(rt.registry.list(PSEUDO_GT))
        payload = PseudoGtPayload(round=1, since_seq=0, until_seq=0, reason="test")
        job = rt.queue.enqueue(JobKind.PSEUDO_GT, payload.dump())
        assert rt.queue.claim("w", [JobKind.PSEUDO_GT], lease_s=60) is not None

        def context() -> JobContext:  # an upload waits all the time
            return JobContext(rt.queue.get(job.id), settings, rt.queue, "w", _urgent=lambda: True)

        with pytest.raises(JobYieldedError, match="stage-1 training gave way"):
            handle_pseudo_gt(context(), rt)
        assert len(rt.registry.list(PSEUDO_GT)) == before  # nothing half-trained was registered
        rt.queue.release(job.id, "w", progress={YIELDS: 1})
        again = rt.queue.claim("w", [JobKind.PSEUDO_GT], lease_s=60)
        assert again is not None and yields_of(again) == 1
        # The training goes through this time; the regeneration after it still gives way (it resumes where it
        # stopped, so it may give way every time).
        second = context()
        with pytest.raises(JobYieldedError, match="x_star regeneration gave way"):
            handle_pseudo_gt(second, rt)
        assert len(rt.registry.list(PSEUDO_GT)) == before + 1
        current = rt.registry.current(PSEUDO_GT)
        assert current is not None and second.snapshot()["stage1_done"]["version"] == current.version
    finally:
        rt.close()


def test_a_job_that_gave_way_is_counted_with_the_job_and_not_as_run(data_dir: Path, sqlite_url: str) -> None:
    settings = loop_settings(data_dir, sqlite_url, scheduler={"enabled": False})
    _, rt = build_worker(settings, name="w", policy=False)
    seen: list[int] = []

    def gives_way_once(ctx: JobContext) -> dict[str, int]:
        seen.append(yields_of(ctx.job))
        if yields_of(ctx.job) == 0:
            raise JobYieldedError("an upload is waiting")
        return {"ran": 1}

    def crashes(ctx: JobContext) -> dict[str, int]:
        raise RuntimeError("a transient failure: retried later")

    try:
        job = rt.queue.enqueue(JobKind.EVALUATE, {})
        worker = Worker(settings, rt.queue, {JobKind.EVALUATE: gives_way_once}, name="w")
        assert worker.run(stop=threading.Event(), max_jobs=1) == 1  # the yield did not end the run early
        done = rt.queue.get(job.id)
        assert seen == [0, 1] and done.status == "done" and done.result == {"ran": 1}
        assert done.progress[YIELDS] == 1 and done.attempts == 1
        # A crash sends the job back to the queue for a retry too, but it ran: it counts (found by review).
        retried = rt.queue.enqueue(JobKind.EVALUATE, {})
        worker = Worker(settings, rt.queue, {JobKind.EVALUATE: crashes}, name="w")
        assert worker.run(stop=threading.Event(), max_jobs=1) == 1
        again = rt.queue.get(retried.id)
        assert again.status == "queued" and again.attempts == 1 and "transient failure" in (again.error or "")
    finally:
        rt.close()
