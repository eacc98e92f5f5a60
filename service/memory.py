"""Giving the heap that a long-lived process freed back to the operating system (the API, workers).

glibc's malloc keeps what Python, torch and ONNX Runtime free in its arenas (one per thread that allocates, up to 8
per core) instead of returning it: a worker's training round or a hot-swapped model leaves hundreds of MB resident
that nothing uses, and the next round's allocations land beside fragments of the last, so the resident size creeps up
round after round. Two remedies, measured against a baseline without them by ``python -m benchmarks memory``:

* :func:`release_memory` after a job and after a hot swap: ``malloc_trim(0)`` hands every arena's free pages back.
* :func:`limit_arenas` before the threads that allocate most start: fewer arenas, so fewer partly used ones.

Both are glibc's (Linux); elsewhere (macOS, musl) they do nothing and say so by returning False.
"""

from __future__ import annotations

import ctypes
import functools
import gc
import logging
import os
import sys
import threading

log = logging.getLogger(__name__)

# glibc's <malloc.h>: mallopt's parameter for the most arenas malloc creates.
M_ARENA_MAX = -8
# Two arenas: the main thread's and one the others share. Over 15 continual rounds of the small preset a worker capped
# at 2 stayed level where, with the trim alone, it once rose 80 MB in four rounds; pwm's threads that allocate much
# (the sampler, a training loop, the model loader) seldom allocate at the same instant, so they contend little.
ARENA_MAX = 2

_arenas_lock = threading.Lock()
_arenas_limited: bool | None = None  # None: not tried yet in this process


@functools.cache
def _glibc() -> ctypes.CDLL | None:
    """The C library when it is glibc (it has ``malloc_trim`` and ``mallopt``), else None."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None)  # the symbols this process already has loaded: its C library among them
    except OSError:
        return None
    if not (hasattr(libc, "malloc_trim") and hasattr(libc, "mallopt")):  # musl has neither
        return None
    libc.malloc_trim.argtypes = [ctypes.c_size_t]
    libc.malloc_trim.restype = ctypes.c_int
    libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    libc.mallopt.restype = ctypes.c_int
    return libc


def release_memory(collect_garbage: bool = False) -> bool:
    """Hand the heap's free pages back to the operating system (``malloc_trim(0)``, in every arena). With
    ``collect_garbage``, first collect reference cycles, so that what only they kept alive is freed too (a full
    collection holds the GIL for tens of ms: fine after a job, not on a path a request waits for).

    The call runs without the GIL; other threads of the process wait only for the arena being trimmed. Returns
    whether the allocator could be asked (False off glibc)."""
    if collect_garbage:
        gc.collect()
    libc = _glibc()
    if libc is None:
        return False
    libc.malloc_trim(0)
    return True


def limit_arenas(arenas: int = ARENA_MAX) -> bool:
    """Let malloc create at most ``arenas`` arenas from now on (``mallopt(M_ARENA_MAX)``); arenas that exist stay,
    so call it before the threads that allocate start. Once per process (later calls return the first one's
    answer). ``MALLOC_ARENA_MAX`` or a ``glibc.malloc.arena_max`` tunable in the environment is glibc's own setting
    and is left as it is. Returns whether the limit was set."""
    global _arenas_limited
    with _arenas_lock:
        if _arenas_limited is None:
            _arenas_limited = _set_arena_max(arenas)
        return _arenas_limited


def _set_arena_max(arenas: int) -> bool:
    if "MALLOC_ARENA_MAX" in os.environ or "glibc.malloc.arena_max" in os.environ.get("GLIBC_TUNABLES", ""):
        log.debug("malloc arenas: left to the environment's setting")
        return False
    libc = _glibc()
    if libc is None:
        return False
    done = bool(libc.mallopt(M_ARENA_MAX, arenas))
    if not done:
        log.warning("could not limit malloc to %d arenas", arenas)
    return done
