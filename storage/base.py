"""The one small interface every byte of pwm's data goes through (``ObjectStore``), and the values it returns.

Keys are ``/``-separated relative names (``blobs/ab/abcd…``, ``uploads/…``); a store opened on a prefix (``child``)
sees keys below it. What every backend promises:

- an object appears whole or not at all under its key: a reader (or a crash) never sees a partial one. The local
  folder writes a temporary sibling and renames it; S3 makes a PUT or a completed multipart upload visible at once;
- ``create_only`` writes never replace an object (``ObjectExists``): a hard link on the folder, ``If-None-Match: *``
  on S3;
- ``get(key, sha256=…)`` checks the bytes against their content address (``ObjectCorrupt``);
- ``put_stream`` never holds the stream whole (parts of ``part_size`` bytes on S3) and can refuse a stream whose
  sha256 is not the one expected before it becomes visible;
- what a crashed writer leaves (temporary files, incomplete multipart uploads) is invisible to ``get``/``list`` and
  removed by ``abort_stale_writes``; orphan sweeping is ``list`` plus ``delete`` by the caller, who knows which keys
  its index still names.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Protocol, runtime_checkable

# One stream argument type: a file object (``read(n)``) or an iterable of chunks (an HTTP body, a generator).
Source = BinaryIO | Iterable[bytes]


@dataclass(frozen=True)
class ObjectInfo:
    """One listed object: its key (relative to the store), its size and its last modification (epoch seconds)."""

    key: str
    size: int
    modified: float


@dataclass(frozen=True)
class PutResult:
    """What ``put_stream`` wrote: the key, the byte count and the sha256 of the bytes (hashed on the way)."""

    key: str
    size: int
    sha256: str


@runtime_checkable
class ObjectStore(Protocol):
    """Bytes under keys; see the module docstring for what every backend guarantees."""

    @property
    def url(self) -> str:
        """Where the store is, for messages and logs (a path, or ``s3://bucket/prefix``; never credentials)."""
        ...

    def child(self, prefix: str) -> ObjectStore:
        """The same store seen below ``prefix`` (its keys are relative to it); shares the client or folder."""
        ...

    def put(self, key: str, data: bytes, *, create_only: bool = False) -> None:
        """Store ``data`` under ``key`` atomically and durably, replacing what was there unless ``create_only``
        (then ``ObjectExists`` when the key is taken)."""
        ...

    def put_many(self, items: Sequence[tuple[str, bytes]], *, create_only: bool = False) -> list[bool]:
        """``put`` for a batch, written concurrently; every object durable when this returns. Per item, False when
        ``create_only`` found the key taken (left as it was) instead of raising ``ObjectExists``."""
        ...

    def put_stream(
        self, key: str, source: Source, *, create_only: bool = False, expected_sha256: str | None = None
    ) -> PutResult:
        """Store a stream under ``key`` without holding it whole (multipart on S3). With ``expected_sha256`` a
        stream that hashes otherwise is ``ObjectCorrupt`` and nothing becomes visible."""
        ...

    def get(self, key: str, *, sha256: str | None = None) -> bytes:
        """The bytes under ``key`` (``ObjectNotFound``); with ``sha256``, checked against it (``ObjectCorrupt``)."""
        ...

    def download(self, key: str, dest: Path, *, sha256: str | None = None) -> int:
        """Copy the object to the local file ``dest`` (atomically, streamed), checked against ``sha256`` when
        given; returns its size."""
        ...

    def exists(self, key: str) -> bool:
        """Whether an object is under ``key``."""
        ...

    def stat(self, key: str) -> ObjectInfo | None:
        """Size and modification time of the object under ``key``, or None when there is none."""
        ...

    def delete(self, key: str) -> None:
        """Remove the object under ``key``; nothing happens when there is none."""
        ...

    def delete_many(self, keys: Iterable[str]) -> None:
        """``delete`` for many keys (batched on S3: up to 1,000 per request)."""
        ...

    def list(self, prefix: str = "") -> Iterator[ObjectInfo]:
        """Every object below the folder ``prefix`` (``"x"`` and ``"x/"`` both list ``x/…``, not ``xy``; empty:
        all), in no set order; temporary files and incomplete uploads are never listed."""
        ...

    def abort_stale_writes(self, prefix: str = "", older_than_s: float = 3600.0) -> int:
        """Remove what crashed writers left below the folder ``prefix`` (temporary files, incomplete multipart uploads)
        started more than ``older_than_s`` ago; returns how many."""
        ...
