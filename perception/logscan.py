"""The layout of an MCAP file, learnt before any message is read: its records, chunk headers, channels and whether
it is complete.

The scan walks the top-level records by seeking over their payloads, so it costs a few bytes per record. It refuses
decompression bombs from the chunk headers alone (declared size over the cap, or an absurd ratio), and also judges
the whole log: the chunks' declared sizes together may not exceed ``log_budget`` (``max_log_ratio`` times the
file's size, and never less than one chunk's cap), so a bomb split into many chunks, each under the per-chunk caps,
is refused as well. It finds where a truncated file stops being readable, and collects schemas and channels from
the summary (or, for a file without one, from inside the chunks, decompressed one at a time under the same caps).
"""

from __future__ import annotations

import io
import logging
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import BinaryIO

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Schema, Statistics

from perception.decompress import SUPPORTED_COMPRESSIONS, CorruptChunkError, inflate_chunk
from perception.errors import DecompressionBombError, InvalidLogError

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
RECORD_PREFIX = 9  # opcode (1 byte) + length (8 bytes)
# Schema, channel and statistics records are small; anything larger is corruption, not data.
MAX_META_RECORD_BYTES = 64 * 2**20
_CHUNK_FIXED = struct.Struct("<QQQII")
# The whole log's declared uncompressed bytes over its file size. Lidar clouds compress a few times at most; a log
# inflating hundreds of times over is padding or a bomb, whatever its chunks declare one by one.
DEFAULT_MAX_LOG_RATIO = 200.0  # start, end, uncompressed size, uncompressed crc, compression length


@dataclass(frozen=True)
class ChunkInfo:
    """A chunk record as its header declares it; ``payload_offset`` is where the compressed bytes start."""

    offset: int
    record_length: int
    compression: str
    compressed_size: int
    uncompressed_size: int
    uncompressed_crc: int
    payload_offset: int


@dataclass
class LogLayout:
    """What the scan learnt. ``readable_end`` is the offset up to which records are complete."""

    size: int
    readable_end: int
    truncated: bool = False
    truncation: str | None = None
    has_summary: bool = False
    chunks: list[ChunkInfo] = field(default_factory=list)
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    message_counts: dict[int, int] | None = None
    corrupt_chunks: list[str] = field(default_factory=list)

    def topics(self) -> dict[str, str]:
        """Topic -> schema name ('' without a schema) of every channel."""
        out: dict[str, str] = {}
        for channel in self.channels.values():
            schema = self.schemas.get(channel.schema_id)
            out[channel.topic] = schema.name if schema is not None else ""
        return out


def iter_records(stream: BinaryIO, start: int, stop: int) -> Iterator[tuple[int, int, int]]:
    """(opcode, offset, payload length) of each complete top-level record in [start, stop); stops at a record that
    runs past ``stop`` (the caller learns the last complete offset from the last yield)."""
    offset = start
    while offset + RECORD_PREFIX <= stop:
        stream.seek(offset)
        prefix = stream.read(RECORD_PREFIX)
        if len(prefix) < RECORD_PREFIX:
            return
        opcode, length = struct.unpack("<BQ", prefix)
        if offset + RECORD_PREFIX + length > stop:
            return
        yield opcode, offset, length
        offset += RECORD_PREFIX + length
        if opcode == Opcode.FOOTER:
            return


def read_chunk_header(stream: BinaryIO, offset: int, length: int) -> ChunkInfo:
    """Parse the fixed part of a chunk record without touching its payload."""
    stream.seek(offset + RECORD_PREFIX)
    fixed = stream.read(_CHUNK_FIXED.size)
    if len(fixed) < _CHUNK_FIXED.size:
        raise InvalidLogError(f"chunk at byte {offset} is cut short")
    _start, _end, uncompressed, crc, name_length = _CHUNK_FIXED.unpack(fixed)
    if name_length > 64:
        raise InvalidLogError(f"chunk at byte {offset} names a {name_length}-byte compression; corrupt header")
    name = stream.read(name_length)
    size_bytes = stream.read(8)
    if len(name) < name_length or len(size_bytes) < 8:
        raise InvalidLogError(f"chunk at byte {offset} is cut short")
    (compressed,) = struct.unpack("<Q", size_bytes)
    payload_offset = offset + RECORD_PREFIX + _CHUNK_FIXED.size + name_length + 8
    if payload_offset + compressed > offset + RECORD_PREFIX + length:
        raise InvalidLogError(f"chunk at byte {offset} declares {compressed} payload bytes beyond its record")
    try:
        compression = name.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InvalidLogError(f"chunk at byte {offset} has an unreadable compression name") from exc
    return ChunkInfo(offset, length, compression, compressed, uncompressed, crc, payload_offset)


