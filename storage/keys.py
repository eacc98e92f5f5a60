"""Key rules shared by every backend: relative ``/``-separated names that cannot leave the store."""

from __future__ import annotations

import hashlib

from durable import TMP_PREFIX
from storage.errors import InvalidKeyError


def check_key(key: str) -> str:
    """``key`` when it is a safe relative key, else ``InvalidKeyError``.

    No empty, ``.`` or ``..`` segment, no leading ``/`` or backslash, and no segment that starts like a local
    temporary file (``durable.TMP_PREFIX``), so a folder store can tell a crashed writer's leftovers from objects.
    """
    if not key or len(key) > 1024 or "\\" in key or "\x00" in key:
        raise InvalidKeyError(f"invalid object key {key[:80]!r}")
    for part in key.split("/"):
        if part in ("", ".", "..") or part.startswith(TMP_PREFIX):
            raise InvalidKeyError(f"invalid object key {key[:80]!r}")
    return key


def check_prefix(prefix: str) -> str:
    """A listing or child prefix: empty, or a key that may end with ``/``."""
    if prefix:
        check_key(prefix.rstrip("/") or "/")
    return prefix


def join(prefix: str, key: str) -> str:
    """``key`` below ``prefix`` (either may be empty)."""
    if not prefix:
        return key
    return f"{prefix.rstrip('/')}/{key}" if key else prefix.rstrip("/") + "/"


def sha256_hex(data: bytes) -> str:
    """The content address of some bytes."""
    return hashlib.sha256(data).hexdigest()
