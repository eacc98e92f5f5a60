"""Thread pools made once per process (``shared_pool``) and a small thread map over one for the codec: encoding and
decoding a batch of samples overlaps across cores."""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

_T = TypeVar("_T")
_R = TypeVar("_R")
CODEC_THREADS = max(1, min(4, os.cpu_count() or 1))

_pools: dict[tuple[str, int, int], ThreadPoolExecutor] = {}
_pools_lock = threading.Lock()


def shared_pool(name: str, workers: int) -> ThreadPoolExecutor:
    """The process's pool of ``workers`` threads for ``name``, made on first use and kept. Starting a pool's threads
    per batch cost more than a batch of reads from a bucket took (``benchmarks/bench_storage.py``, docs/scaling.md).
    Keyed by process id too: a forked child gets pools of its own, never its parent's threadless ones. Tasks run
    on it must not wait for other tasks of the same pool."""
    key = (name, workers, os.getpid())
    with _pools_lock:
        pool = _pools.get(key)
        if pool is None:
            pool = _pools[key] = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=f"pwm-{name}")
        return pool


def parallel_map(fn: Callable[[_T], _R], items: Sequence[_T]) -> list[_R]:
    """Map over a few threads: the codec (numpy, zstd) and fsync release the GIL, so encoding or decoding a
    batch overlaps across cores. Small batches stay on the calling thread."""
    if len(items) < 4 or CODEC_THREADS == 1:
        return [fn(item) for item in items]
    return list(shared_pool("codec", CODEC_THREADS).map(fn, items))
