"""A small thread map for the codec: encoding and decoding a batch of samples overlaps across cores."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

_T = TypeVar("_T")
_R = TypeVar("_R")
CODEC_THREADS = max(1, min(4, os.cpu_count() or 1))


def parallel_map(fn: Callable[[_T], _R], items: Sequence[_T]) -> list[_R]:
    """Map over a few threads: the codec (numpy, zstd) and fsync release the GIL, so encoding or decoding a
    batch overlaps across cores. Small batches stay on the calling thread."""
    if len(items) < 4 or CODEC_THREADS == 1:
        return [fn(item) for item in items]
    with ThreadPoolExecutor(max_workers=CODEC_THREADS) as pool:
        return list(pool.map(fn, items))
