"""Memory a long-lived process frees goes back to the operating system: a swapped-out model is freed at once (no
reference left behind, not even by the batcher waiting for the next request), the heap a job or a swap freed is
trimmed, and malloc's arenas are capped (``service.memory``). RSS is read from ``/proc`` (Linux, glibc)."""

from __future__ import annotations

import asyncio
import gc
import subprocess
import sys
import weakref
from pathlib import Path
from typing import Any

import pytest

from replay.db import make_engine, session_factory
from replay.migrate import upgrade
from replay.schema import Base
from service.jobs import JobQueue
from service.memory import release_memory
from service.model_loading import ServableModel, load_world_model
from service.registry import ModelRegistry, ModelVersion
from service.serving import SamplingService
from service.settings import load_settings
from service.wire_state import stacked_state
from service.worker import JobContext, Worker
from tests.api.conftest import Checkpoint, partial_road, train_tiny

GLIBC = sys.platform.startswith("linux") and release_memory()
needs_glibc = pytest.mark.skipif(not GLIBC, reason="malloc_trim and mallopt are glibc's")

BLOCK = 1000  # bytes: above pymalloc's 512, below malloc's mmap threshold, so each block lives in an arena
BLOCKS = 80_000  # 80 MB
_pinned: list[bytes] = []  # the last block of each fragmenting job stays alive, so the heap's top cannot shrink


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def _fragment() -> int:
    """Allocate 80 MB of small blocks and free all but the last: the free pages lie below a live block."""
    blocks = [bytes(BLOCK) for _ in range(BLOCKS)]
    _pinned.append(blocks[-1])
    return len(blocks)


@pytest.fixture(scope="module")
def tiny_pair(tmp_path_factory: pytest.TempPathFactory) -> tuple[Checkpoint, Checkpoint]:
    root = tmp_path_factory.mktemp("memory-models")
    return train_tiny(root / "a", seed=0), train_tiny(root / "b", seed=1)


def test_a_swapped_out_model_is_freed_by_its_last_reference_even_with_no_request_after_the_swap(
    sqlite_url: str, tiny_pair: tuple[Checkpoint, Checkpoint]
) -> None:
    """Before the fix the batcher's loop kept the last pass's model while it waited for the next request: an idle API
    held every model it had swapped out, one at a time, until a request came."""
    engine = make_engine(sqlite_url)
    Base.metadata.create_all(engine)
    registry = ModelRegistry(session_factory(engine))
    first, second = tiny_pair
    for checkpoint in tiny_pair:
        registry.register("world-model", checkpoint.version, checkpoint.path, "tiny")
    loaded: list[weakref.ref[ServableModel]] = []

    def loader(version: ModelVersion) -> ServableModel:
        model = load_world_model(version)
        loaded.append(weakref.ref(model))
        return model

    async def scenario() -> None:
        service = SamplingService(registry, loader)
        await service.start(watch=False)
        try:
            assert service.model_version == first.version
            await service.sample(stacked_state(partial_road()), 2, seed=0)  # a pass on the first model
            registry.promote(second.version)
            assert await service.refresh() is True
            assert service.model_version == second.version
            assert loaded[0]() is None  # freed by reference counting alone: the cycle collector is off
            assert loaded[1]() is not None
        finally:
            await service.stop()

    gc.disable()
    try:
        asyncio.run(scenario())
    finally:
        gc.enable()


@needs_glibc
def test_release_memory_hands_free_pages_below_a_live_block_back() -> None:
    before = _rss_mb()
    _fragment()
    kept = _rss_mb()
    assert kept - before > 50  # malloc kept the 80 MB: its top is pinned by a live block
    assert release_memory() is True
    assert kept - _rss_mb() > 50


@needs_glibc
def test_a_worker_releases_the_heap_a_job_freed_and_the_baseline_keeps_it(sqlite_url: str, data_dir: Path) -> None:
    upgrade(sqlite_url)
    settings = load_settings(data_dir=data_dir, database_url=sqlite_url)
    queue = JobQueue(session_factory(make_engine(sqlite_url)), max_attempts=1)

    def fragmenting(ctx: JobContext) -> dict[str, Any]:
        return {"blocks": _fragment()}

    grew: dict[bool, float] = {}
    for release in (True, False):  # the baseline second: the first arm's pages are back with the OS by then
        queue.enqueue("evaluate", {"version": "v1"})
        worker = Worker(settings, queue, {"evaluate": fragmenting}, name="w", release_memory=release)
        before = _rss_mb()
        assert worker.run(max_jobs=1) == 1
        grew[release] = _rss_mb() - before
    assert grew[False] > 50, grew  # what the job freed stays resident without the release
    assert grew[True] < 20, grew


@needs_glibc
@pytest.mark.parametrize(("environment", "heaps_at_most"), [({}, 2), ({"MALLOC_ARENA_MAX": "6"}, 6)])
def test_malloc_arenas_are_capped_unless_the_environment_says_otherwise(
    environment: dict[str, str], heaps_at_most: int
) -> None:
    """Eight threads allocating at once: each gets an arena of its own (up to 8 per core) unless capped; glibc's own
    MALLOC_ARENA_MAX wins over the cap. malloc_info lists one <heap> per arena."""
    script = """
import ctypes, sys, threading
from service.memory import limit_arenas
print(limit_arenas(), flush=True)
allocated, done = threading.Barrier(9), threading.Barrier(9)
def allocate():
    blocks = [bytes(1000) for _ in range(1000)]
    allocated.wait()
    done.wait()
threads = [threading.Thread(target=allocate) for _ in range(8)]
for t in threads:
    t.start()
allocated.wait()
libc = ctypes.CDLL(None)
libc.malloc_info(0, ctypes.c_void_p.in_dll(libc, "stdout"))
libc.fflush(None)
done.wait()
for t in threads:
    t.join()
"""
    env = {"PATH": "/usr/bin:/bin", **environment}
    repo = Path(__file__).resolve().parents[2]
    out = subprocess.run(
        [sys.executable, "-c", script], env=env, cwd=repo, capture_output=True, text=True, timeout=60, check=True
    ).stdout
    limited, info = out.split("\n", 1)
    assert limited == str(not environment)
    heaps = info.count("<heap nr=")
    assert 1 <= heaps <= heaps_at_most, info[:500]
    if environment:
        assert heaps > 2  # the threads did get arenas of their own: without the cap the test would see it
