"""CPU thread budgets of pwm's processes, and OpenMP waits that sleep instead of spin.

Training, serving and ingestion share a few cores. torch's CPU kernels run on libgomp (the OpenMP runtime bundled
with the torch 2.13 CPU wheel on Linux; MKL uses it too), whose idle threads by default spin in a barrier before
they sleep: a spinning thread holds a core the other process needs, so a trainer beside a busy process slows to
a fraction of its pace (``benchmarks/bench_contention.py``; figures in ``docs/measurements.md``). libgomp reads
its wait policy once, when it loads, so the variables must be in the environment before ``import torch``:
:func:`prepare_process` runs first thing in every ``pwm`` command, and processes pwm spawns inherit them.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Iterator, Mapping
from contextlib import contextmanager

from service.settings import ThreadSettings

log = logging.getLogger(__name__)

# OMP_WAIT_POLICY=PASSIVE: idle OpenMP threads sleep at once (libgomp then also drops its spin count to 0);
# GOMP_SPINCOUNT=0 says the same to libgomp directly; KMP_BLOCKTIME=0 is the equivalent for Intel's libiomp.
PASSIVE_OPENMP: dict[str, str] = {"OMP_WAIT_POLICY": "PASSIVE", "GOMP_SPINCOUNT": "0", "KMP_BLOCKTIME": "0"}


def openmp_env(threads: ThreadSettings, num_threads: int | None = None) -> dict[str, str]:
    """Environment variables for a process pwm starts: the wait policy, and its thread count when given."""
    env = dict(PASSIVE_OPENMP) if threads.passive_wait else {}
    if num_threads is not None:
        env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = str(num_threads)
    return env


def prepare_process(threads: ThreadSettings) -> None:
    """Put the wait policy into this process's environment (values already set by the user win). Too late for
    this process once torch is imported (libgomp has read them), so that case is logged; children still get it."""
    if not threads.passive_wait:
        return
    for key, value in PASSIVE_OPENMP.items():
        os.environ.setdefault(key, value)
    if "torch" in sys.modules:
        log.debug("torch was imported before the OpenMP wait policy was set; it applies to child processes only")


def lower_thread_priority(niceness: int) -> None:
    """Add ``niceness`` to the calling thread's nice value (Linux schedules threads, so this thread alone yields
    the CPU to the others of its process, such as the event loop). Where threads have no nice value of their own
    (not Linux), or the call is refused, nothing changes."""
    if niceness <= 0 or not sys.platform.startswith("linux"):
        return
    import threading

    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + niceness))
    except OSError as exc:
        log.warning("could not lower the priority of thread %d: %s", tid, exc)


def lower_process_priority(niceness: int) -> None:
    """Add ``niceness`` to this process's nice value, first thing in a worker process: every thread it starts
    afterwards (torch's and OpenMP's pools, the heartbeat) inherits it. Refused or unsupported: nothing changes."""
    if niceness <= 0 or not hasattr(os, "nice"):
        return
    try:
        os.nice(niceness)
    except OSError as exc:
        log.warning("could not lower this process's priority by %d: %s", niceness, exc)


def limit_torch_threads(num_threads: int | None) -> None:
    """torch's intra-op threads of this process (None: leave torch's default, one per core)."""
    if num_threads is None:
        return
    import torch

    torch.set_num_threads(num_threads)


@contextmanager
def child_environment(env: Mapping[str, str | None]) -> Iterator[None]:
    """Set ``env`` while a child process is spawned (it copies the environment at start), then restore. A value
    of None unsets that variable for the spawn."""
    saved = {key: os.environ.get(key) for key in env}
    _apply_environment(env)
    try:
        yield
    finally:
        _apply_environment(saved)


def _apply_environment(env: Mapping[str, str | None]) -> None:
    # One rule for setting and for restoring: restoring a variable that was unset is unsetting it again.
    for key, value in env.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value
