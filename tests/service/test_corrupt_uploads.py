"""Corrupt stored uploads (issue 31): an accepted log whose stored bytes no longer hash to its sha256 fails its
ingestion at once (never retried, never ingested as other bytes), and is moved to quarantine with a note of why;
the log says why, and the same log uploaded again is ingested afresh."""

from __future__ import annotations

import asyncio
import json
import shutil
from collections.abc import AsyncIterator
from pathlib import Path

import pytest

from service.assembly import build_log_intake, build_worker
from service.embedded import queue_local_log
from service.ingestion import file_sha256
from service.uploads import QUARANTINE, upload_key
from tests.perception.test_ingest import write_drive
from tests.service.conftest import loop_settings

WINDOWS = {"past_m": 10.0, "future_m": 10.0, "stride_m": 3.0, "poses": "log"}


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path, _, _ = write_drive(tmp_path_factory.mktemp("logs") / "street.mcap", n_frames=40)
    return path


async def _chunks(data: bytes) -> AsyncIterator[bytes]:
    for start in range(0, len(data), 64 * 1024):
        yield data[start : start + 64 * 1024]


def _flip(data: bytes) -> bytes:
    bad = bytearray(data)
    bad[len(bad) // 2] ^= 0xFF
    return bytes(bad)


def test_a_corrupt_upload_in_the_bucket_fails_once_and_is_quarantined(
    drive: Path, data_dir: Path, sqlite_url: str
) -> None:
    settings = loop_settings(data_dir, sqlite_url, perception=WINDOWS, storage={"url": f"file://{data_dir / 'bucket'}"})
    worker, rt = build_worker(settings, name="w", kinds=["ingest"], policy=False)
    try:
        intake, uploads = build_log_intake(rt), rt.uploads
        assert intake is not None and uploads is not None
        good = drive.read_bytes()
        receipt = asyncio.run(intake.accept(_chunks(good), "street.mcap"))
        key = upload_key(receipt.sha256)
        uploads.put(key, _flip(uploads.get(key)))  # the bucket's copy rots before a worker fetches it
        worker.run(until_idle=True)

        job = rt.queue.get(receipt.job_id)
        assert job.status == "failed" and job.attempts == 1  # permanent: not retried to its last attempt
        assert "CorruptUploadError" in str(job.error) and "sha256" in str(job.error)
        record = rt.buffer.log(receipt.log_id)
        assert record.status == "failed" and f"{QUARANTINE}/{key}" in str(record.error)
        assert intake.get(receipt.log_id).error == record.error  # what the logs API shows
        assert rt.buffer.ids(log_id=receipt.log_id) == [] and len(rt.buffer.logs()) == 1
        assert not uploads.exists(key)  # out of every reader's way...
        assert _flip(uploads.get(f"{QUARANTINE}/{key}")) == good  # ...and kept as it was found, with why
        note = json.loads(uploads.get(f"{QUARANTINE}/{key}.json"))
        assert note["expected_sha256"] == receipt.sha256 and note["sha256"] != receipt.sha256

        again = asyncio.run(intake.accept(_chunks(good), "street.mcap"))
        assert again.log_id == receipt.log_id and again.job_id != receipt.job_id
        worker.run(until_idle=True)
        assert rt.queue.get(again.job_id).status == "done"
        assert rt.buffer.log(receipt.log_id).status == "ok" and rt.buffer.ids(log_id=receipt.log_id)
    finally:
        rt.close()


def test_a_corrupt_upload_in_the_upload_folder_is_never_ingested_as_other_bytes(
    drive: Path, data_dir: Path, sqlite_url: str, tmp_path: Path
) -> None:
    settings = loop_settings(data_dir, sqlite_url, perception=WINDOWS)
    worker, rt = build_worker(settings, name="w", kinds=["ingest"], policy=False)
    try:
        copy = shutil.copyfile(drive, tmp_path / "street.mcap")
        log_id, job_id, _ = queue_local_log(rt, copy)
        stored = settings.upload_dir / f"{file_sha256(copy)}.mcap"
        stored.write_bytes(_flip(stored.read_bytes()))
        worker.run(until_idle=True)

        job = rt.queue.get(job_id)
        assert job.status == "failed" and job.attempts == 1 and "CorruptUploadError" in str(job.error)
        assert [r.id for r in rt.buffer.logs()] == [log_id]  # the other bytes registered no second log
        assert rt.buffer.log(log_id).status == "failed" and rt.buffer.ids() == []
        assert not stored.exists() and (settings.upload_dir / QUARANTINE / stored.name).is_file()
        assert json.loads((settings.upload_dir / QUARANTINE / f"{stored.name}.json").read_text())["reason"]
    finally:
        rt.close()