def check_chunk(chunk: ChunkInfo, max_chunk_bytes: int, max_ratio: float) -> None:
    """Refuse a chunk before decompressing it: declared size over the cap, absurd ratio, unknown compression."""
    if chunk.compression not in SUPPORTED_COMPRESSIONS:
        raise InvalidLogError(
            f"chunk at byte {chunk.offset} uses unsupported compression {chunk.compression!r} (supported: zstd, lz4)"
        )
    if chunk.uncompressed_size > max_chunk_bytes:
        raise DecompressionBombError(
            f"chunk at byte {chunk.offset} declares {chunk.uncompressed_size} uncompressed bytes, over the cap of "
            f"{max_chunk_bytes}; refused before decompressing"
        )
    if chunk.compression and chunk.uncompressed_size > max_ratio * max(chunk.compressed_size, 1):
        ratio = chunk.uncompressed_size / max(chunk.compressed_size, 1)
        raise DecompressionBombError(
            f"chunk at byte {chunk.offset} declares a compression ratio of {ratio:.0f}:1, over the cap of "
            f"{max_ratio:.0f}:1; refused before decompressing"
        )


def log_budget(file_size: int, max_chunk_bytes: int, max_log_ratio: float) -> int:
    """The most uncompressed bytes all chunks of a ``file_size``-byte log may declare together: ``max_log_ratio``
    times its size, but at least one full chunk (a small log of one big chunk is judged by the chunk caps)."""
    return max(max_chunk_bytes, int(max_log_ratio * file_size))


class _LogBudget:
    """Sums the declared chunk sizes of one log and refuses it once they pass its budget."""

    def __init__(self, file_size: int, max_chunk_bytes: int, max_log_ratio: float) -> None:
        self.file_size, self.max_log_ratio = file_size, max_log_ratio
        self.limit = log_budget(file_size, max_chunk_bytes, max_log_ratio)
        self.declared = 0

    def add(self, chunk: ChunkInfo) -> None:
        self.declared += chunk.uncompressed_size
        if self.declared > self.limit:
            raise DecompressionBombError(
                f"the log's chunks declare {self.declared} uncompressed bytes by byte {chunk.offset}, over its budget "
                f"of {self.limit} ({self.max_log_ratio:.0f} times its {self.file_size} bytes); refused before "
                "decompressing"
            )


def parse_meta_record(opcode: int, payload: bytes) -> Schema | Channel | Statistics:
    """Parse a schema, channel or statistics record payload with the mcap library's own readers."""
    stream = ReadDataStream(io.BytesIO(payload))
    try:
        if opcode == Opcode.SCHEMA:
            return Schema.read(stream)
        if opcode == Opcode.CHANNEL:
            return Channel.read(stream)
        return Statistics.read(stream)
    except (McapError, struct.error, UnicodeDecodeError, ValueError) as exc:
        raise InvalidLogError(f"unreadable {Opcode(opcode).name.lower()} record: {exc}") from exc


def scan_log(
    stream: BinaryIO, max_chunk_bytes: int, max_ratio: float, max_log_ratio: float = DEFAULT_MAX_LOG_RATIO
) -> LogLayout:
    """Scan an open MCAP file. Raises ``InvalidLogError`` for non-MCAP input, ``DecompressionBombError`` for a chunk
    over the caps or chunks over the log's budget (``log_budget``); a truncated file comes back with ``truncated``
    set and ``readable_end`` at the last complete record."""
    stream.seek(0, io.SEEK_END)
    size = stream.tell()
    if size == 0:
        raise InvalidLogError("empty file")
    stream.seek(0)
    if stream.read(len(MAGIC)) != MAGIC:
        raise InvalidLogError("not an MCAP file (bad magic bytes)")
    layout = LogLayout(size=size, readable_end=len(MAGIC))
    budget = _LogBudget(size, max_chunk_bytes, max_log_ratio)
    saw_header = saw_footer = False
    in_summary = False
    for opcode, offset, length in iter_records(stream, len(MAGIC), size):
        layout.readable_end = offset + RECORD_PREFIX + length
        if not saw_header:
            if opcode != Opcode.HEADER:
                raise InvalidLogError(f"first record is opcode {opcode:#x}, not a header; not an MCAP file")
            saw_header = True
        elif opcode == Opcode.CHUNK:
            chunk = read_chunk_header(stream, offset, length)
            check_chunk(chunk, max_chunk_bytes, max_ratio)
            budget.add(chunk)
            layout.chunks.append(chunk)
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.STATISTICS):
            if length > MAX_META_RECORD_BYTES:
                raise InvalidLogError(f"{Opcode(opcode).name.lower()} record at byte {offset} is {length} bytes")
            stream.seek(offset + RECORD_PREFIX)
            record = parse_meta_record(opcode, stream.read(length))
            if isinstance(record, Schema):
                layout.schemas[record.id] = record
            elif isinstance(record, Channel):
                layout.channels[record.id] = record
            else:
                layout.message_counts = dict(record.channel_message_counts)
        elif opcode == Opcode.DATA_END:
            in_summary = True
        elif opcode == Opcode.FOOTER:
            saw_footer = True
    if not saw_header:
        raise InvalidLogError("file holds no complete MCAP header record")
    layout.has_summary = in_summary and saw_footer
    if not saw_footer:
        layout.truncated = True
        layout.truncation = f"log is truncated: readable up to byte {layout.readable_end} of {size}"
        layout.message_counts = None  # counts of a cut file would overstate what can be read
    if not layout.channels and layout.chunks:
        _discover_channels_in_chunks(stream, layout)
    return layout


