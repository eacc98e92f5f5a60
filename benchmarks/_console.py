"""For the benchmarks that drive pwm as a user would: where the ``pwm`` console script is, a free port to serve
on, how a ``pwm`` process they started is stopped, and waiting for what it should do."""

from __future__ import annotations

import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any


def pwm_script() -> str:
    """The ``pwm`` script beside this interpreter (the venv's), else the one on PATH; a benchmark that needs it
    stops with one line when neither exists."""
    beside = Path(sys.executable).with_name("pwm")
    found = str(beside) if beside.exists() else shutil.which("pwm")
    if found is None:
        raise SystemExit("this benchmark runs the pwm console script, which is not installed (make install)")
    return found


def free_port() -> int:
    """A port on 127.0.0.1 that nothing listens on right now (for a ``pwm serve`` the benchmark starts)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def stop_pwm(proc: subprocess.Popen[Any], sig: int = signal.SIGTERM, timeout_s: float = 30.0) -> bool:
    """Ask a ``pwm`` process to stop with ``sig`` (``pwm serve`` and ``pwm run`` shut down cleanly on SIGINT and
    SIGTERM), wait up to ``timeout_s``, and only then kill it. True when it stopped on its own (or had already)."""
    if proc.poll() is not None:
        return True
    proc.send_signal(sig)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return False
    return True


def wait_until(pred: Callable[[], Any], timeout_s: float, what: str, error: type[Exception] = TimeoutError) -> Any:
    """``pred()``'s first true value, polled every 0.1 s; ``error`` naming ``what`` when ``timeout_s`` ran out."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.1)
    raise error(f"timed out after {timeout_s:.0f} s waiting for {what}")
