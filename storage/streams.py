"""Reading a ``Source`` (a file object or an iterable of byte chunks) in bounded pieces, never whole."""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Iterator
from typing import BinaryIO

from storage.base import Source

READ_SIZE = 1 << 20


def iter_chunks(source: Source, size: int = READ_SIZE) -> Iterator[bytes]:
    """The stream's bytes as chunks of at most ``size`` bytes from a file object, or as the iterable yields them."""
    read = getattr(source, "read", None)
    if callable(read):
        while chunk := read(size):
            yield bytes(chunk)
        return
    for chunk in source:
        if chunk:
            yield bytes(chunk)


def iter_parts(source: Source, part_size: int) -> Iterator[bytes]:
    """The stream regrouped into parts of exactly ``part_size`` bytes (the last one shorter, never empty unless
    the whole stream is): S3 multipart needs every part but the last at least 5 MiB. Holds one part at a time."""
    pending: list[bytes] = []
    held = 0
    for chunk in iter_chunks(source, min(part_size, READ_SIZE)):
        pending.append(chunk)
        held += len(chunk)
        if held >= part_size:
            joined = b"".join(pending)
            for start in range(0, len(joined) - part_size + 1, part_size):
                yield joined[start : start + part_size]
            rest = joined[len(joined) - len(joined) % part_size :]
            pending, held = ([rest], len(rest)) if rest else ([], 0)
    if pending:
        yield b"".join(pending)


def copy_hashing(chunks: Iterable[bytes], out: BinaryIO) -> tuple[int, str]:
    """Write ``chunks`` to ``out``, hashing them on the way: returns (bytes written, their sha256 hex), so a copy
    can be checked against its content address before it is published."""
    digest = hashlib.sha256()
    size = 0
    for chunk in chunks:
        out.write(chunk)
        digest.update(chunk)
        size += len(chunk)
    return size, digest.hexdigest()
