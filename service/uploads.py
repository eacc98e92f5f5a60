"""Drive-log uploads: streamed to disk under a size cap, checked to be a whole, sane MCAP file, stored under a
server-generated name, deduplicated by sha256, registered in the replay buffer and queued for ingestion.

Nothing half-written survives a refusal: bytes stream into a private ``.incoming`` file that is removed on any
error and renamed into place (``<sha256>.mcap``) only after every check passed. The checks read record headers
only (never decompress): the MCAP magic at both ends, every record inside the file, and every chunk's declared
uncompressed size and compression ratio against the caps, so a decompression bomb is refused at the door.
"""

from __future__ import annotations

import asyncio
import builtins
import datetime as dt
import hashlib
import logging
import os
import struct
import uuid
from collections.abc import AsyncIterable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from replay.db import as_utc
from replay.schema import LogRow
from service.errors import NotFoundError, UploadError, UploadTooLargeError
from service.jobs import Job, JobQueue

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER = 0x02
_OP_CHUNK = 0x06
_KNOWN_COMPRESSIONS = ("", "zstd", "lz4")
_RECORD_HEADER = struct.Struct("<BQ")  # opcode, content length
_CHUNK_FIXED = struct.Struct("<QQQII")  # start time, end time, uncompressed size, crc, compression length


@dataclass(frozen=True)
class StoredUpload:
    """A log accepted onto disk: its server-side path, content hash and size. ``original_name`` is metadata."""

    path: Path
    sha256: str
    size_bytes: int
    original_name: str


@dataclass(frozen=True)
class UploadReceipt:
    """What an upload produced: the log's id, its ingestion job, and whether the bytes were seen before."""

    log_id: int
    job_id: int
    sha256: str
    size_bytes: int
    duplicate: bool


@dataclass(frozen=True)
class LogStatus:
    """A drive log as the API reports it: its row in ``logs`` and its newest ingestion job."""

    id: int
    sha256: str
    original_name: str
    size_bytes: int
    status: str
    split: str
    progress: float
    frames: int
    frames_skipped: int
    samples: int
    path_length_m: float
    error: str | None
    created_at: dt.datetime | None
    updated_at: dt.datetime | None
    job_id: int | None
    job_status: str | None
    job_progress: dict[str, Any]


class LogRegistrar(Protocol):
    """The part of ``replay.buffer.ReplayBuffer`` an upload needs."""

    def register_log(
        self, sha256: str, original_name: str, size_bytes: int, path: str | None = None, world: str | None = None
    ) -> Any: ...


class UploadStore:
    """Receives a byte stream into ``upload_dir`` as ``<sha256>.mcap`` or refuses it, leaving nothing behind."""

    def __init__(
        self,
        upload_dir: Path,
        max_bytes: int,
        max_chunk_bytes: int = 512 * 2**20,
        max_compression_ratio: float = 1000.0,
    ) -> None:
        self.upload_dir = Path(upload_dir)
        self.max_bytes = max_bytes
        self.max_chunk_bytes = max_chunk_bytes
        self.max_compression_ratio = max_compression_ratio

    async def receive(self, chunks: AsyncIterable[bytes], original_name: str | Callable[[], str]) -> StoredUpload:
        """Stream ``chunks`` to disk, hashing as they come; check the result; move it into place.

        ``original_name`` may be a callable read after the stream ended (a multipart part names its file only
        once its headers have streamed by). Raises ``UploadTooLargeError`` past ``max_bytes`` (reading stops
        there) and ``UploadError`` for content that is not a complete, sane MCAP file. In both cases the partial
        file is removed."""
        incoming = self.upload_dir / ".incoming"
        incoming.mkdir(parents=True, exist_ok=True)
        part = incoming / f"{uuid.uuid4().hex}.part"
        digest = hashlib.sha256()
        size = 0
        head = b""
        try:
            with part.open("wb") as sink:
                async for chunk in chunks:
                    if not chunk:
                        continue
                    size += len(chunk)
                    if size > self.max_bytes:
                        raise UploadTooLargeError(f"upload exceeds the {self.max_bytes}-byte limit")
                    if len(head) < len(MCAP_MAGIC):
                        head += chunk[: len(MCAP_MAGIC) - len(head)]
                        # Refuse early: a wrong start means no amount of further bytes makes it a log.
                        if not MCAP_MAGIC.startswith(head):
                            raise UploadError("not an MCAP file: it does not start with the MCAP magic")
                    digest.update(chunk)
                    sink.write(chunk)
                sink.flush()
                os.fsync(sink.fileno())
            if size == 0:
                raise UploadError("empty upload: an MCAP drive log was expected")
            await asyncio.to_thread(check_mcap_file, part, self.max_chunk_bytes, self.max_compression_ratio)
            sha = digest.hexdigest()
            final = self.upload_dir / f"{sha}.mcap"
            # Same bytes, same name: a re-upload replaces the file with identical content.
            os.replace(part, final)
        except BaseException:
            part.unlink(missing_ok=True)
            raise
        name = _clean_name(original_name() if callable(original_name) else original_name)
        log.info("stored upload %s (%d bytes) as %s", name, size, final.name)
        return StoredUpload(path=final, sha256=sha, size_bytes=size, original_name=name)


