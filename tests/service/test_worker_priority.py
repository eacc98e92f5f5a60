"""A ``pwm worker`` process runs below the API's priority (``threads.worker_niceness``): it nices itself before it
starts a thread, so every thread it starts later (heartbeat, torch's pool) inherits it and training on a host shared
with the API leaves the event loop its CPU (issue 31's probes)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

PWM = [sys.executable, "-c", "from cli import entry_point; entry_point()"]


def _thread_nice_values(pid: int) -> list[int]:
    values = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        # Field 19 of stat is the nice value; the command name (field 2) may hold spaces, so split after its ')'.
        fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        values.append(int(fields[16]))
    return values


def _worker(data_dir: Path, tmp_path: Path, niceness: int) -> list[int]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PWM_THREADS__WORKER_NICENESS": str(niceness)}
    env.pop("PWM_DATABASE_URL", None)
    log = (tmp_path / f"worker-{niceness}.log").open("w")
    proc = subprocess.Popen(
        [*PWM, "--data-dir", str(data_dir), "worker", "--name", "w"], stdout=log, stderr=subprocess.STDOUT, env=env
    )
    try:
        deadline = time.monotonic() + 60
        # The heartbeat file is written by the running loop: by then its threads have started.
        while not list((data_dir / "workers").glob("*.alive")):
            assert proc.poll() is None, (tmp_path / f"worker-{niceness}.log").read_text()
            assert time.monotonic() < deadline, "the worker did not start"
            time.sleep(0.1)
        return _thread_nice_values(proc.pid)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
        log.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice values are read from /proc")
def test_every_thread_of_a_worker_runs_niced_and_zero_leaves_it_alone(data_dir: Path, tmp_path: Path) -> None:
    base = os.getpriority(os.PRIO_PROCESS, 0)
    niced = _worker(data_dir, tmp_path, 10)
    assert niced and set(niced) == {min(19, base + 10)}
    assert set(_worker(data_dir / "other", tmp_path, 0)) == {base}
