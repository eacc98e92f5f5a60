"""Small real MCAP files for upload tests, written with the mcap writer; the hostile ones come from the
perception fixtures."""

from __future__ import annotations

import io
import json
from pathlib import Path

from mcap.writer import CompressionType, Writer

from tests.perception.mcap_fixtures import declared_bomb_bytes
from tests.perception.mcap_fixtures import ratio_bomb_bytes as _ratio_bomb_bytes

__all__ = ["declared_bomb_bytes", "ratio_bomb_bytes", "small_mcap_bytes", "write_small_mcap"]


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


def ratio_bomb_bytes(inflated: int = 16 * 2**20) -> bytes:
    """An honest zstd chunk of zeros: a few KB that really inflate to ``inflated`` bytes (16 MiB here: enough to
    break the ratio cap, small enough to build quickly in every upload test)."""
    return _ratio_bomb_bytes(inflated)
