"""``pwm serve`` as a real process: it binds the port it is given, answers probes, refuses bad flags."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx

from tests.api.conftest import free_port

PWM = [sys.executable, "-c", "from cli import entry_point; entry_point()"]


def test_pwm_serve_answers_probes_on_the_given_port(data_dir: Path, tmp_path: Path) -> None:
    port = free_port()
    env = {**os.environ, "PWM_API_KEY": "k", "OMP_NUM_THREADS": "1"}
    log = (tmp_path / "serve.log").open("w")
    proc = subprocess.Popen(
        [*PWM, "--data-dir", str(data_dir), "serve", "--host", "127.0.0.1", "--port", str(port)],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
    )
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                live = httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2)
                break
            except httpx.TransportError:
                assert proc.poll() is None, (tmp_path / "serve.log").read_text()
                assert time.monotonic() < deadline, "pwm serve did not come up"
                time.sleep(0.1)
        assert live.json() == {"status": "ok"}
        ready = httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=5)
        assert ready.status_code == 503 and "no world model" in ready.json()["detail"]
        assert httpx.post(f"http://127.0.0.1:{port}/v1/training/trigger", timeout=5).status_code == 401
        assert (data_dir / "pwm.db").exists()  # the default SQLite database in the data folder
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
        log.close()


def test_pwm_serve_refuses_a_port_out_of_range(data_dir: Path) -> None:
    result = subprocess.run(
        [*PWM, "--data-dir", str(data_dir), "serve", "--port", "70000"], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 2 and "port" in result.stderr and len(result.stderr.strip().splitlines()) == 1
