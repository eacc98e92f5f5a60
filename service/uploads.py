"""Drive-log uploads: streamed to disk under a size cap, checked to be a whole, sane MCAP file, stored under a
server-generated name, deduplicated by sha256, registered in the replay buffer and queued for ingestion.

Nothing half-written survives a refusal: bytes stream into a private ``.incoming`` file that is removed on any
error and renamed into place (``<sha256>.mcap``) only after every check passed. The checks are
``perception.logscan.check_whole_log``'s: record headers only (never decompressing), so a decompression bomb is
refused at the door. An upload that names its cloud or pose topic is also checked to hold them (the summary's
channels, ``perception.topics.choose_topics``), so a misspelt topic is refused with the candidates at once rather
than failing its ingestion later.

With a bucket (``objects``: the store's ``uploads/`` prefix, ``storage.url`` set) an accepted log goes on from the
checked local file to the bucket as ``<sha256>.mcap`` (streamed in multipart parts, its sha256 checked before the
object becomes visible) and the local file is removed: the ingestion job names the object, and whichever worker
claims it, on any host, fetches it into its own upload folder (``fetch_upload``). The job queue's one ingestion
job per log (``unique_on="log_id"``) and the log's unique sha256 make an upload to any replica one ingestion.

An accepted log whose stored bytes no longer hash to its sha256 (bit rot, a damaged disk or bucket) can never become
right by trying again: ``CorruptUploadError`` fails its ingestion at once, and the bytes are moved below
``quarantine/`` (of the bucket's ``uploads/``, or of the upload folder) with a note of why, out of every reader's way
and kept for an operator (``quarantine_upload``). The same log uploaded again is stored and ingested afresh.
"""

from __future__ import annotations

import asyncio
import builtins
import datetime as dt
import hashlib
import json
import logging
import os
import uuid
from collections.abc import AsyncIterable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from sqlalchemy.orm import Session, sessionmaker

from durable import is_disk_full
from perception.errors import DecompressionBombError, InvalidLogError
from perception.logscan import DEFAULT_MAX_LOG_RATIO, MAGIC, check_whole_log, scan_log
from perception.reader import DEFAULT_MAX_CHUNK_BYTES, DEFAULT_MAX_RATIO
from perception.topics import choose_topics
from replay import queries
from replay.db import as_utc
from replay.records import LogRecord
from service.errors import NotFoundError, UploadDiskFullError, UploadError, UploadStorageError, UploadTooLargeError
from service.job_payloads import IngestPayload
from service.jobs import Job, JobKind, JobQueue
from storage import ObjectCorrupt, ObjectNotFound, ObjectStore, StorageError

log = logging.getLogger(__name__)

QUARANTINE = "quarantine"  # below the uploads (bucket prefix or folder): logs whose bytes failed their sha256


class CorruptUploadError(UploadError):
    """An accepted log whose stored bytes do not hash to its sha256: refused for good (retrying reads the same
    bytes), and quarantined."""


@dataclass(frozen=True)
class StoredUpload:
    """A log accepted: its server-side path, content hash and size. ``original_name`` is metadata. With a bucket,
    ``object_key`` names it in the store and ``path`` is where a worker fetches it to (no file is left there)."""

    path: Path
    sha256: str
    size_bytes: int
    original_name: str
    object_key: str | None = None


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
    world: str | None = None  # the simulator's world style for simulated drives; None for uploaded logs


class LogRegistrar(Protocol):
    """The part of ``replay.buffer.ReplayBuffer`` an upload needs."""

    def register_log(
        self, sha256: str, original_name: str, size_bytes: int, path: str | None = None, world: str | None = None
    ) -> Any: ...