def check_mcap_file(path: Path, max_chunk_bytes: int, max_compression_ratio: float) -> None:
    """Walk the record headers of an MCAP file; raise ``UploadError`` unless it is complete and within the caps.

    Reads only headers (seeking over record bodies), so it costs microseconds per record and never inflates."""
    size = path.stat().st_size
    magic_len = len(MCAP_MAGIC)
    if size < 2 * magic_len + _RECORD_HEADER.size:
        raise UploadError(f"not an MCAP file: {size} bytes is too short")
    with path.open("rb") as stream:
        if stream.read(magic_len) != MCAP_MAGIC:
            raise UploadError("not an MCAP file: it does not start with the MCAP magic")
        offset = magic_len
        while True:
            if offset + _RECORD_HEADER.size > size:
                raise UploadError(f"truncated MCAP file: it ends inside a record header at byte {offset}")
            stream.seek(offset)
            opcode, length = _RECORD_HEADER.unpack(stream.read(_RECORD_HEADER.size))
            body_start = offset + _RECORD_HEADER.size
            if body_start + length > size:
                raise UploadError(f"truncated MCAP file: a record at byte {offset} runs past the end")
            if opcode == _OP_CHUNK:
                _check_chunk(stream, body_start, length, max_chunk_bytes, max_compression_ratio)
            offset = body_start + length
            if opcode == _OP_FOOTER:
                break
        stream.seek(offset)
        if stream.read(magic_len) != MCAP_MAGIC or offset + magic_len != size:
            raise UploadError("truncated or padded MCAP file: the closing magic is not at the end")


def _check_chunk(stream: Any, start: int, length: int, max_bytes: int, max_ratio: float) -> None:
    if length < _CHUNK_FIXED.size + 8:
        raise UploadError(f"corrupt MCAP chunk at byte {start}: {length} bytes is too short")
    stream.seek(start)
    _, _, uncompressed, _, name_len = _CHUNK_FIXED.unpack(stream.read(_CHUNK_FIXED.size))
    if name_len > 64 or _CHUNK_FIXED.size + name_len + 8 > length:
        raise UploadError(f"corrupt MCAP chunk at byte {start}: bad compression name length")
    compression = stream.read(name_len).decode("utf-8", errors="replace")
    (records_len,) = struct.unpack("<Q", stream.read(8))
    if _CHUNK_FIXED.size + name_len + 8 + records_len != length:
        raise UploadError(f"corrupt MCAP chunk at byte {start}: its lengths disagree")
    if compression not in _KNOWN_COMPRESSIONS:
        raise UploadError(f"MCAP chunk at byte {start} uses unsupported compression {compression!r}")
    if uncompressed > max_bytes:
        raise UploadError(
            f"decompression bomb refused: a chunk declares {uncompressed} uncompressed bytes (limit {max_bytes})"
        )
    if compression == "" and uncompressed != records_len:
        raise UploadError(f"corrupt MCAP chunk at byte {start}: uncompressed size disagrees with its length")
    if compression and uncompressed > max_ratio * max(records_len, 1):
        raise UploadError(
            f"decompression bomb refused: a chunk inflates {uncompressed / max(records_len, 1):.0f}x "
            f"(limit {max_ratio:.0f}x)"
        )


