"""The messages of a scanned MCAP log, in file order, one chunk in memory at a time.

``MessageStream`` walks the records ``perception.logscan`` found, inflating each chunk under the caps (checked
again here, not only in the scan: the file may have changed under us), and yields every message as its channel,
log time and payload bytes. A corrupt chunk costs its own messages: it is skipped and recorded in ``problems``.
Schemas and channels recorded inside chunks (a log without a summary) are learnt on the way. Decoding is left to
the caller (``MessageStream.decoder``), so a reader can decode only the topics it wants.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Callable, Iterator
from typing import Any, BinaryIO

from mcap.opcode import Opcode
from mcap.records import Channel, Schema
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_ros1.decoder import DecoderFactory as Ros1DecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

from perception.decompress import CorruptChunkError
from perception.errors import InvalidLogError
from perception.foxglove_json import FoxgloveJsonDecoderFactory
from perception.logscan import (
    MAGIC,
    RECORD_PREFIX,
    LogLayout,
    check_chunk,
    iter_chunk_records,
    iter_records,
    parse_meta_record,
    read_chunk_header,
    read_chunk_payload,
)

log = logging.getLogger(__name__)

_MESSAGE_FIXED = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time

Decoder = Callable[[bytes], Any]


class MessageStream:
    """Iterate once: ``(channel, log time ns, payload)`` of each message. ``problems`` (shared with the caller)
    collects the chunks skipped as corrupt; ``schemas`` and ``channels`` hold what is known so far."""

    def __init__(
        self,
        stream: BinaryIO,
        layout: LogLayout,
        max_chunk_bytes: int,
        max_ratio: float,
        problems: list[str],
        log_name: str = "",
    ) -> None:
        self._stream = stream
        self._layout = layout
        self._max_chunk_bytes = max_chunk_bytes
        self._max_ratio = max_ratio
        self._log_name = log_name
        self.problems = problems
        self.schemas: dict[int, Schema] = dict(layout.schemas)
        self.channels: dict[int, Channel] = dict(layout.channels)
        # Per stream, never shared: the factories cache decoders by schema id, which another log reuses.
        self._factories = (
            Ros2DecoderFactory(),
            Ros1DecoderFactory(),
            ProtobufDecoderFactory(),
            FoxgloveJsonDecoderFactory(),
        )

    def decoder(self, channel: Channel) -> Decoder | None:
        """The decoder of ``channel``'s messages (ROS 2 CDR, ROS 1, protobuf or Foxglove JSON); None when no
        factory reads its encoding. A schema that cannot be parsed raises whatever its parser raises."""
        schema = self.schemas.get(channel.schema_id)
        for factory in self._factories:
            decoder: Decoder | None = factory.decoder_for(channel.message_encoding, schema)
            if decoder is not None:
                return decoder
        return None

    def __iter__(self) -> Iterator[tuple[Channel, int, memoryview]]:
        stream = self._stream
        for opcode, offset, length in iter_records(stream, len(MAGIC), self._layout.readable_end):
            if opcode == Opcode.CHUNK:
                yield from self._chunk(offset, length)
            elif opcode == Opcode.MESSAGE:
                stream.seek(offset + RECORD_PREFIX)
                item = self._message(memoryview(stream.read(length)), 0, length)
                if item is not None:
                    yield item
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                stream.seek(offset + RECORD_PREFIX)
                self._register(parse_meta_record(opcode, stream.read(length)))
            elif opcode == Opcode.DATA_END:
                return

    def _chunk(self, offset: int, length: int) -> Iterator[tuple[Channel, int, memoryview]]:
        try:
            chunk = read_chunk_header(self._stream, offset, length)
            check_chunk(chunk, self._max_chunk_bytes, self._max_ratio)
            data = read_chunk_payload(self._stream, chunk)
            records = list(iter_chunk_records(data, offset))
        except CorruptChunkError as exc:
            log.warning("%s: skipping %s", self._log_name, exc)
            self.problems.append(str(exc))
            return
        view = memoryview(data)
        for opcode, start, end in records:
            if opcode == Opcode.MESSAGE:
                item = self._message(view, start, end)
                if item is not None:
                    yield item
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                try:
                    self._register(parse_meta_record(opcode, bytes(view[start:end])))
                except InvalidLogError as exc:  # the summary (or an earlier copy) may still know it
                    self.problems.append(f"chunk at byte {offset}: {exc}")

    def _message(self, view: memoryview, start: int, end: int) -> tuple[Channel, int, memoryview] | None:
        if end - start < _MESSAGE_FIXED.size:
            raise InvalidLogError("message record shorter than its fixed fields")
        channel_id, _sequence, log_time, _publish = _MESSAGE_FIXED.unpack_from(view, start)
        channel = self.channels.get(channel_id)
        if channel is None:
            return None
        return channel, int(log_time), view[start + _MESSAGE_FIXED.size : end]

    def _register(self, record: Any) -> None:
        if isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Channel):
            self.channels[record.id] = record
