"""The embedded default's bootstrap: simulated drives on an empty buffer, queued like uploads, with a validation
drive guaranteed so the promotion gate has something to compare on; and stopping `pwm run` stops its worker."""

from __future__ import annotations

import os
import re
import signal
import subprocess
from pathlib import Path

import httpx
import pytest

from cli import main
from service.embedded import bootstrap_logs, queue_local_log
from service.runtime import open_runtime
from service.settings import load_settings
from tests.api.conftest import free_port
from tests.service.conftest import PWM, REPO, wait_for


def test_bootstrap_simulates_once_and_guarantees_a_validation_drive(data_dir: Path, sqlite_url: str) -> None:
    settings = load_settings(
        data_dir=data_dir,
        database_url=sqlite_url,
        # Queued, never ingested: the smallest world and a short drive do.
        scheduler={"bootstrap_logs": 2, "bootstrap_duration_s": 0.5, "bootstrap_world_m": 200.0},
        replay={"val_fraction": 0.01},  # by hash alone both drives would almost surely train
    )
    rt = open_runtime(settings)
    try:
        ids = bootstrap_logs(rt)
        assert len(ids) == 2
        logs = {record.id: record for record in rt.buffer.logs()}
        assert sorted(logs) == sorted(ids)
        assert sorted(logs[i].split for i in ids) == ["train", "val"]
        jobs = rt.queue.recent(kind="ingest", newest_first=False)
        assert [int(j.payload["log_id"]) for j in jobs] == ids and all(j.status == "queued" for j in jobs)
        for job in jobs:  # stored like uploads: under their content hash
            stored = Path(job.payload["path"])
            assert stored.parent == settings.upload_dir and stored.name == f"{job.payload['sha256']}.mcap"
        assert bootstrap_logs(rt) == []  # a buffer with logs is never bootstrapped again
        # Queuing the same bytes again is the same log and the same job.
        again = queue_local_log(rt, Path(jobs[0].payload["path"]))
        assert again[:2] == (ids[0], jobs[0].id)
    finally:
        rt.close()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["worker", "--kinds", "ingest,bogus"], "pwm worker: error: argument --kinds: unknown job kind(s) bogus"),
        (["run", "--port", "99999"], "pwm run: error: argument --port: a port lies in 0..65535, got 99999"),
        (["run", "--port", "eighty"], "pwm run: error: argument --port: not a port number: 'eighty'"),
    ],
)
def test_bad_worker_and_run_arguments_are_one_line_exit_2(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.startswith(message) and len(err.strip().splitlines()) == 1


def _start_pwm_run(tmp_path: Path, sqlite_url: str) -> tuple[subprocess.Popen[bytes], int, Path]:
    """A real ``pwm run`` (no bootstrap drives) on a free port; returns it, its worker child's pid and its log."""
    port = free_port()
    env = {
        **os.environ,
        "PYTHONPATH": str(REPO),
        "PWM_DATA_DIR": str(tmp_path / "var"),
        "PWM_DATABASE_URL": sqlite_url,
        "PWM_SCHEDULER__BOOTSTRAP_LOGS": "0",
    }
    log_file = tmp_path / "run.log"
    with log_file.open("wb") as out:
        proc = subprocess.Popen([str(PWM), "run", "--port", str(port)], env=env, stdout=out, stderr=out)

    def child_pid() -> int | None:
        found = re.search(rb"worker process (\d+) started", log_file.read_bytes())
        return int(found.group(1)) if found else None

    def healthy() -> bool:
        try:
            return httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2).status_code == 200
        except httpx.TransportError:  # not listening yet
            return False

    pid = wait_for(child_pid, 120, "the worker child to start")
    wait_for(healthy, 120, "/healthz")
    return proc, pid, log_file


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie (exited, not yet reaped by its parent) counts as gone.
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().split(") ")[-1][0] != "Z"


@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGKILL])
def test_stopping_pwm_run_stops_its_worker_child(how: signal.Signals, tmp_path: Path, sqlite_url: str) -> None:
    # Uvicorn re-raises SIGTERM after its graceful shutdown, which used to kill `pwm run` before it stopped the
    # worker child: the child trained on alone. A SIGKILLed parent's child must notice and stop by itself.
    proc, child, log_file = _start_pwm_run(tmp_path, sqlite_url)
    try:
        proc.send_signal(how)  # to the parent only, as `kill`, systemd or `docker stop` do
        proc.wait(timeout=60)
        wait_for(lambda: not _alive(child), 60, f"worker child {child} to stop")
    finally:
        for pid in (proc.pid, child):
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
    if how == signal.SIGTERM:
        assert proc.returncode == 128 + signal.SIGTERM
    else:
        assert b"parent process" in log_file.read_bytes()
