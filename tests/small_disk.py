"""A real small filesystem for the disk-full tests (``benchmarks._faults_disk.SmallDisk``, which the fault benchmark
fills too): mounted for one test, skipped with the reason where mounting is not permitted (not root, say)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from benchmarks._faults_disk import DiskUnavailable, SmallDisk


@contextmanager
def small_disk(path: Path, size_bytes: int) -> Iterator[SmallDisk]:
    disk = SmallDisk(path, size_bytes)
    try:
        disk.mount()
    except DiskUnavailable as exc:
        pytest.skip(f"no small filesystem to fill here: {exc}")
    try:
        yield disk
    finally:
        disk.unmount()