class UploadStore:
    """Receives a byte stream into ``upload_dir`` as ``<sha256>.mcap`` (or, with ``objects``, into that store) or
    refuses it, leaving nothing behind."""

    def __init__(
        self,
        upload_dir: Path,
        max_bytes: int,
        max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES,
        max_compression_ratio: float = DEFAULT_MAX_RATIO,
        max_log_ratio: float = DEFAULT_MAX_LOG_RATIO,
        objects: ObjectStore | None = None,
    ) -> None:
        self.upload_dir = Path(upload_dir)
        self.objects = objects
        self.max_bytes = max_bytes
        self.max_chunk_bytes = max_chunk_bytes
        self.max_compression_ratio = max_compression_ratio
        self.max_log_ratio = max_log_ratio

    async def receive(
        self,
        chunks: AsyncIterable[bytes],
        original_name: str | Callable[[], str],
        check: Callable[[Path], None] | None = None,
    ) -> StoredUpload:
        """Stream ``chunks`` to disk, hashing as they come; check the result (and with ``check``, which raises to
        refuse it); move it into place.

        ``original_name`` may be a callable read after the stream ended (a multipart part names its file only
        once its headers have streamed by). Raises ``UploadTooLargeError`` past ``max_bytes`` (reading stops
        there), ``UploadError`` for content that is not a complete, sane MCAP file and ``UploadDiskFullError`` when
        the disk fills. In every case the partial file is removed."""
        incoming = self.upload_dir / ".incoming"
        part = incoming / f"{uuid.uuid4().hex}.part"
        digest = hashlib.sha256()
        size = 0
        head = b""
        try:
            incoming.mkdir(parents=True, exist_ok=True)
            with part.open("wb") as sink:
                async for chunk in chunks:
                    if not chunk:
                        continue
                    size += len(chunk)
                    if size > self.max_bytes:
                        raise UploadTooLargeError(f"upload exceeds the {self.max_bytes}-byte limit")
                    if len(head) < len(MAGIC):
                        head += chunk[: len(MAGIC) - len(head)]
                        # Refuse early: a wrong start means no amount of further bytes makes it a log.
                        if not MAGIC.startswith(head):
                            raise UploadError("not an MCAP file: it does not start with the MCAP magic")
                    digest.update(chunk)
                    sink.write(chunk)
                sink.flush()
                os.fsync(sink.fileno())
            if size == 0:
                raise UploadError("empty upload: an MCAP drive log was expected")
            await asyncio.to_thread(
                check_mcap_file, part, self.max_chunk_bytes, self.max_compression_ratio, self.max_log_ratio
            )
            if check is not None:
                await asyncio.to_thread(check, part)
            sha = digest.hexdigest()
            final = self.upload_dir / f"{sha}.mcap"
            key = await asyncio.to_thread(self._keep, part, final, sha)
        except BaseException as exc:
            part.unlink(missing_ok=True)
            if isinstance(exc, Exception) and is_disk_full(exc):
                raise UploadDiskFullError(
                    "no space left on the server's disk to store the upload; nothing was kept: upload it again "
                    "once space is freed"
                ) from exc
            raise
        name = _clean_name(original_name() if callable(original_name) else original_name)
        log.info("stored upload %s (%d bytes) as %s", name, size, key or final.name)
        return StoredUpload(path=final, sha256=sha, size_bytes=size, original_name=name, object_key=key)

    def _keep(self, part: Path, final: Path, sha: str) -> str | None:
        """Move a checked upload into place: renamed to ``final``, or streamed into the bucket (then removed
        here). Returns its object key with a bucket."""
        if self.objects is None:
            # Same bytes, same name: a re-upload replaces the file with identical content.
            os.replace(part, final)
            return None
        key = upload_key(sha)
        try:
            # Known bytes are there already (content-addressed); otherwise multipart, checked before it shows.
            if not self.objects.exists(key):
                with part.open("rb") as stream:
                    self.objects.put_stream(key, stream, expected_sha256=sha)
        except StorageError as exc:
            raise UploadStorageError(f"the upload could not be stored in {self.objects.url}: {exc}") from exc
        part.unlink(missing_ok=True)
        return key


def fetch_upload(objects: ObjectStore, key: str, dest: Path, sha256: str) -> Path:
    """An uploaded log's file on this host: ``dest`` when a whole copy is there, else downloaded from the store
    (streamed, checked against ``sha256``, appearing whole under ``dest``). ``NotFoundError`` when neither has it."""
    if dest.is_file() and dest.stat().st_size > 0:
        return dest
    dest.parent.mkdir(parents=True, exist_ok=True)
    try:
        objects.download(key, dest, sha256=sha256)
    except ObjectNotFound as exc:
        raise NotFoundError(f"log {key} is neither on this host nor in {objects.url}") from exc
    except ObjectCorrupt as exc:
        reason = f"the stored upload {key} in {objects.url} does not match its sha256 {sha256[:12]}"
        where = quarantine_upload(objects, key, dest.parent, sha256, reason)
        raise CorruptUploadError(f"{reason}: quarantined as {where}; upload the log again") from exc
    return dest


