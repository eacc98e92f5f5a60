"""Atomic, durable writes on POSIX file systems: write under a temporary sibling name, fsync, rename, fsync the
folder that holds it.

A rename within one folder is atomic, so a reader sees the old entry or the new one, never a half-written one.
The fsyncs make the outcome survive power loss: the file's bytes before the rename (or the rename could land
first and expose an empty file after a crash), the folder after it (or the rename itself could be lost).
Temporary names start with ``TMP_PREFIX``, so sweepers can tell a crashed writer's leftovers from real entries.
"""

from __future__ import annotations

import os
import secrets
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

TMP_PREFIX = ".tmp-"


def fsync_dir(path: Path) -> None:
    """Make the entries of folder ``path`` (creations, renames, removals) durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_file(path: Path) -> None:
    """Make the bytes of an already written file durable."""
    with open(path, "rb") as fh:
        os.fsync(fh.fileno())


def temp_sibling(path: Path) -> Path:
    """A fresh temporary name in ``path``'s folder (same file system, so the final rename is atomic)."""
    return path.with_name(f"{TMP_PREFIX}{path.name}-{os.getpid()}-{secrets.token_hex(4)}")


def write_temp_sibling(path: Path, data: bytes) -> Path:
    """Write ``data`` to a fresh temporary sibling of ``path`` and fsync it; returns the sibling, for the caller to
    rename or link into place (and remove if that fails). On any error here the sibling is removed."""
    tmp = temp_sibling(path)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
            os.fsync(fd)
        finally:
            os.close(fd)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return tmp


def write_file_atomically(path: Path, data: bytes | str, *, sync_folder: bool = True) -> None:
    """Replace ``path`` with ``data`` atomically and durably.

    ``sync_folder=False`` leaves the folder's fsync to the caller, who can then sync a folder once for a whole
    batch of files (``fsync_dir``). On any error the temporary file is removed and the error propagates.
    """
    tmp = write_temp_sibling(path, data.encode() if isinstance(data, str) else data)
    try:
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if sync_folder:
        fsync_dir(path.parent)


@contextmanager
def atomic_output(path: Path) -> Iterator[BinaryIO]:
    """A binary stream to write ``path`` through: a temporary sibling that replaces ``path`` whole, durably, when
    the block ends cleanly; an exception inside the block removes it, and ``path`` is left as it was."""
    tmp = temp_sibling(path)
    try:
        with open(tmp, "xb") as stream:
            yield stream
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    fsync_dir(path.parent)


@contextmanager
def atomic_folder(final: Path, *, replace: bool = False) -> Iterator[Path]:
    """Yield a temporary sibling folder to fill; on a clean exit it becomes ``final`` whole.

    Every file in it and the folder itself are fsynced, the folder is renamed to ``final`` and the parent is
    fsynced. An existing ``final`` is replaced when ``replace`` is set; otherwise it is kept and the new copy
    dropped (for content-addressed folders, where the same name means the same content, so a concurrent writer
    that got there first already wrote it). An exception inside the block removes the temporary folder.
    """
    parent = final.parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_sibling(final)
    tmp.mkdir()
    try:
        yield tmp
        for entry in sorted(tmp.rglob("*")):
            (fsync_dir if entry.is_dir() else fsync_file)(entry)
        fsync_dir(tmp)
        if replace and final.exists():
            shutil.rmtree(final)
        try:
            os.replace(tmp, final)
        except OSError:
            if replace or not final.is_dir():
                raise
            shutil.rmtree(tmp, ignore_errors=True)  # written meanwhile under the same name: keep that one
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    fsync_dir(parent)
