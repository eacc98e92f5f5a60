"""Content-addressed blobs: the bytes of one sample (or one pseudo ground truth) under their sha256, in an object
store (``storage``): the local blob folder by default, an S3 bucket when ``storage.url`` says so.

Each blob is written create-only under ``ab/abcd…`` (one fan-out level: 256 folders keep each below a few thousand
files up to a million blobs, and a new blob rarely needs a new folder): the store makes it appear whole or not at
all, so a reader (or a crash) never sees half a blob under a real key, and a blob already there is left alone (the
same key means the same bytes). Reads check the sha256 against the key, so a torn or bit-rotted object is a
``BlobError`` (``CorruptBlobError`` when the bytes are there but hash otherwise: the reader then quarantines the
samples naming it, ``replay.reader``), never silently wrong data. Objects that no database row names are orphans;
``sweep_orphans`` removes them (and what crashed writers left behind: temporary files, incomplete uploads).

``put_many`` hands the whole batch to the store, which writes it concurrently (on the folder, so the file system
journal can merge the fsyncs; on S3, so round trips overlap), and ``read_many`` reads a batch concurrently from a
remote store, where each read is a round trip, on the process's one pool of reader threads (``shared_pool``).
"""

from __future__ import annotations

import hashlib
import logging
import re
from collections.abc import Container, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from replay import codec
from replay.errors import BlobError
from replay.parallel import shared_pool
from storage import LocalStore, ObjectCorrupt, ObjectNotFound, ObjectStore, StorageError

log = logging.getLogger(__name__)

_KEY = re.compile(r"[0-9a-f]{64}")
_OBJECT = re.compile(r"([0-9a-f]{2})/([0-9a-f]{64})")
_READ_THREADS = 16  # reads from a remote store wait on round trips, not the CPU


class CorruptBlobError(BlobError):
    """A blob whose bytes do not hash to its key: reading it again gives the same bytes, so it is no transient."""

    def __init__(self, key: str) -> None:
        super().__init__(f"blob {key[:12]} is corrupt (sha256 mismatch)")
        self.key = key


@dataclass(frozen=True)
class StoredBlob:
    """Where a blob went: its key, its size, and whether this call wrote it (False: it was already there)."""

    key: str
    nbytes: int
    written: bool


@dataclass(frozen=True)
class SweepReport:
    orphans_removed: int
    orphan_bytes: int
    temp_files_removed: int
    blobs_kept: int


def blob_key(data: bytes) -> str:
    """The content address of some bytes."""
    return hashlib.sha256(data).hexdigest()