def quarantine_upload(objects: ObjectStore, key: str, scratch: Path, sha256: str, reason: str) -> str:
    """Move the upload ``key`` to ``quarantine/<key>`` of ``objects``, beside a JSON note (``<key>.json``: the
    reason, the sha256 expected and the one the bytes have, when); returns the quarantined key. ``scratch`` is a
    folder on this host the bytes stream through (the store has no rename). Nothing happens to an object another
    host has quarantined already."""
    target = f"{QUARANTINE}/{key}"
    copy = scratch / f"{key}.quarantine"
    try:
        objects.download(key, copy)
        with copy.open("rb") as stream:
            put = objects.put_stream(target, stream)
    except ObjectNotFound:
        return target
    finally:
        copy.unlink(missing_ok=True)
    note = {"reason": reason, "expected_sha256": sha256, "sha256": put.sha256, "bytes": put.size}
    note["quarantined_at"] = dt.datetime.now(dt.UTC).isoformat()
    objects.put(f"{target}.json", json.dumps(note, sort_keys=True).encode())
    objects.delete(key)
    log.error("quarantined upload %s as %s: %s", key, target, reason)
    return target


def quarantine_local_upload(path: Path, upload_dir: Path, sha256: str, reason: str) -> Path:
    """``quarantine_upload`` for a log kept in the upload folder: renamed to ``<upload_dir>/quarantine/``, beside
    its note; returns where it went."""
    folder = upload_dir / QUARANTINE
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / path.name
    note = {"reason": reason, "expected_sha256": sha256, "quarantined_at": dt.datetime.now(dt.UTC).isoformat()}
    (folder / f"{path.name}.json").write_text(json.dumps(note, sort_keys=True))
    os.replace(path, target)
    log.error("quarantined upload %s as %s: %s", path, target, reason)
    return target


def upload_key(sha256: str) -> str:
    """The key of an accepted log below the store's ``uploads/`` prefix (as ``UploadStore`` writes it)."""
    return f"{sha256}.mcap"


def log_file_here(
    record: LogRecord, upload_dir: Path, objects: ObjectStore | None, *, fetch: bool = True
) -> Path | None:
    """A buffer log's file on this host, or None when it has none. The path the ingesting host recorded when it is a
    file here; else, with hosts sharing a bucket (``objects``), the accepted upload under ``upload_dir``, fetched
    (``fetch_upload``) when not there yet. ``fetch`` False only looks (the path it would be fetched to, when the
    bucket holds it): a due-check must not download every log on every host."""
    if record.path and Path(record.path).is_file():
        return Path(record.path)
    if objects is None:
        return None
    key = upload_key(record.sha256)
    dest = upload_dir / key
    if not fetch:
        try:
            return dest if (dest.is_file() or objects.exists(key)) else None
        except StorageError as exc:
            log.warning("cannot look up log %s in %s: %s", key, objects.url, exc)
            return None
    try:
        return fetch_upload(objects, key, dest, record.sha256)
    except NotFoundError:  # a log registered on some host's disk only (``pwm ingest``), never uploaded
        return None
    except CorruptUploadError as exc:  # quarantined now: this log has no usable file anywhere
        log.warning("log %d: %s", record.id, exc)
        return None


def check_mcap_file(
    path: Path, max_chunk_bytes: int, max_compression_ratio: float, max_log_ratio: float = DEFAULT_MAX_LOG_RATIO
) -> None:
    """Raise ``UploadError`` unless ``path`` is one whole MCAP log within the caps (``check_whole_log``)."""
    try:
        with path.open("rb") as stream:
            check_whole_log(stream, max_chunk_bytes, max_compression_ratio, max_log_ratio)
    except DecompressionBombError as exc:
        raise UploadError(f"decompression bomb refused: {exc}") from None
    except InvalidLogError as exc:
        raise UploadError(str(exc)) from None


