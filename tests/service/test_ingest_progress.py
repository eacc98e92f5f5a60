"""Issue 17, item 11: a resumed ingestion's progress starts where the killed attempt was and never goes back."""

from __future__ import annotations

from pathlib import Path

import pytest

from replay.buffer import ReplayBuffer
from service.ingest_progress import MonotonicProgress
from service.ingestion import ingest_into_buffer
from service.settings import load_settings
from tests.perception.test_ingest import write_drive

WINDOWS = {"past_m": 10.0, "future_m": 10.0, "stride_m": 3.0, "grid_size": 64, "poses": "log"}


def test_a_resumed_ingestion_never_reports_less_than_before(tmp_path: Path, data_dir: Path) -> None:
    log_path, _, _ = write_drive(tmp_path / "street.mcap", n_frames=40)
    settings = load_settings(data_dir=data_dir, perception=WINDOWS).model_copy(deep=True)
    settings.replay.insert_batch = 1

    def kill(frames: int, expected: int | None) -> None:
        if frames == 34:
            raise KeyboardInterrupt  # a killed worker, mid-log

    with ReplayBuffer(settings.resolved_database_url, settings.blob_dir) as buffer:
        with pytest.raises(KeyboardInterrupt):
            ingest_into_buffer(log_path, buffer, settings, on_progress=kill)
        (before,) = buffer.logs()
        assert before.frames > 0 and before.progress > 0.5  # committed batches recorded how far it got
        seen: list[tuple[int, float]] = []

        def watch(frames: int, expected: int | None) -> None:
            seen.append((frames, buffer.logs()[0].progress))

        report = ingest_into_buffer(log_path, buffer, settings, on_progress=watch)
        (after,) = buffer.logs()
    assert report.samples_existing > 0 and report.status == "ok"
    frames = [f for f, _ in seen]
    progress = [p for _, p in seen]
    assert frames[0] >= before.frames and frames == sorted(frames) and frames[-1] == 40
    assert progress[0] >= before.progress and progress == sorted(progress)
    assert after.progress == 1.0 and after.frames == 40


class _Rows:
    """A real in-memory record of what was written to a log row (the sink's whole contract)."""

    def __init__(self) -> None:
        self.writes: list[dict[str, object]] = []

    def update_log(self, log_id: int, **fields: object) -> None:
        self.writes.append({"log_id": log_id, **fields})


def test_progress_floors_and_throttles_its_writes() -> None:
    rows, forwarded = _Rows(), []
    tracker = MonotonicProgress(
        rows, 7, lambda f, e: forwarded.append(f), floor_frames=30, floor_progress=0.75, every_s=3600
    )
    for frames in (1, 2, 31, 3):
        tracker(frames, 40)
    assert forwarded == [30, 30, 31, 31]
    assert rows.writes == [{"log_id": 7, "progress": 0.75}]  # one write within the period: the first
    assert tracker.progress == pytest.approx(31 / 40)
    assert tracker.fraction(10, 40) == pytest.approx(31 / 40) and tracker.fraction(40, None) == pytest.approx(31 / 40)
