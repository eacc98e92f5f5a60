"""Issue 17, item 5: decompression judged against a memory budget for the whole log, not chunk by chunk. One chunk
may take at most ``max_chunk_bytes`` (64 MiB: the reader holds one at a time); all chunks together at most
``max_log_ratio`` times the file's size. Both are refused from the chunk headers, before anything is inflated."""

from __future__ import annotations

import tracemalloc
from collections.abc import Callable
from pathlib import Path

import pytest

from perception.errors import DecompressionBombError, NoPointCloudTopicError
from perception.logscan import check_chunk, check_whole_log, iter_records, log_budget, read_chunk_header
from perception.reader import DEFAULT_MAX_CHUNK_BYTES, DEFAULT_MAX_RATIO, open_log
from tests.perception.mcap_fixtures import declared_bomb_bytes, write_padded_log

MIB = 2**20


@pytest.fixture(scope="module")
def padded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_padded_log(tmp_path_factory.mktemp("budget") / "padded.mcap")


def _peak_bytes(action: Callable[[], object]) -> int:
    tracemalloc.start()
    try:
        action()
    except DecompressionBombError:
        pass
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak


def test_each_chunk_passes_the_chunk_caps_on_its_own(padded: Path) -> None:
    with padded.open("rb") as stream:
        size = padded.stat().st_size
        chunks = [read_chunk_header(stream, o, n) for op, o, n in iter_records(stream, 8, size) if op == 0x06]
    assert len(chunks) == 2 and size < 512 * 1024
    for chunk in chunks:
        check_chunk(chunk, DEFAULT_MAX_CHUNK_BYTES, DEFAULT_MAX_RATIO)  # raises nothing
        assert 40 * MIB <= chunk.uncompressed_size < DEFAULT_MAX_CHUNK_BYTES
        assert 100 < chunk.uncompressed_size / chunk.compressed_size < DEFAULT_MAX_RATIO
    assert sum(c.uncompressed_size for c in chunks) > log_budget(size, DEFAULT_MAX_CHUNK_BYTES, 200.0)


def test_chunks_over_the_logs_budget_are_refused_by_the_reader_without_inflating(padded: Path) -> None:
    def read() -> None:
        open_log(padded)

    with pytest.raises(DecompressionBombError, match=r"over its budget of 67108864 \(200 times its"):
        read()
    assert _peak_bytes(read) < 2 * MIB  # headers only: nothing near one chunk's 40 MiB was allocated


def test_the_upload_gate_applies_the_same_budget(padded: Path) -> None:
    def check() -> None:
        with padded.open("rb") as stream:
            check_whole_log(stream, DEFAULT_MAX_CHUNK_BYTES, DEFAULT_MAX_RATIO)

    with pytest.raises(DecompressionBombError, match="over its budget"):
        check()
    assert _peak_bytes(check) < 2 * MIB


def test_the_log_budget_is_a_setting(padded: Path) -> None:
    # Allowed a looser budget, the padded log passes the gate and the reader, which then finds no cloud topic.
    with padded.open("rb") as stream:
        check_whole_log(stream, DEFAULT_MAX_CHUNK_BYTES, DEFAULT_MAX_RATIO, max_log_ratio=1000.0)
    with pytest.raises(NoPointCloudTopicError):
        open_log(padded, max_log_ratio=1000.0)


def test_one_chunk_declaring_500_mib_is_over_the_memory_budget(tmp_path: Path) -> None:
    path = tmp_path / "big-chunk.mcap"
    path.write_bytes(declared_bomb_bytes(500 * MIB))
    with pytest.raises(DecompressionBombError, match=f"524288000 uncompressed bytes, over the cap of {64 * MIB}"):
        open_log(path)
    assert log_budget(1_000_000, DEFAULT_MAX_CHUNK_BYTES, 200.0) == 200_000_000
    assert log_budget(1000, DEFAULT_MAX_CHUNK_BYTES, 200.0) == DEFAULT_MAX_CHUNK_BYTES
