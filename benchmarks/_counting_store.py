"""An ``ObjectStore`` that counts the requests it passes on to another: the scale-out benchmarks' way of saying how
many object-store requests a sample, an ingested minute or a training step costs (used by no product code).

A request is what the wrapped S3 store sends: one per ``put``/``get``/``stat``, one per item of ``put_many``, one
per part of ``put_stream`` plus its start and completion, one per thousand keys of ``delete_many`` (S3's
DeleteObjects), one per thousand objects listed."""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

from storage import ObjectStore
from storage.base import ObjectInfo, PutResult, Source

_PAGE = 1000  # S3 lists and deletes at most this many keys per request


class CountingStore:
    """``inner`` with a count of requests by kind (``put``, ``get``, ``head``, ``list``, ``delete``) in
    ``counts``; a ``child`` shares the counter."""

    def __init__(self, inner: ObjectStore, counts: Counter[str] | None = None, part_size: int = 8 << 20) -> None:
        self.inner = inner
        self.counts: Counter[str] = counts if counts is not None else Counter()
        self._part_size = part_size
        self._lock = threading.Lock()  # put_many and read_many call from threads

    def _add(self, kind: str, n: int = 1) -> None:
        with self._lock:
            self.counts[kind] += n

    def total(self) -> int:
        return sum(self.counts.values())

    @property
    def url(self) -> str:
        return self.inner.url

    def child(self, prefix: str) -> CountingStore:
        child = CountingStore(self.inner.child(prefix), self.counts, self._part_size)
        child._lock = self._lock
        return child

    def put(self, key: str, data: bytes, *, create_only: bool = False) -> None:
        self._add("put")
        self.inner.put(key, data, create_only=create_only)

    def put_many(self, items: Sequence[tuple[str, bytes]], *, create_only: bool = False) -> list[bool]:
        self._add("put", len(items))
        return self.inner.put_many(items, create_only=create_only)

    def put_stream(
        self, key: str, source: Source, *, create_only: bool = False, expected_sha256: str | None = None
    ) -> PutResult:
        result = self.inner.put_stream(key, source, create_only=create_only, expected_sha256=expected_sha256)
        self._add("put", 2 + max(1, -(-result.size // self._part_size)))  # start, parts, complete
        return result

    def get(self, key: str, *, sha256: str | None = None) -> bytes:
        self._add("get")
        return self.inner.get(key, sha256=sha256)

    def download(self, key: str, dest: Path, *, sha256: str | None = None) -> int:
        self._add("get")
        return self.inner.download(key, dest, sha256=sha256)

    def exists(self, key: str) -> bool:
        self._add("head")
        return self.inner.exists(key)

    def stat(self, key: str) -> ObjectInfo | None:
        self._add("head")
        return self.inner.stat(key)

    def delete(self, key: str) -> None:
        self._add("delete")
        self.inner.delete(key)

    def delete_many(self, keys: Iterable[str]) -> None:
        batch = list(keys)
        self._add("delete", -(-len(batch) // _PAGE))
        self.inner.delete_many(batch)

    def list(self, prefix: str = "") -> Iterator[ObjectInfo]:
        self._add("list")
        for i, info in enumerate(self.inner.list(prefix)):
            if i and i % _PAGE == 0:
                self._add("list")
            yield info

    def abort_stale_writes(self, prefix: str = "", older_than_s: float = 3600.0) -> int:
        self._add("list")
        return self.inner.abort_stale_writes(prefix, older_than_s)


def _is_store(store: CountingStore) -> ObjectStore:
    return store  # mypy checks here that CountingStore satisfies the ObjectStore protocol
