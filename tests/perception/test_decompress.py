"""Bounded chunk decompression (zstd, lz4, none) and the LZF decoder PCD ``binary_compressed`` needs."""

from __future__ import annotations

import zlib

import lz4.frame
import numpy as np
import pytest
import zstandard

from perception.decompress import CorruptChunkError, inflate_chunk, lzf_decompress
from perception.errors import DecompressionBombError, InvalidLogError


def lzf_compress(data: bytes) -> bytes:
    """A small greedy LZF encoder (liblzf's format) used to write PCD ``binary_compressed`` test files."""
    out = bytearray()
    literals = bytearray()
    table: dict[bytes, int] = {}

    def flush() -> None:
        for start in range(0, len(literals), 32):
            run = literals[start : start + 32]
            out.append(len(run) - 1)
            out.extend(run)
        literals.clear()

    i, n = 0, len(data)
    while i < n:
        key = data[i : i + 3]
        ref = table.get(key) if len(key) == 3 else None
        table[key] = i
        if ref is not None and i - ref - 1 < 8192:
            length = 3
            while i + length < n and length < 264 and data[ref + length] == data[i + length]:
                length += 1
            flush()
            offset = i - ref - 1
            code = length - 2
            if code < 7:
                out.append((code << 5) | (offset >> 8))
            else:
                out.append((7 << 5) | (offset >> 8))
                out.append(code - 7)
            out.append(offset & 0xFF)
            i += length
        else:
            literals.append(data[i])
            i += 1
    flush()
    return bytes(out)


def _sample() -> bytes:
    rng = np.random.default_rng(0)
    return rng.integers(0, 4, 20_000, dtype=np.uint8).tobytes() + bytes(5000) + b"abc" * 300


@pytest.mark.parametrize("compression", ["zstd", "lz4", ""])
def test_inflate_round_trip(compression: str) -> None:
    data = _sample()
    payload = {
        "zstd": lambda: zstandard.ZstdCompressor().compress(data),
        "lz4": lambda: lz4.frame.compress(data),
        "": lambda: data,
    }[compression]()
    assert inflate_chunk(compression, payload, len(data), zlib.crc32(data)) == data


def test_payload_inflating_beyond_its_declared_size_is_a_bomb() -> None:
    payload = zstandard.ZstdCompressor(write_content_size=False).compress(bytes(10_000_000))
    with pytest.raises(DecompressionBombError, match="beyond its declared 1000"):
        inflate_chunk("zstd", payload, 1000)
    with pytest.raises(DecompressionBombError):
        inflate_chunk("lz4", lz4.frame.compress(bytes(10_000_000)), 1000)


def test_short_corrupt_and_bad_crc_payloads() -> None:
    data = _sample()
    with pytest.raises(CorruptChunkError, match="inflates to"):
        inflate_chunk("zstd", zstandard.ZstdCompressor().compress(data), len(data) + 10)
    with pytest.raises(CorruptChunkError, match="corrupt|inflates to 0"):
        inflate_chunk("zstd", b"\x28\xb5\x2f\xfd" + bytes(50), len(data))
    with pytest.raises(CorruptChunkError):
        inflate_chunk("lz4", b"not an lz4 frame at all", len(data))
    with pytest.raises(CorruptChunkError, match="CRC"):
        inflate_chunk("zstd", zstandard.ZstdCompressor().compress(data), len(data), crc=zlib.crc32(data) ^ 1)
    with pytest.raises(CorruptChunkError, match="declared"):
        inflate_chunk("", data, len(data) - 1)
    with pytest.raises(InvalidLogError, match="unsupported compression"):
        inflate_chunk("brotli", data, len(data))


def test_lzf_round_trip_with_overlapping_references() -> None:
    data = _sample() + b"x" * 1000  # a run compresses to overlapping back references
    packed = lzf_compress(data)
    assert len(packed) < len(data)
    assert lzf_decompress(packed, len(data)) == data


def test_lzf_refuses_lies_and_corruption() -> None:
    data = b"abcabcabcabcabcabc" * 50
    packed = lzf_compress(data)
    with pytest.raises(CorruptChunkError, match="outside the output|runs past"):
        lzf_decompress(packed, 100)  # output capped at the declared size
    with pytest.raises(CorruptChunkError, match="inflates to"):
        lzf_decompress(packed, len(data) + 1)
    with pytest.raises(CorruptChunkError, match="back reference"):
        lzf_decompress(bytes([0x20, 0x05]), 10)  # refers before the start
    with pytest.raises(CorruptChunkError, match="literal"):
        lzf_decompress(bytes([31, 1, 2]), 100)  # a 32-byte literal with 2 bytes left
