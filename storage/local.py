"""``LocalStore``: objects as files under one folder, the embedded default (no server, no settings).

An object is written to a temporary sibling in its final folder, fsynced, and renamed into place (or hard-linked,
for a create-only write, which fails when the name is taken), then the folder is fsynced: a reader or a crash
never sees half an object. A new folder is fsynced into its parent too, or the renamed file could vanish with it.
``put_many`` writes from a few threads so the file system journal can merge their fsyncs, and syncs each folder
once per batch. Temporary files start with ``durable.TMP_PREFIX``; ``abort_stale_writes`` removes old ones.
"""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from durable import TMP_PREFIX, atomic_output, fsync_dir, is_disk_full, temp_sibling, write_temp_sibling
from storage.base import ObjectInfo, ObjectStore, PutResult, Source
from storage.errors import ObjectCorrupt, ObjectExists, ObjectNotFound, StorageError
from storage.keys import check_key, check_prefix
from storage.streams import copy_hashing, iter_chunks

_WRITER_THREADS = 8  # fsync waits on the disk, not the CPU: a few threads let the journal batch them


def _os_error(what: str, exc: OSError) -> StorageError:
    reason = "disk full" if is_disk_full(exc) else (exc.strerror or str(exc))
    return StorageError(f"cannot {what}: {reason}")


