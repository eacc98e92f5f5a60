"""The worker's liveness file (issue 27, the container health check): the idle loop and a long job's heartbeat
keep it fresh, a clean stop removes it, and `pwm worker --check` exits 0 only while it is fresh, with one line."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from cli import main
from replay.db import make_engine, session_factory
from replay.migrate import upgrade
from service.heartbeat import check_heartbeat
from service.jobs import JobQueue
from service.settings import load_settings
from service.worker import JobContext, Worker
from tests.service.conftest import wait_for

MAX_AGE_S = 0.8  # several beats and polls of the settings below; far below the job's silent stretch


def test_the_loop_and_a_long_silent_job_keep_the_heartbeat_fresh_and_a_stop_clears_it(
    sqlite_url: str, data_dir: Path
) -> None:
    upgrade(sqlite_url)
    beat = data_dir / "alive" / "worker.alive"
    settings = load_settings(
        data_dir=data_dir,
        database_url=sqlite_url,
        scheduler={"heartbeat_s": 0.1, "poll_s": 0.1, "lease_s": 30.0, "worker_heartbeat_file": str(beat)},
    )
    queue = JobQueue(session_factory(make_engine(sqlite_url)))
    started, release = threading.Event(), threading.Event()

    def long_step(ctx: JobContext) -> dict[str, Any]:
        started.set()
        release.wait(10)  # one long step with no progress report: only the heartbeat thread runs meanwhile
        return {}

    worker = Worker(settings, queue, {"evaluate": long_step}, name="w")
    stop = threading.Event()
    thread = threading.Thread(target=worker.run, kwargs={"stop": stop}, daemon=True)
    thread.start()
    try:
        wait_for(lambda: check_heartbeat(beat, MAX_AGE_S).fresh, 10, "the idle loop's heartbeat")
        queue.enqueue("evaluate", {"version": "v1"})
        assert started.wait(10)
        for _ in range(8):  # 1.6 s inside one step, twice the limit
            status = check_heartbeat(beat, MAX_AGE_S)
            assert status.fresh, status.reason
            time.sleep(0.2)
        release.set()
        wait_for(lambda: queue.counts().get("evaluate", {}).get("done"), 10, "the job to finish")
        assert check_heartbeat(beat, MAX_AGE_S).fresh  # idle again
    finally:
        release.set()
        stop.set()
        thread.join(timeout=10)
    assert not thread.is_alive()
    assert not beat.exists()  # a stopped worker is not alive
    status = check_heartbeat(beat, MAX_AGE_S)
    assert not status.fresh and status.age_s is None and "no worker heartbeat" in status.reason


def test_pwm_worker_check_passes_when_fresh_and_fails_with_one_line_when_stale_or_missing(
    data_dir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    beat = data_dir / "workers" / "here.alive"
    monkeypatch.setenv("PWM_SCHEDULER__WORKER_HEARTBEAT_FILE", str(beat))
    check = ["--data-dir", str(data_dir), "worker", "--check"]

    assert main(check) == 1
    err = capsys.readouterr().err.strip()
    assert err == f"no worker heartbeat at {beat}: no worker loop runs here (not started yet, or stopped)"

    beat.parent.mkdir(parents=True)
    beat.touch()
    assert main(check) == 0
    assert capsys.readouterr().out.startswith("worker heartbeat ")

    old = time.time() - 75
    os.utime(beat, (old, old))
    assert main(check) == 1  # older than scheduler.lease_s (60 s): the worker's job would be taken from it
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.endswith("s old (limit 60 s)")
    assert main([*check, "--max-age", "120"]) == 0