def check_whole_log(
    stream: BinaryIO, max_chunk_bytes: int, max_ratio: float, max_log_ratio: float = DEFAULT_MAX_LOG_RATIO
) -> None:
    """Refuse, from record headers alone, a file that is not one whole MCAP log within the caps.

    Stricter than ``scan_log`` and cheaper: nothing is parsed or inflated, but a file must hold its footer and
    end with the closing magic (no truncation, no trailing bytes), and every chunk's lengths must agree exactly.
    Raises ``InvalidLogError`` (``DecompressionBombError`` for a chunk over the caps or chunks over the log's budget,
    ``log_budget``). The gate an upload passes
    before it is kept."""
    stream.seek(0, io.SEEK_END)
    size = stream.tell()
    if size < 2 * len(MAGIC) + RECORD_PREFIX:
        raise InvalidLogError(f"not an MCAP file: {size} bytes is too short")
    stream.seek(0)
    if stream.read(len(MAGIC)) != MAGIC:
        raise InvalidLogError("not an MCAP file: it does not start with the MCAP magic")
    end = len(MAGIC)
    budget = _LogBudget(size, max_chunk_bytes, max_log_ratio)
    saw_footer = False
    for opcode, offset, length in iter_records(stream, len(MAGIC), size):
        end = offset + RECORD_PREFIX + length
        if opcode == Opcode.CHUNK:
            chunk = read_chunk_header(stream, offset, length)
            if chunk.payload_offset + chunk.compressed_size != end:
                raise InvalidLogError(f"corrupt MCAP chunk at byte {offset}: its lengths disagree")
            check_chunk(chunk, max_chunk_bytes, max_ratio)
            budget.add(chunk)
            if not chunk.compression and chunk.uncompressed_size != chunk.compressed_size:
                raise InvalidLogError(f"corrupt MCAP chunk at byte {offset}: stored uncompressed, yet its sizes differ")
        elif opcode == Opcode.FOOTER:
            saw_footer = True
    if not saw_footer:
        raise InvalidLogError(f"truncated MCAP file: no complete record at byte {end} of {size}")
    stream.seek(end)
    if stream.read(len(MAGIC)) != MAGIC or end + len(MAGIC) != size:
        raise InvalidLogError("truncated or padded MCAP file: the closing magic is not at the end")


def _discover_channels_in_chunks(stream: BinaryIO, layout: LogLayout) -> None:
    """Without a summary, channels live only inside chunks: inflate each (bounded) and keep schemas and channels."""
    for chunk in layout.chunks:
        try:
            data = read_chunk_payload(stream, chunk)
            for opcode, start, end in iter_chunk_records(data, chunk.offset):
                if opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                    record = parse_meta_record(opcode, bytes(data[start:end]))
                    if isinstance(record, Schema):
                        layout.schemas[record.id] = record
                    elif isinstance(record, Channel):
                        layout.channels[record.id] = record
        except DecompressionBombError:
            raise  # hostile, not merely damaged: refuse the log
        except InvalidLogError as exc:  # a damaged chunk costs its own records, not the log
            layout.corrupt_chunks.append(str(exc))


def read_chunk_payload(stream: BinaryIO, chunk: ChunkInfo) -> bytes | bytearray:
    """Read and inflate one chunk (its header already passed ``check_chunk``)."""
    stream.seek(chunk.payload_offset)
    payload = stream.read(chunk.compressed_size)
    if len(payload) < chunk.compressed_size:
        raise CorruptChunkError(f"chunk at byte {chunk.offset} is cut short")
    return inflate_chunk(
        chunk.compression,
        payload,
        chunk.uncompressed_size,
        chunk.uncompressed_crc,
        where=f"chunk at byte {chunk.offset}",
    )


def iter_chunk_records(data: bytes | bytearray, chunk_offset: int) -> Iterator[tuple[int, int, int]]:
    """(opcode, payload start, payload end) of the records inside an inflated chunk; a record running past the
    end raises ``CorruptChunkError``."""
    pos = 0
    end = len(data)
    while pos < end:
        if pos + RECORD_PREFIX > end:
            raise CorruptChunkError(f"chunk at byte {chunk_offset}: record prefix cut at {pos}")
        opcode, length = struct.unpack_from("<BQ", data, pos)
        start = pos + RECORD_PREFIX
        if start + length > end:
            raise CorruptChunkError(f"chunk at byte {chunk_offset}: record at {pos} runs past the chunk")
        yield opcode, start, start + length
        pos = start + length
