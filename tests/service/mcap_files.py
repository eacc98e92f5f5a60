"""Small real MCAP files for upload tests, written with the mcap writer, plus hand-built hostile ones."""

from __future__ import annotations

import io
import json
import struct
from pathlib import Path

import zstandard
from mcap.writer import CompressionType, Writer

MAGIC = b"\x89MCAP0\r\n"


def small_mcap_bytes(messages: int = 20, seed: int = 0, compression: CompressionType = CompressionType.ZSTD) -> bytes:
    """A valid chunked MCAP with one JSON channel; ``seed`` changes the content (and so the sha256)."""
    buf = io.BytesIO()
    writer = Writer(buf, chunk_size=4096, compression=compression)
    writer.start(profile="", library="pwm-tests")
    schema = writer.register_schema(name="tick", encoding="jsonschema", data=b'{"type": "object"}')
    channel = writer.register_channel(topic="/tick", message_encoding="json", schema_id=schema)
    for i in range(messages):
        data = json.dumps({"i": i, "seed": seed, "pad": "x" * 200}).encode()
        writer.add_message(channel, log_time=i * 1000, data=data, publish_time=i * 1000)
    writer.finish()
    return buf.getvalue()


def write_small_mcap(path: Path, messages: int = 20, seed: int = 0) -> Path:
    path.write_bytes(small_mcap_bytes(messages, seed))
    return path


def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def _string(text: str) -> bytes:
    raw = text.encode()
    return struct.pack("<I", len(raw)) + raw


def _chunk(payload: bytes, declared_uncompressed: int, compression: str) -> bytes:
    body = struct.pack("<QQQI", 0, 0, declared_uncompressed, 0) + _string(compression)
    body += struct.pack("<Q", len(payload)) + payload
    return _record(0x06, body)


def _wrap(chunk: bytes) -> bytes:
    header = _record(0x01, _string("") + _string("pwm-tests"))
    data_end = _record(0x0F, struct.pack("<I", 0))
    footer = _record(0x02, struct.pack("<QQI", 0, 0, 0))
    return MAGIC + header + chunk + data_end + footer + MAGIC


def declared_bomb_bytes(declared: int = 2**40) -> bytes:
    """A 200-byte MCAP whose one chunk claims to inflate to ``declared`` bytes."""
    return _wrap(_chunk(zstandard.ZstdCompressor().compress(b"\0" * 64), declared, "zstd"))


def ratio_bomb_bytes(inflated: int = 16 * 2**20) -> bytes:
    """An honest zstd chunk of zeros: a few KB that really inflate to ``inflated`` bytes."""
    payload = zstandard.ZstdCompressor(level=19).compress(b"\0" * inflated)
    return _wrap(_chunk(payload, inflated, "zstd"))
