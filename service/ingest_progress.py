"""Ingestion progress that never goes backwards, across a resumed (re-claimed or re-run) ingestion.

A resumed ingestion reads the log from its first frame again (the frames already stored are only not composed), so
its own frame count restarts at 0. Reported as is, the log's progress would fall back to 0 and stay there while
the stored frames are re-read. Here both the frame count handed to the caller and the log row's ``progress`` start
from what the earlier attempt reached and only move forward; the row is written at most once per ``every_s``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, Protocol

ProgressCallback = Callable[[int, int | None], None]


class ProgressSink(Protocol):
    """The part of ``replay.buffer.ReplayBuffer`` progress needs."""

    def update_log(self, log_id: int, **fields: Any) -> Any: ...


class MonotonicProgress:
    """Wraps a ``(frames, expected)`` callback: frames are at least ``floor_frames``, the log row's progress at
    least ``floor_progress``, and neither decreases."""

    def __init__(
        self,
        sink: ProgressSink,
        log_id: int,
        forward: ProgressCallback | None = None,
        floor_frames: int = 0,
        floor_progress: float = 0.0,
        every_s: float = 1.0,
    ) -> None:
        self._sink, self._log_id, self._forward = sink, log_id, forward
        self.frames = max(0, floor_frames)
        self.progress = min(1.0, max(0.0, floor_progress))
        self._every_s = every_s
        self._written_at = float("-inf")

    def fraction(self, frames: int, expected: int | None) -> float:
        """The progress ``frames`` of ``expected`` stands for, never below what was reported before."""
        if expected:
            self.progress = max(self.progress, min(1.0, frames / expected))
        return self.progress

    def __call__(self, frames: int, expected: int | None) -> None:
        self.frames = max(self.frames, frames)
        self.fraction(self.frames, expected)
        now = time.monotonic()
        if now - self._written_at >= self._every_s:
            self._written_at = now
            self._sink.update_log(self._log_id, progress=self.progress)
        if self._forward is not None:
            self._forward(self.frames, expected)