class BlobStore:
    """Blobs in ``root`` (a folder, or any ``ObjectStore``); see the module docstring for the guarantees."""

    def __init__(self, root: Path | str | ObjectStore, *, verify: bool = True) -> None:
        try:
            self.objects: ObjectStore = LocalStore(Path(root)) if isinstance(root, str | Path) else root
        except StorageError as exc:
            raise BlobError(str(exc)) from exc
        self.verify = verify

    @property
    def url(self) -> str:
        """Where the blobs are (a folder, or ``s3://bucket/prefix``), for messages."""
        return self.objects.url

    @property
    def root(self) -> Path:
        """The blob folder of a local store (``BlobError`` for a remote one, which has none)."""
        if not isinstance(self.objects, LocalStore):
            raise BlobError(f"blobs in {self.url} are in no local folder")
        return self.objects.root

    # ---- keys --------------------------------------------------------------------------------------------
    @staticmethod
    def object_key(key: str) -> str:
        if not _KEY.fullmatch(key):
            # Keys come from the database; refuse anything that could name an object outside the blobs.
            raise BlobError(f"malformed blob key {key[:80]!r}")
        return f"{key[:2]}/{key}"

    def path(self, key: str) -> Path:
        """The file of a blob in a local store."""
        return self.root / self.object_key(key)

    def exists(self, key: str) -> bool:
        try:
            return self.objects.exists(self.object_key(key))
        except StorageError as exc:
            raise BlobError(f"cannot look up blob {key[:12]}: {exc}") from exc

    # ---- writing -----------------------------------------------------------------------------------------
    def put(self, data: bytes) -> StoredBlob:
        """Store ``data`` under its sha256 (atomically; a no-op when a copy is already there)."""
        return self.put_many([data])[0]

    def put_many(self, blobs: Sequence[bytes]) -> list[StoredBlob]:
        """``put`` for a batch, written concurrently: every blob durable when this returns."""
        keys = [blob_key(data) for data in blobs]
        unique = dict(zip(keys, blobs, strict=True))  # a batch may hold the same bytes twice: write them once
        try:
            written = self.objects.put_many([(self.object_key(k), d) for k, d in unique.items()], create_only=True)
        except StorageError as exc:
            raise BlobError(f"cannot write {len(unique)} blobs: {exc}") from exc
        fresh = {k for k, w in zip(unique, written, strict=True) if w}
        results = []
        for key, data in zip(keys, blobs, strict=True):
            results.append(StoredBlob(key, len(data), written=key in fresh))
            fresh.discard(key)  # the second copy of a key in one batch was not written by this call
        return results

    def delete(self, key: str) -> None:
        """Remove a blob (nothing happens when it is not there)."""
        try:
            self.objects.delete(self.object_key(key))
        except StorageError as exc:
            raise BlobError(f"cannot delete blob {key[:12]}: {exc}") from exc

    def delete_many(self, keys: Sequence[str]) -> None:
        """``delete`` for a batch (one request per thousand on S3)."""
        try:
            self.objects.delete_many([self.object_key(key) for key in keys])
        except StorageError as exc:
            raise BlobError(f"cannot delete {len(keys)} blobs: {exc}") from exc

    # ---- reading -----------------------------------------------------------------------------------------
    def read(self, key: str) -> bytes:
        """The bytes of a blob, checked against its key (``BlobError`` when missing or corrupt)."""
        try:
            return self.objects.get(self.object_key(key), sha256=key if self.verify else None)
        except ObjectNotFound as exc:
            raise BlobError(f"blob {key[:12]} is missing") from exc
        except ObjectCorrupt as exc:
            raise CorruptBlobError(key) from exc
        except StorageError as exc:
            raise BlobError(f"cannot read blob {key[:12]}: {exc}") from exc

    def read_many(self, keys: Sequence[str]) -> list[bytes]:
        """``read`` for a batch: concurrently from a remote store, in turn from the local folder (where a read is
        a page-cache copy, cheaper than a thread hand-off)."""
        if isinstance(self.objects, LocalStore) or len(keys) < 2:
            return [self.read(key) for key in keys]
        return list(shared_pool("blob-read", _READ_THREADS).map(self.read, keys))

    def load(self, key: str, out: Mapping[str, NDArray[np.float32]] | None = None) -> dict[str, NDArray[np.float32]]:
        """The arrays of a blob (see ``codec.decode``)."""
        return codec.decode(self.read(key), out)

    def problem(self, key: str) -> str | None:
        """Why a blob is unusable (missing, torn, wrong hash, undecodable), or None when it is intact."""
        try:
            data = self.objects.get(self.object_key(key), sha256=key)
        except ObjectNotFound:
            return "missing"
        except ObjectCorrupt:
            return "sha256 mismatch"
        except StorageError as exc:
            return f"unreadable: {exc}"
        try:
            codec.decode(data)
        except BlobError as exc:
            return str(exc)
        return None

    def problems(self, keys: Sequence[str]) -> list[str | None]:
        """``problem`` for a batch, as ``read_many`` reads one: concurrently from a remote store, in turn from the
        local folder."""
        if isinstance(self.objects, LocalStore) or len(keys) < 2:
            return [self.problem(key) for key in keys]
        return list(shared_pool("blob-read", _READ_THREADS).map(self.problem, keys))

    # ---- housekeeping ------------------------------------------------------------------------------------
    def keys(self) -> Iterator[str]:
        """Every blob key in the store (temporary files and incomplete uploads excluded)."""
        for key, _ in self._blobs():
            yield key

    def _blobs(self) -> Iterator[tuple[str, int]]:
        try:
            for info in self.objects.list():
                match = _OBJECT.fullmatch(info.key)
                if match and match.group(2).startswith(match.group(1)):
                    yield match.group(2), info.size
        except StorageError as exc:
            raise BlobError(f"cannot list the blobs in {self.url}: {exc}") from exc

    def sweep_orphans(self, known_keys: Container[str], tmp_grace_s: float = 3600.0) -> SweepReport:
        """Delete blobs not in ``known_keys``, and what writers left more than ``tmp_grace_s`` ago.

        The caller must hold the buffer's writer lock, so no row naming a swept key commits meanwhile.
        """
        orphans: list[str] = []
        removed_bytes = kept = 0
        for key, size in self._blobs():
            if key in known_keys:
                kept += 1
            else:
                orphans.append(self.object_key(key))
                removed_bytes += size
        try:
            self.objects.delete_many(orphans)
            tmp_removed = self.objects.abort_stale_writes(older_than_s=tmp_grace_s)
        except StorageError as exc:
            raise BlobError(f"cannot sweep the blobs in {self.url}: {exc}") from exc
        if orphans or tmp_removed:
            log.info(
                "swept %d orphan blobs (%d bytes) and %d temporary files", len(orphans), removed_bytes, tmp_removed
            )
        return SweepReport(len(orphans), removed_bytes, tmp_removed, kept)
