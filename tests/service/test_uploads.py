"""Upload storage and the MCAP gate: caps, magic, truncation, decompression bombs, nothing left behind."""

from __future__ import annotations

import asyncio
import hashlib
from collections.abc import AsyncIterator
from pathlib import Path

import pytest

from service.errors import UploadError, UploadTooLargeError
from service.uploads import StoredUpload, UploadStore, _clean_name, check_mcap_file
from tests.service.mcap_files import declared_bomb_bytes, ratio_bomb_bytes, small_mcap_bytes


class CountingStream:
    """Feeds bytes in fixed chunks and counts how many the store pulled (to see it stop early)."""

    def __init__(self, data: bytes, chunk: int = 1024) -> None:
        self.data, self.chunk, self.pulled = data, chunk, 0

    async def __aiter__(self) -> AsyncIterator[bytes]:
        for start in range(0, len(self.data), self.chunk):
            self.pulled += 1
            yield self.data[start : start + self.chunk]


def _receive(store: UploadStore, data: bytes, name: str = "drive.mcap") -> StoredUpload:
    return asyncio.run(store.receive(CountingStream(data), name))


def _leftovers(upload_dir: Path) -> list[Path]:
    return sorted(p for p in upload_dir.rglob("*") if p.is_file())


def test_a_valid_log_is_stored_under_its_sha256(tmp_path: Path) -> None:
    data = small_mcap_bytes(messages=50)
    store = UploadStore(tmp_path, max_bytes=10 * len(data))
    stored = _receive(store, data, name="../../etc/passwd")
    assert stored.sha256 == hashlib.sha256(data).hexdigest()
    assert stored.size_bytes == len(data)
    assert stored.path == tmp_path / f"{stored.sha256}.mcap" and stored.path.read_bytes() == data
    assert stored.original_name == "passwd"  # metadata only, never a path
    assert _leftovers(tmp_path) == [stored.path]
    again = _receive(store, data)
    assert again.path == stored.path and _leftovers(tmp_path) == [stored.path]


def test_above_the_cap_reading_stops_and_nothing_is_kept(tmp_path: Path) -> None:
    data = small_mcap_bytes(messages=200)
    store = UploadStore(tmp_path, max_bytes=len(data) // 4)
    stream = CountingStream(data, chunk=1024)
    with pytest.raises(UploadTooLargeError, match="limit"):
        asyncio.run(store.receive(stream, "big.mcap"))
    assert stream.pulled <= len(data) // 4 // 1024 + 1
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"", "empty upload"),
        (b"PK\x03\x04 this is a zip file" * 10, "MCAP magic"),
        (b"\x89MCAP0\r", "too short"),
        (small_mcap_bytes()[:-300], "truncated"),
        (small_mcap_bytes()[:-1], "truncated"),
        (small_mcap_bytes() + b"junk", "closing magic"),
        (declared_bomb_bytes(), "decompression bomb"),
        (ratio_bomb_bytes(), "decompression bomb"),
    ],
    ids=["empty", "zip", "short", "truncated-middle", "truncated-last-byte", "trailing-junk", "declared", "ratio"],
)
def test_content_that_is_not_a_whole_sane_mcap_is_refused(tmp_path: Path, data: bytes, message: str) -> None:
    store = UploadStore(tmp_path, max_bytes=2**30, max_chunk_bytes=8 * 2**20, max_compression_ratio=1000)
    with pytest.raises(UploadError, match=message):
        _receive(store, data)
    assert _leftovers(tmp_path) == []


def test_a_wrong_start_is_refused_after_the_first_chunk(tmp_path: Path) -> None:
    store = UploadStore(tmp_path, max_bytes=2**30)
    stream = CountingStream(b"GIF89a" + b"\0" * 100_000, chunk=1024)
    with pytest.raises(UploadError, match="magic"):
        asyncio.run(store.receive(stream, "cat.gif"))
    assert stream.pulled == 1


def test_uncompressed_chunks_and_honest_ratios_pass_the_gate(tmp_path: Path) -> None:
    from mcap.writer import CompressionType

    plain = tmp_path / "plain.mcap"
    plain.write_bytes(small_mcap_bytes(messages=30, compression=CompressionType.NONE))
    check_mcap_file(plain, max_chunk_bytes=2**20, max_compression_ratio=10)
    zipped = tmp_path / "zipped.mcap"
    zipped.write_bytes(small_mcap_bytes(messages=30, compression=CompressionType.LZ4))
    check_mcap_file(zipped, max_chunk_bytes=2**20, max_compression_ratio=1000)
    with pytest.raises(UploadError, match="decompression bomb"):
        check_mcap_file(zipped, max_chunk_bytes=100, max_compression_ratio=1000)


def test_client_names_are_reduced_to_printable_metadata() -> None:
    assert _clean_name("C:\\logs\\drive\x00.mcap") == "drive.mcap"
    assert _clean_name("") == "upload.mcap"
    assert len(_clean_name("a" * 1000)) == 200
