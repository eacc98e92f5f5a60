"""Issue 17, item 5, at the service's doors: a log whose chunks pass the per-chunk caps but together declare more
than the whole-log budget is refused by the upload gate, and by the worker's ingestion, within bounded memory."""

from __future__ import annotations

import asyncio
import tracemalloc
from collections.abc import AsyncIterator
from pathlib import Path

import pytest

from perception.errors import DecompressionBombError
from replay.buffer import ReplayBuffer
from service.assembly import build_log_intake
from service.errors import UploadError
from service.ingestion import ingest_into_buffer
from service.runtime import open_runtime
from service.settings import load_settings
from tests.perception.mcap_fixtures import write_padded_log

MIB = 2**20


@pytest.fixture(scope="module")
def padded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_padded_log(tmp_path_factory.mktemp("budget") / "padded.mcap")


async def _stream(path: Path) -> AsyncIterator[bytes]:
    data = path.read_bytes()
    for start in range(0, len(data), 64 * 1024):
        yield data[start : start + 64 * 1024]


def test_the_upload_store_of_the_settings_refuses_the_padded_log(padded: Path, data_dir: Path) -> None:
    settings = load_settings(data_dir=data_dir)
    with open_runtime(settings) as rt:
        intake = build_log_intake(rt)
        assert intake is not None
        tracemalloc.start()
        with pytest.raises(UploadError, match="decompression bomb refused: .* over its budget"):
            asyncio.run(intake.accept(_stream(padded), "padded.mcap"))
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    assert peak < 8 * MIB  # the file's bytes stream through; no chunk is inflated
    assert [p for p in settings.upload_dir.rglob("*") if p.is_file()] == []


def test_the_worker_refuses_it_before_inflating(padded: Path, data_dir: Path) -> None:
    settings = load_settings(data_dir=data_dir)
    with ReplayBuffer(settings.resolved_database_url, settings.blob_dir) as buffer:
        tracemalloc.start()
        with pytest.raises(DecompressionBombError, match="over its budget"):
            ingest_into_buffer(padded, buffer, settings)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        (record,) = buffer.logs()
    assert peak < 8 * MIB
    assert record.status == "failed" and record.error is not None and "over its budget" in record.error
