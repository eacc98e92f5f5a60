"""The database half of ``/readyz``, checked beside the requests instead of inside each probe.

A probe that pings the database itself needs a worker thread and the interpreter's lock twice, and both are what a
sampling burst keeps busy: on the 2-core machine ``/readyz`` p99 was 2-3x ``/healthz`` during a burst
(``python -m benchmarks faults_health``; figures in ``docs/reliability.md``). Here one thread of the API pings every
``interval_s`` and the probe reads its last answer: no I/O and no thread hop per probe. The price is staleness,
bounded: an answer older than ``stale_after_s`` (the thread itself stuck, for instance on a database that accepts
connections and never answers) is "not ready" too, and a failure is seen within one interval.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from service.errors import first_line

# Orchestrators probe every 5-10 s (Kubernetes' default period is 10 s): a 1 s old answer is as good as a fresh one.
DEFAULT_INTERVAL_S = 1.0


@dataclass(frozen=True)
class DatabaseHealth:
    """The last check: ``reason`` is None when the database answered."""

    reason: str | None
    checked_at: float  # time.monotonic() of the answer (or of the failure)


class DatabaseMonitor:
    """Pings with ``ping`` (raises when the database does not answer) every ``interval_s`` on a thread of its own.

    >>> monitor = DatabaseMonitor(lambda: None, interval_s=0.05)
    >>> monitor.start(); monitor.unready_reason() is None
    True
    >>> monitor.stop()
    """

    def __init__(self, ping: Callable[[], None], interval_s: float = DEFAULT_INTERVAL_S) -> None:
        if not interval_s > 0:
            raise ValueError(f"interval_s must be positive, got {interval_s}")
        self._ping = ping
        self.interval_s = interval_s
        # Long enough for a slow answer on a busy machine (the ping's own timeout is the driver's), short enough
        # that a hung database turns the probe red within seconds.
        self.stale_after_s = 3 * interval_s + 2.0
        self._last: DatabaseHealth | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def check_now(self) -> DatabaseHealth:
        """Ping once, on the calling thread, and keep the answer."""
        try:
            self._ping()
            health = DatabaseHealth(reason=None, checked_at=time.monotonic())
        except Exception as exc:  # any failure to answer means "not ready", with the reason
            health = DatabaseHealth(reason=f"database unreachable: {first_line(exc)}", checked_at=time.monotonic())
        self._last = health
        return health

    def start(self) -> None:
        """Check once now (so the first probe has an answer), then every ``interval_s`` in the background."""
        self.check_now()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="pwm-readiness", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    def unready_reason(self) -> str | None:
        """None when the database answered within ``stale_after_s``; otherwise why the API is not ready."""
        last = self._last
        if last is None:
            return "database not checked yet"
        age = time.monotonic() - last.checked_at
        if age > self.stale_after_s:
            return f"database unreachable: no answer for {age:.0f} s"
        return last.reason

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self.check_now()
