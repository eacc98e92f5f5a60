"""The job queue on a real SQLite file and a real PostgreSQL: claims, leases, heartbeats, races between processes."""

from __future__ import annotations

import datetime as dt
import multiprocessing as mp

import pytest
from sqlalchemy import update

from replay.db import make_engine, session_factory, transaction
from replay.schema import Base, JobRow
from service.errors import ConflictError, NotFoundError
from service.jobs import JobQueue


def _queue(url: str, max_attempts: int = 3) -> JobQueue:
    engine = make_engine(url)
    Base.metadata.create_all(engine)
    return JobQueue(session_factory(engine), max_attempts=max_attempts)


def _expire_lease(queue: JobQueue, job_id: int) -> None:
    # Moving the lease into the past stands in for a worker that went silent, without sleeping.
    with transaction(queue._factory) as session:
        past = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=5)
        session.execute(update(JobRow).where(JobRow.id == job_id).values(lease_until=past))


def test_claim_takes_the_oldest_job_of_the_asked_kinds_once(db_url: str) -> None:
    queue = _queue(db_url)
    first = queue.enqueue("ingest", {"log_id": 1})
    queue.enqueue("fine-tune", {"reason": "manual"})
    third = queue.enqueue("ingest", {"log_id": 2})
    claimed = queue.claim("w1", ["ingest"], lease_s=30)
    assert claimed is not None and claimed.id == first.id
    assert claimed.status == "running" and claimed.worker == "w1" and claimed.attempts == 1
    assert claimed.payload == {"log_id": 1}
    assert claimed.lease_until is not None and claimed.lease_until > dt.datetime.now(dt.UTC)
    second = queue.claim("w2", ["ingest"], lease_s=30)
    assert second is not None and second.id == third.id
    assert queue.claim("w3", ["ingest"], lease_s=30) is None
    other = queue.claim("w3", ["fine-tune", "evaluate"], lease_s=30)
    assert other is not None and other.kind == "fine-tune"


def test_heartbeat_stores_progress_and_renews_the_lease(db_url: str) -> None:
    queue = _queue(db_url)
    queue.enqueue("fine-tune", {"reason": "manual"})
    job = queue.claim("w1", ["fine-tune"], lease_s=30)
    assert job is not None and job.lease_until is not None
    beat = queue.heartbeat(job.id, "w1", {"round": 1, "step": 5, "steps": 10, "losses": {"total": 1.5}})
    assert beat.progress == {"round": 1, "step": 5, "steps": 10, "losses": {"total": 1.5}}
    assert beat.lease_until is not None and beat.lease_until >= job.lease_until
    # The renewed lease keeps the length granted at claim time.
    assert beat.lease_until - dt.datetime.now(dt.UTC) > dt.timedelta(seconds=25)
    longer = queue.heartbeat(job.id, "w1", lease_s=600)
    assert longer.progress == beat.progress  # no progress given: kept
    assert longer.lease_until is not None and longer.lease_until - dt.datetime.now(dt.UTC) > dt.timedelta(seconds=500)
    with pytest.raises(ConflictError, match="not held by w2"):
        queue.heartbeat(job.id, "w2", {"step": 6})


def test_finish_and_fail_end_the_job_and_refuse_a_second_time(db_url: str) -> None:
    queue = _queue(db_url)
    a = queue.enqueue("ingest", {"log_id": 1})
    b = queue.enqueue("ingest", {"log_id": 2})
    assert queue.claim("w", ["ingest"], 30) is not None and queue.claim("w", ["ingest"], 30) is not None
    done = queue.finish(a.id, "w", {"samples": 12})
    assert done.status == "done" and done.result == {"samples": 12} and done.lease_until is None
    failed = queue.fail(b.id, "w", "not an MCAP file")
    assert failed.status == "failed" and failed.error == "not an MCAP file"
    with pytest.raises(ConflictError):
        queue.finish(a.id, "w")
    with pytest.raises(ConflictError):
        queue.fail(b.id, "w", "again")
    with pytest.raises(NotFoundError):
        queue.finish(999, "w")
    assert queue.claim("w", ["ingest"], 30) is None


def test_failing_with_retry_requeues_until_attempts_run_out(db_url: str) -> None:
    queue = _queue(db_url, max_attempts=2)
    job = queue.enqueue("evaluate", {"version": "v1"})
    first = queue.claim("w", ["evaluate"], 30)
    assert first is not None and first.attempts == 1
    assert queue.fail(job.id, "w", "transient", retry=True).status == "queued"
    second = queue.claim("w", ["evaluate"], 30)
    assert second is not None and second.attempts == 2
    final = queue.fail(job.id, "w", "transient again", retry=True)
    assert final.status == "failed" and final.error == "transient again"