class LocalStore:
    """Objects under the folder ``root`` (created when missing); see the module docstring."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise _os_error(f"create the storage folder {self.root}", exc) from exc

    @property
    def url(self) -> str:
        return str(self.root)

    def child(self, prefix: str) -> LocalStore:
        return LocalStore(self.root / check_key(prefix.strip("/")))

    def path(self, key: str) -> Path:
        """The file that holds ``key`` (it may not exist)."""
        return self.root / check_key(key)

    # ---- writing -----------------------------------------------------------------------------------------
    def put(self, key: str, data: bytes, *, create_only: bool = False) -> None:
        if not self._write(key, data, create_only, sync_folder=True) and create_only:
            raise ObjectExists(f"object {key} already exists")

    def put_many(self, items: Sequence[tuple[str, bytes]], *, create_only: bool = False) -> list[bool]:
        """Write a batch (every object durable when this returns); per item, False when ``create_only`` found the
        key taken and left it as it was."""
        if len(items) <= 1:
            return [self._write(k, d, create_only, sync_folder=True) for k, d in items]
        with ThreadPoolExecutor(max_workers=min(_WRITER_THREADS, len(items))) as pool:
            written = list(pool.map(lambda item: self._write(item[0], item[1], create_only, False), items))
        folders = sorted({self.path(k).parent for (k, _), w in zip(items, written, strict=True) if w})
        try:
            with ThreadPoolExecutor(max_workers=min(_WRITER_THREADS, max(1, len(folders)))) as pool:
                list(pool.map(fsync_dir, folders))
        except OSError as exc:
            raise _os_error("sync object folders", exc) from exc
        return written

    def _write(self, key: str, data: bytes, create_only: bool, sync_folder: bool) -> bool:
        path = self.path(key)
        if create_only and path.is_file():
            return False  # cheaper than writing a temporary file only to find the name taken
        try:
            self._ensure_folder(path.parent)
            tmp = write_temp_sibling(path, data)
            try:
                written = self._publish(tmp, path, create_only)
            finally:
                tmp.unlink(missing_ok=True)
            if written and sync_folder:
                fsync_dir(path.parent)
        except OSError as exc:
            raise _os_error(f"write object {key}", exc) from exc
        return written

    @staticmethod
    def _publish(tmp: Path, path: Path, create_only: bool) -> bool:
        if not create_only:
            os.replace(tmp, path)
            return True
        try:
            os.link(tmp, path)  # atomic create-only: fails when the name exists, never replaces
        except FileExistsError:
            return False
        return True

    def _ensure_folder(self, folder: Path) -> None:
        if folder.is_dir():
            return
        missing = [folder, *(p for p in folder.parents if not p.is_dir())]
        folder.mkdir(parents=True, exist_ok=True)
        for created in reversed(missing):
            fsync_dir(created.parent)  # a new folder must itself survive a crash, or the renamed file could vanish

    def put_stream(
        self, key: str, source: Source, *, create_only: bool = False, expected_sha256: str | None = None
    ) -> PutResult:
        path = self.path(key)
        if create_only and path.is_file():
            raise ObjectExists(f"object {key} already exists")
        try:
            self._ensure_folder(path.parent)
            tmp = temp_sibling(path)
            try:
                with open(tmp, "xb") as out:
                    size, sha256 = copy_hashing(iter_chunks(source), out)
                    out.flush()
                    os.fsync(out.fileno())
                if expected_sha256 is not None and sha256 != expected_sha256:
                    raise ObjectCorrupt(f"stream for {key} does not hash to {expected_sha256[:12]}")
                if not self._publish(tmp, path, create_only):
                    raise ObjectExists(f"object {key} already exists")
            finally:
                tmp.unlink(missing_ok=True)
            fsync_dir(path.parent)
        except OSError as exc:
            raise _os_error(f"write object {key}", exc) from exc
        return PutResult(key, size, sha256)

    # ---- reading -----------------------------------------------------------------------------------------
    def get(self, key: str, *, sha256: str | None = None) -> bytes:
        try:
            data = self.path(key).read_bytes()
        except (FileNotFoundError, IsADirectoryError, NotADirectoryError) as exc:
            raise ObjectNotFound(f"object {key} is missing") from exc
        except OSError as exc:
            raise _os_error(f"read object {key}", exc) from exc
        if sha256 is not None and hashlib.sha256(data).hexdigest() != sha256:
            raise ObjectCorrupt(f"object {key} is corrupt (sha256 mismatch)")
        return data

    def download(self, key: str, dest: Path, *, sha256: str | None = None) -> int:
        src = self.path(key)
        try:
            with open(src, "rb") as fh, atomic_output(dest) as out:
                size, copied = copy_hashing(iter_chunks(fh), out)
                if sha256 is not None and copied != sha256:
                    raise ObjectCorrupt(f"object {key} is corrupt (sha256 mismatch)")
        except (FileNotFoundError, IsADirectoryError) as exc:
            if not src.is_file():
                raise ObjectNotFound(f"object {key} is missing") from exc
            raise _os_error(f"download object {key} to {dest}", exc) from exc
        except OSError as exc:
            raise _os_error(f"download object {key} to {dest}", exc) from exc
        return size

    def exists(self, key: str) -> bool:
        return self.path(key).is_file()

    def stat(self, key: str) -> ObjectInfo | None:
        try:
            st = self.path(key).stat()
        except (FileNotFoundError, NotADirectoryError):
            return None
        return ObjectInfo(key, st.st_size, st.st_mtime) if os.path.isfile(self.path(key)) else None

    # ---- housekeeping ------------------------------------------------------------------------------------
    def delete(self, key: str) -> None:
        try:
            self.path(key).unlink()
        except (FileNotFoundError, NotADirectoryError):
            pass
        except IsADirectoryError:
            pass  # a folder is no object
        except OSError as exc:
            raise _os_error(f"delete object {key}", exc) from exc

    def delete_many(self, keys: Iterable[str]) -> None:
        for key in keys:
            self.delete(key)

    def list(self, prefix: str = "") -> Iterator[ObjectInfo]:
        for path, rel in self._walk(check_prefix(prefix)):
            if not path.name.startswith(TMP_PREFIX):
                try:
                    st = path.stat()
                except FileNotFoundError:
                    continue  # removed meanwhile
                yield ObjectInfo(rel, st.st_size, st.st_mtime)

    def _walk(self, prefix: str) -> Iterator[tuple[Path, str]]:
        """Files below the folder ``prefix`` (temporary ones included), with their keys."""
        folder = prefix.strip("/")
        stack = [(self.root / folder if folder else self.root, folder)]
        while stack:
            path, rel = stack.pop()
            try:
                entries = list(os.scandir(path))
            except (FileNotFoundError, NotADirectoryError):
                continue
            for entry in entries:
                key = f"{rel}/{entry.name}" if rel else entry.name
                if entry.is_dir(follow_symlinks=False):
                    stack.append((Path(entry.path), key))
                elif entry.is_file(follow_symlinks=False):
                    yield Path(entry.path), key

    def abort_stale_writes(self, prefix: str = "", older_than_s: float = 3600.0) -> int:
        removed = 0
        now = time.time()
        for path, _ in self._walk(check_prefix(prefix)):
            if not path.name.startswith(TMP_PREFIX):
                continue
            try:
                if now - path.stat().st_mtime >= older_than_s:
                    path.unlink()
                    removed += 1
            except FileNotFoundError:
                continue
        return removed


def _is_store(store: LocalStore) -> ObjectStore:
    return store  # mypy checks here that LocalStore satisfies the ObjectStore protocol
