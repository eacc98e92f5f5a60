"""Whether an error means "the disk is full": the one test every layer uses to tell a full disk (which frees up,
so the work is worth retrying later) from a bad input or a bug.
"""

from __future__ import annotations

import errno
import os

FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
# Writers outside Python's io report a full disk only in their message: safetensors' Rust writer ("No space left
# on device (os error 28)"), shutil.copytree (the collected per-file errors) and SQLite (SQLITE_FULL).
_FULL_TEXTS = (*(os.strerror(code) for code in sorted(FULL_ERRNOS)), "database or disk is full")


def is_disk_full(exc: BaseException) -> bool:
    """True when ``exc``, or an error it was raised from or while handling, says that no space (or quota) is left."""
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        seen.add(id(current))
        if isinstance(current, OSError) and current.errno in FULL_ERRNOS:
            return True
        text = str(current)
        if any(marker in text for marker in _FULL_TEXTS):
            return True
        current = current.__cause__ or current.__context__
    return False