def test_an_expired_lease_is_claimed_again_and_the_silent_worker_is_shut_out(db_url: str) -> None:
    queue = _queue(db_url)
    job = queue.enqueue("ingest", {"log_id": 7})
    assert queue.claim("silent", ["ingest"], 30) is not None
    assert queue.claim("other", ["ingest"], 30) is None  # lease still valid
    _expire_lease(queue, job.id)
    taken = queue.claim("other", ["ingest"], 30)
    assert taken is not None and taken.id == job.id and taken.worker == "other" and taken.attempts == 2
    with pytest.raises(ConflictError):
        queue.heartbeat(job.id, "silent", {"frames": 3})
    with pytest.raises(ConflictError):
        queue.finish(job.id, "silent")
    assert queue.finish(job.id, "other").status == "done"


def test_a_job_whose_workers_keep_vanishing_is_failed_not_handed_out_forever(db_url: str) -> None:
    queue = _queue(db_url, max_attempts=2)
    job = queue.enqueue("ingest", {"log_id": 1})
    for worker in ("a", "b"):
        assert queue.claim(worker, ["ingest"], 30) is not None
        _expire_lease(queue, job.id)
    assert queue.claim("c", ["ingest"], 30) is None
    final = queue.get(job.id)
    assert final.status == "failed" and final.error is not None and "lease expired" in final.error


def test_unique_on_returns_the_live_job_instead_of_a_second_one(db_url: str) -> None:
    queue = _queue(db_url)
    first = queue.enqueue("ingest", {"log_id": 5, "path": "a"}, unique_on="log_id")
    again = queue.enqueue("ingest", {"log_id": 5, "path": "b"}, unique_on="log_id")
    assert again.id == first.id and again.payload["path"] == "a"
    other = queue.enqueue("ingest", {"log_id": 6}, unique_on="log_id")
    assert other.id != first.id
    # A failed ingestion may be retried by uploading again: a new job.
    assert queue.claim("w", ["ingest"], 30) is not None
    queue.fail(first.id, "w", "boom")
    retry = queue.enqueue("ingest", {"log_id": 5}, unique_on="log_id")
    assert retry.id not in (first.id, other.id)
    assert queue.find("ingest", "log_id", 5) == queue.get(retry.id)
    assert queue.counts() == {"ingest": {"failed": 1, "queued": 2}}


def test_bad_arguments_are_refused(db_url: str) -> None:
    queue = _queue(db_url)
    with pytest.raises(ValueError, match="unknown job kind"):
        queue.enqueue("mine-bitcoin", {})
    with pytest.raises(ValueError, match="lease_s"):
        queue.claim("w", ["ingest"], 0)
    with pytest.raises(NotFoundError):
        queue.get(12345)


def _claim_all(url: str, worker: str, start: mp.synchronize.Barrier, out: mp.Queue) -> None:
    queue = JobQueue(session_factory(make_engine(url)))
    start.wait()  # both processes are connected before either claims
    mine = []
    while (job := queue.claim(worker, ["ingest"], lease_s=60)) is not None:
        mine.append(job.id)
        queue.finish(job.id, worker, {"by": worker})
    out.put((worker, mine))


def test_two_processes_claiming_at_once_never_get_the_same_job(db_url: str) -> None:
    queue = _queue(db_url)
    ids = {queue.enqueue("ingest", {"log_id": i}).id for i in range(60)}
    ctx = mp.get_context("spawn")
    start = ctx.Barrier(2)
    out: mp.Queue = ctx.Queue()
    procs = [ctx.Process(target=_claim_all, args=(db_url, f"p{i}", start, out)) for i in range(2)]
    for proc in procs:
        proc.start()
    results = dict(out.get(timeout=120) for _ in procs)
    for proc in procs:
        proc.join(timeout=30)
        assert proc.exitcode == 0
    a, b = results["p0"], results["p1"]
    assert a and b, f"one process got nothing: {len(a)} vs {len(b)}"
    assert not set(a) & set(b), "a job was claimed by both processes"
    assert set(a) | set(b) == ids and len(a) + len(b) == len(ids)
    done = queue.recent(kind="ingest", status="done", limit=100)
    assert len(done) == 60 and all(job.result["by"] == job.worker for job in done)
