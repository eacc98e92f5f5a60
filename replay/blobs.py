"""Content-addressed blob files: the bytes of one sample (or one pseudo ground truth) under their sha256.

A blob is written to a temporary file in its final folder, fsynced, renamed into place and the folder fsynced,
so a reader (or a crash) never sees half a blob under a real key. Reads check the sha256 against the key, so a
torn or bit-rotted file is a ``BlobError``, never silently wrong data. Files that no database row names are
orphans; ``sweep_orphans`` removes them (and temporary files a crashed writer left behind).

Keys fan out over one folder level (``ab/abcd…``): 256 folders keep each below a few thousand files up to a
million blobs, and a new blob rarely needs a new folder (each costs two extra fsyncs). ``put_many`` writes a
batch from a few threads so the filesystem journal can merge their fsyncs into one commit, and fsyncs each
folder once per batch.
"""

from __future__ import annotations

import errno
import hashlib
import logging
import os
import re
import time
from collections.abc import Container, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from durable import TMP_PREFIX, fsync_dir, write_file_atomically
from replay import codec
from replay.errors import BlobError

log = logging.getLogger(__name__)

_KEY = re.compile(r"[0-9a-f]{64}")
_WRITER_THREADS = 8  # fsync waits on the disk, not the CPU: a few threads let the journal batch them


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
    """Blobs under ``root``; see the module docstring for the guarantees."""

    def __init__(self, root: Path, *, verify: bool = True) -> None:
        self.root = Path(root)
        self.verify = verify
        self.root.mkdir(parents=True, exist_ok=True)

    # ---- paths -------------------------------------------------------------------------------------------
    def path(self, key: str) -> Path:
        if not _KEY.fullmatch(key):
            # Keys come from the database; refuse anything that could name a path outside the store.
            raise BlobError(f"malformed blob key {key[:80]!r}")
        return self.root / key[:2] / key

    def exists(self, key: str) -> bool:
        return self.path(key).is_file()

    # ---- writing -----------------------------------------------------------------------------------------
    def put(self, data: bytes) -> StoredBlob:
        """Store ``data`` under its sha256 (atomically; a no-op when an intact copy is already there)."""
        return self._put(data, sync_folder=True)

    def put_many(self, blobs: Sequence[bytes]) -> list[StoredBlob]:
        """``put`` for a batch: every blob durable (file and folder fsynced) when this returns."""
        if len(blobs) <= 1:
            return [self.put(b) for b in blobs]
        with ThreadPoolExecutor(max_workers=min(_WRITER_THREADS, len(blobs))) as pool:
            results = list(pool.map(lambda data: self._put(data, sync_folder=False), blobs))
        folders = sorted({self.path(r.key).parent for r in results if r.written})
        try:
            with ThreadPoolExecutor(max_workers=min(_WRITER_THREADS, max(1, len(folders)))) as pool:
                list(pool.map(fsync_dir, folders))
        except OSError as exc:
            raise BlobError(f"cannot sync blob folders: {exc.strerror or exc}") from exc
        return results

    def _put(self, data: bytes, sync_folder: bool) -> StoredBlob:
        key = blob_key(data)
        path = self.path(key)
        try:
            if path.stat().st_size == len(data):
                return StoredBlob(key, len(data), written=False)
        except FileNotFoundError:
            pass
        self._write_atomic(path, data, sync_folder)
        return StoredBlob(key, len(data), written=True)

    def _write_atomic(self, path: Path, data: bytes, sync_folder: bool = True) -> None:
        folder = path.parent
        try:
            if not folder.is_dir():
                folder.mkdir(parents=True, exist_ok=True)
                # A new fan-out folder must itself survive a crash, or the renamed file could vanish.
                fsync_dir(folder.parent)
            write_file_atomically(path, data, sync_folder=sync_folder)
        except OSError as exc:
            reason = "disk full" if exc.errno == errno.ENOSPC else (exc.strerror or str(exc))
            raise BlobError(f"cannot write blob {path.name[:12]}: {reason}") from exc

    def delete(self, key: str) -> bool:
        """Remove a blob; False when it was not there."""
        try:
            self.path(key).unlink()
        except FileNotFoundError:
            return False
        return True

    # ---- reading -----------------------------------------------------------------------------------------
    def read(self, key: str) -> bytes:
        """The bytes of a blob, checked against its key (``BlobError`` when missing or corrupt)."""
        try:
            data = self.path(key).read_bytes()
        except FileNotFoundError as exc:
            raise BlobError(f"blob {key[:12]} is missing") from exc
        except OSError as exc:
            raise BlobError(f"cannot read blob {key[:12]}: {exc.strerror or exc}") from exc
        if self.verify and blob_key(data) != key:
            raise BlobError(f"blob {key[:12]} is corrupt (sha256 mismatch)")
        return data

    def load(self, key: str, out: Mapping[str, NDArray[np.float32]] | None = None) -> dict[str, NDArray[np.float32]]:
        """The arrays of a blob (see ``codec.decode``)."""
        return codec.decode(self.read(key), out)

    def problem(self, key: str) -> str | None:
        """Why a blob is unusable (missing, torn, wrong hash, undecodable), or None when it is intact."""
        try:
            data = self.path(key).read_bytes()
        except FileNotFoundError:
            return "missing"
        except OSError as exc:
            return f"unreadable: {exc.strerror or exc}"
        if blob_key(data) != key:
            return "sha256 mismatch"
        try:
            codec.decode(data)
        except BlobError as exc:
            return str(exc)
        return None

    # ---- housekeeping ------------------------------------------------------------------------------------
    def keys(self) -> Iterator[str]:
        """Every blob key on disk (temporary files excluded)."""
        for path in self._files():
            if _KEY.fullmatch(path.name):
                yield path.name

    def _files(self) -> Iterator[Path]:
        for first in os.scandir(self.root):
            if not (first.is_dir() and len(first.name) == 2):
                continue
            for entry in os.scandir(first.path):
                if entry.is_file():
                    yield Path(entry.path)

    def sweep_orphans(self, known_keys: Container[str], tmp_grace_s: float = 3600.0) -> SweepReport:
        """Delete blobs not in ``known_keys`` and temporary files older than ``tmp_grace_s``.

        The caller must hold the buffer's writer lock, so no row naming a swept key commits meanwhile.
        """
        removed = removed_bytes = tmp_removed = kept = 0
        now = time.time()
        for path in self._files():
            name = path.name
            try:
                if name.startswith(TMP_PREFIX):
                    if now - path.stat().st_mtime >= tmp_grace_s:
                        path.unlink()
                        tmp_removed += 1
                elif _KEY.fullmatch(name):
                    if name in known_keys:
                        kept += 1
                    else:
                        size = path.stat().st_size
                        path.unlink()
                        removed += 1
                        removed_bytes += size
            except FileNotFoundError:
                continue  # removed by someone else meanwhile
        if removed or tmp_removed:
            log.info("swept %d orphan blobs (%d bytes) and %d temporary files", removed, removed_bytes, tmp_removed)
        return SweepReport(removed, removed_bytes, tmp_removed, kept)