class LogIntake:
    """The upload path of drive logs: store, register in the replay buffer, queue one ingestion job per log."""

    def __init__(
        self, store: UploadStore, buffer: LogRegistrar, jobs: JobQueue, factory: sessionmaker[Session]
    ) -> None:
        self.store = store
        self._buffer = buffer
        self._jobs = jobs
        self._factory = factory

    async def accept(self, chunks: AsyncIterable[bytes], original_name: str | Callable[[], str]) -> UploadReceipt:
        """Receive a log; answer with its log id and its ingestion job (the existing ones for known bytes)."""
        stored = await self.store.receive(chunks, original_name)
        return await asyncio.to_thread(self._register, stored)

    def _register(self, stored: StoredUpload) -> UploadReceipt:
        known = self._log_id_for(stored.sha256)
        record = self._buffer.register_log(
            stored.sha256, stored.original_name, stored.size_bytes, path=str(stored.path)
        )
        log_id = int(record.id)
        existing = self._jobs.find("ingest", "log_id", log_id)
        job = self._jobs.enqueue(
            "ingest", {"log_id": log_id, "path": str(stored.path), "sha256": stored.sha256}, unique_on="log_id"
        )
        duplicate = known is not None and existing is not None and existing.id == job.id
        if duplicate:
            log.info("upload %s is log %d again (job %d)", stored.original_name, log_id, job.id)
        return UploadReceipt(log_id, job.id, stored.sha256, stored.size_bytes, duplicate)

    def _log_id_for(self, sha256: str) -> int | None:
        with self._factory() as session:
            return session.scalars(select(LogRow.id).where(LogRow.sha256 == sha256)).first()

    def get(self, log_id: int) -> LogStatus:
        with self._factory() as session:
            row = session.get(LogRow, log_id)
            if row is None:
                raise NotFoundError(f"log {log_id} does not exist")
            return self._status(row, self._jobs.find("ingest", "log_id", log_id))

    def list(self, limit: int = 100, offset: int = 0) -> builtins.list[LogStatus]:
        """Logs, newest first."""
        with self._factory() as session:
            rows = session.scalars(select(LogRow).order_by(LogRow.id.desc()).limit(limit).offset(offset)).all()
            return [self._status(row, self._jobs.find("ingest", "log_id", row.id)) for row in rows]

    def count(self) -> int:
        with self._factory() as session:
            return int(session.scalar(select(func.count()).select_from(LogRow)) or 0)

    @staticmethod
    def _status(row: LogRow, job: Job | None) -> LogStatus:
        return LogStatus(
            id=row.id,
            sha256=row.sha256,
            original_name=row.original_name,
            size_bytes=row.size_bytes,
            status=row.status,
            split=row.split,
            progress=float(row.progress or 0.0),
            frames=row.frames or 0,
            frames_skipped=row.frames_skipped or 0,
            samples=row.samples or 0,
            path_length_m=float(row.path_length_m or 0.0),
            error=row.error or (job.error if job is not None and job.status == "failed" else None),
            created_at=as_utc(row.created_at),
            updated_at=as_utc(row.updated_at),
            job_id=job.id if job is not None else None,
            job_status=job.status if job is not None else None,
            job_progress=job.progress if job is not None else {},
        )


def _clean_name(name: str) -> str:
    """The client's file name as metadata only: its last path part, printable, at most 200 characters."""
    base = name.replace("\\", "/").rsplit("/", 1)[-1]
    printable = "".join(ch for ch in base if ch.isprintable())
    return printable[:200] or "upload.mcap"
