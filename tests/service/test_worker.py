"""The worker on a real SQLite file and a real PostgreSQL: results, error policy, and lease takeover between
real processes (one frozen with SIGSTOP past its lease, so another worker takes its job over)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from replay.db import make_engine, session_factory
from replay.errors import InvalidSampleError
from replay.migrate import upgrade
from service.jobs import JobQueue
from service.settings import Settings, load_settings
from service.worker import JobContext, LeaseLostError, Worker

REPO = Path(__file__).resolve().parents[2]


def _setup(url: str, data_dir: Path, **scheduler: Any) -> tuple[Settings, JobQueue]:
    upgrade(url)
    settings = load_settings(data_dir=data_dir, database_url=url, scheduler=scheduler)
    return settings, JobQueue(session_factory(make_engine(url)), max_attempts=2)


def test_a_job_runs_once_and_keeps_its_result(db_url: str, data_dir: Path) -> None:
    settings, queue = _setup(db_url, data_dir)
    seen: list[int] = []

    def work(ctx: JobContext) -> dict[str, Any]:
        seen.append(ctx.job.id)
        ctx.report(step=1)
        return {"doubled": ctx.job.payload["x"] * 2}

    job = queue.enqueue("evaluate", {"x": 21, "version": "v1"})
    assert Worker(settings, queue, {"evaluate": work}, name="w").run(until_idle=True) == 1
    done = queue.get(job.id)
    assert done.status == "done" and done.result == {"doubled": 42} and done.worker == "w"
    assert seen == [job.id]
    assert Worker(settings, queue, {"evaluate": work}, name="w").run(until_idle=True) == 0


def test_a_stopped_worker_puts_its_running_job_back_at_its_next_step(db_url: str, data_dir: Path) -> None:
    """Ctrl-C on a worker mid-job: the job stops at its next progress report and goes back to the queue with the
    attempt not counted (no waiting out the lease, no failure), and the next worker runs it to the end."""
    import threading

    settings, queue = _setup(db_url, data_dir, lease_s=600.0)
    stop = threading.Event()
    reported = threading.Event()
    steps: list[int] = []

    def long_job(ctx: JobContext) -> dict[str, Any]:
        for step in range(200):
            ctx.report(step=step)
            steps.append(step)
            reported.set()
            time.sleep(0.01)
        return {"steps": len(steps)}

    job = queue.enqueue("fine-tune", {"round": 1})
    worker = Worker(settings, queue, {"fine-tune": long_job}, name="stopping")
    thread = threading.Thread(target=worker.run, args=(stop,), daemon=True)
    thread.start()
    assert reported.wait(30)
    stop.set()
    started = time.monotonic()
    thread.join(timeout=30)
    assert not thread.is_alive() and time.monotonic() - started < 5.0
    released = queue.get(job.id)
    assert (released.status, released.worker, released.attempts, released.error) == ("queued", None, 0, None)
    assert 1 <= len(steps) < 200

    # The lease was 600 s: a job left "running" would not be claimable now. Released, it is, and it completes.
    steps.clear()
    assert Worker(settings, queue, {"fine-tune": long_job}, name="next").run(max_jobs=1) == 1
    done = queue.get(job.id)
    assert (done.status, done.worker, done.attempts, done.result) == ("done", "next", 1, {"steps": 200})


def test_bad_input_fails_at_once_and_a_crash_is_retried(db_url: str, data_dir: Path) -> None:
    settings, queue = _setup(db_url, data_dir)
    calls = {"bad": 0, "flaky": 0}

    def bad(ctx: JobContext) -> dict[str, Any]:
        calls["bad"] += 1
        raise InvalidSampleError("x_past holds NaN")

    def flaky(ctx: JobContext) -> dict[str, Any]:
        calls["flaky"] += 1
        if calls["flaky"] == 1:
            raise OSError("connection reset")
        return {"ok": True}

    bad_job = queue.enqueue("evaluate", {"version": "bad"})
    flaky_job = queue.enqueue("fine-tune", {"round": 1})
    Worker(settings, queue, {"evaluate": bad, "fine-tune": flaky}, name="w").run(until_idle=True)
    failed = queue.get(bad_job.id)
    assert failed.status == "failed" and "InvalidSampleError: x_past holds NaN" in (failed.error or "")
    assert calls["bad"] == 1  # a typed input error is not retried
    recovered = queue.get(flaky_job.id)
    assert recovered.status == "done" and recovered.attempts == 2 and calls["flaky"] == 2


def test_report_raises_once_the_lease_is_lost(sqlite_url: str, data_dir: Path) -> None:
    settings, queue = _setup(sqlite_url, data_dir)
    job = queue.enqueue("fine-tune", {"round": 1})
    claimed = queue.claim("w", ["fine-tune"], lease_s=30)
    assert claimed is not None
    ctx = JobContext(job=claimed, settings=settings, queue=queue, worker="w")
    ctx.report(step=1)
    assert ctx.snapshot() == {"step": 1}
    ctx._lost.set()
    with pytest.raises(LeaseLostError, match=f"job {job.id}"):
        ctx.report(step=2)


def _spawn(url: str, trace: Path, name: str, steps: int, lease_s: float, heartbeat_s: float) -> subprocess.Popen[str]:
    cmd = [sys.executable, str(REPO / "tests/service/worker_child.py"), url, str(trace), name, str(steps)]
    cmd += [str(lease_s), str(heartbeat_s)]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen(cmd, env=env, text=True)


def _wait_for(pred: Any, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError("condition not reached in time")


@pytest.mark.parametrize("backend", ["sqlite", "postgres"])
def test_a_frozen_worker_loses_its_job_to_another_and_stops(
    backend: str, request: pytest.FixtureRequest, data_dir: Path
) -> None:
    url = str(request.getfixturevalue(f"{'sqlite' if backend == 'sqlite' else 'pg'}_url"))
    _, queue = _setup(url, data_dir)
    trace = data_dir / "trace.txt"
    job = queue.enqueue("fine-tune", {"round": 1})
    first = _spawn(url, trace, "A", steps=30, lease_s=1.0, heartbeat_s=0.2)
    try:
        _wait_for(lambda: trace.exists() and "A" in trace.read_text(), 30)
        first.send_signal(signal.SIGSTOP)  # frozen: no heartbeats, the lease runs out
        time.sleep(1.5)
        second = _spawn(url, trace, "B", steps=5, lease_s=30.0, heartbeat_s=0.2)
        assert second.wait(timeout=60) == 0
        first.send_signal(signal.SIGCONT)
        assert first.wait(timeout=60) == 0
    finally:
        for proc in (first,):
            if proc.poll() is None:
                proc.kill()
    done = queue.get(job.id)
    assert done.status == "done" and done.result == {"by": "B"} and done.worker == "B"
    lines = [line.split() for line in trace.read_text().splitlines()]
    a_steps = [int(step) for who, _, step in lines if who == "A"]
    # A woke up, learned at its next heartbeat that the job was gone, and stopped well short of its 30 steps.
    assert a_steps and max(a_steps) < 29
    assert [int(step) for who, _, step in lines if who == "B"] == list(range(5))