@dataclass(frozen=True)
class UploadTopics:
    """The topics an upload names for its ingestion; None: the log's only one of that kind."""

    topic: str | None = None
    pose_topic: str | None = None

    def check(self, path: Path, max_chunk_bytes: int, max_compression_ratio: float, max_log_ratio: float) -> None:
        """Raise ``NoPointCloudTopicError`` / ``NoPoseTopicError`` / ``AmbiguousTopicError`` (naming the log's
        topics) unless the named topics are in the log at ``path``; nothing to check when none is named (a log
        without clouds is then refused by its ingestion, as it always was)."""
        if self.topic is None and self.pose_topic is None:
            return
        with path.open("rb") as stream:
            layout = scan_log(stream, max_chunk_bytes, max_compression_ratio, max_log_ratio)
        choose_topics(layout, self.topic, self.pose_topic)


class LogIntake:
    """The upload path of drive logs: store, register in the replay buffer, queue one ingestion job per log."""

    def __init__(
        self, store: UploadStore, buffer: LogRegistrar, jobs: JobQueue, factory: sessionmaker[Session]
    ) -> None:
        self.store = store
        self._buffer = buffer
        self._jobs = jobs
        self._factory = factory

    async def accept(
        self,
        chunks: AsyncIterable[bytes],
        original_name: str | Callable[[], str],
        topics: UploadTopics = UploadTopics(),
    ) -> UploadReceipt:
        """Receive a log; answer with its log id and its ingestion job (the existing ones for known bytes: a
        re-upload keeps the topics of the job it finds). ``topics`` are checked against the log and handed to the
        ingestion job."""
        store = self.store

        def check(part: Path) -> None:
            topics.check(part, store.max_chunk_bytes, store.max_compression_ratio, store.max_log_ratio)

        stored = await store.receive(chunks, original_name, check)
        return await asyncio.to_thread(self._register, stored, topics)

    def _register(self, stored: StoredUpload, topics: UploadTopics) -> UploadReceipt:
        known = self._log_id_for(stored.sha256)
        record = self._buffer.register_log(
            stored.sha256, stored.original_name, stored.size_bytes, path=str(stored.path)
        )
        log_id = int(record.id)
        existing = self._jobs.find(JobKind.INGEST, "log_id", log_id)
        job = self._jobs.enqueue(
            JobKind.INGEST,
            IngestPayload(
                log_id=log_id,
                path=str(stored.path),
                object_key=stored.object_key,
                sha256=stored.sha256,
                topic=topics.topic,
                pose_topic=topics.pose_topic,
            ).dump(),
            unique_on="log_id",
        )
        duplicate = known is not None and existing is not None and existing.id == job.id
        if duplicate:
            log.info("upload %s is log %d again (job %d)", stored.original_name, log_id, job.id)
        return UploadReceipt(log_id, job.id, stored.sha256, stored.size_bytes, duplicate)

    def _log_id_for(self, sha256: str) -> int | None:
        return queries.log_id_for(self._factory, sha256)

    def get(self, log_id: int) -> LogStatus:
        record = queries.log_record(self._factory, log_id)
        if record is None:
            raise NotFoundError(f"log {log_id} does not exist")
        return self._status(record, self._jobs.find(JobKind.INGEST, "log_id", log_id))

    def list(
        self,
        limit: int = 100,
        offset: int = 0,
        sort: str = "id",
        descending: bool = True,
        status: str | None = None,
    ) -> builtins.list[LogStatus]:
        """One page of logs, newest first unless ``sort`` (a ``replay.queries.LOG_SORT_KEYS`` name) says."""
        records = queries.recent_logs(self._factory, limit, offset, sort=sort, descending=descending, status=status)
        jobs = self._jobs.find_each(JobKind.INGEST, "log_id", [record.id for record in records])
        return [self._status(record, jobs.get(record.id)) for record in records]

    def count(self, status: str | None = None) -> int:
        return queries.count_logs(self._factory, status)

    @staticmethod
    def _status(row: LogRecord, job: Job | None) -> LogStatus:
        # The row's columns as they are (LogRecord already typed them), and what its newest job adds.
        return LogStatus(
            **row.model_dump(exclude={"path", "info", "error", "created_at", "updated_at"}),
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
