"""The worker's liveness file: the worker touches it while its loop and its job heartbeats run, and
``pwm worker --check`` (the container health check) reads its age. A file, not a database row, so the probe needs
no database connection and says nothing about the database: it answers "is this container's worker alive?"."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class HeartbeatStatus:
    """What the probe found: whether the heartbeat is fresh, its age (None when there is none) and why."""

    fresh: bool
    age_s: float | None
    reason: str


def write_heartbeat(path: Path) -> None:
    """Record "alive now" as ``path``'s modification time. A touch, not a durable write: after a crash a stale or
    missing file is the right answer, and an fsync every poll would cost the disk for nothing."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.touch()


def clear_heartbeat(path: Path) -> None:
    """Remove the file when the worker stops cleanly: a stopped worker is not alive, and the check should say so at
    once rather than after the file has aged past its limit."""
    path.unlink(missing_ok=True)


def check_heartbeat(path: Path, max_age_s: float) -> HeartbeatStatus:
    """Fresh when ``path`` was written within ``max_age_s`` seconds."""
    try:
        age = max(0.0, time.time() - path.stat().st_mtime)
    except FileNotFoundError:
        return HeartbeatStatus(
            False, None, f"no worker heartbeat at {path}: no worker loop runs here (not started yet, or stopped)"
        )
    if age > max_age_s:
        return HeartbeatStatus(False, age, f"worker heartbeat {path} is {age:.0f} s old (limit {max_age_s:g} s)")
    return HeartbeatStatus(True, age, f"worker heartbeat {age:.1f} s old")
