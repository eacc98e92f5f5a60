"""The sampling service with real tiny world models: request merging, its caps, hot swap and failed loads."""

from __future__ import annotations

import asyncio
import os
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from perception.grid import UNSEEN_ROAD, Channel
from replay.db import make_engine, session_factory
from replay.schema import Base
from service.errors import DeadlineExceededError, NoModelError, OverloadedError
from service.model_loading import ServableModel, load_world_model
from service.registry import ModelRegistry, ModelVersion
from service.serving import BatchingConfig, SampleResult, SamplingService, ServingConfig
from service.wire_state import partial_state, stacked_state
from tests.api.conftest import Checkpoint, partial_road, train_tiny
from worldmodel.errors import InvalidRequestError, InvalidStateError


@pytest.fixture(scope="module")
def tiny_pair(tmp_path_factory: pytest.TempPathFactory) -> tuple[Checkpoint, Checkpoint]:
    root = tmp_path_factory.mktemp("serving-models")
    return train_tiny(root / "a", seed=0), train_tiny(root / "b", seed=1)


def _registry(url: str, *checkpoints: Checkpoint) -> ModelRegistry:
    engine = make_engine(url)
    Base.metadata.create_all(engine)
    registry = ModelRegistry(session_factory(engine))
    for checkpoint in checkpoints:
        registry.register("world-model", checkpoint.version, checkpoint.path, "tiny")
    return registry


async def _burst(service: SamplingService, count: int, n: int = 2) -> list[SampleResult]:
    state = stacked_state(partial_road())
    return list(await asyncio.gather(*(service.sample(state, n, seed=i) for i in range(count))))


def test_concurrent_requests_are_merged_into_one_pass_with_the_same_results(
    sqlite_url: str, tiny_pair: tuple[Checkpoint, Checkpoint]
) -> None:
    passes: list[tuple[int, int]] = []

    async def scenario() -> tuple[list[SampleResult], list[SampleResult]]:
        merged = SamplingService(
            _registry(sqlite_url, tiny_pair[0]),
            config=ServingConfig(batching=BatchingConfig(max_wait_s=0.5)),
            on_batch=lambda s, r, _: passes.append((s, r)),
        )
        await merged.start(watch=False)
        # The same database: serves the same model.
        alone = SamplingService(_registry(sqlite_url), config=ServingConfig(batching=BatchingConfig(merge=False)))
        await alone.start(watch=False)
        try:
            return await _burst(merged, 4), await _burst(alone, 4)
        finally:
            await merged.stop()
            await alone.stop()

    together, separate = asyncio.run(scenario())
    assert passes == [(8, 4)]
    assert all(r.batch_requests == 4 and r.batch_samples == 8 for r in together)
    assert all(r.batch_requests == 1 and r.batch_samples == 2 for r in separate)
    for a, b in zip(together, separate, strict=True):
        assert a.samples.shape == (2, 2, 64, 64) and a.seed == b.seed
        np.testing.assert_allclose(a.samples, b.samples, atol=1e-4)


def test_a_pass_never_exceeds_the_batch_cap(sqlite_url: str, tiny_pair: tuple[Checkpoint, Checkpoint]) -> None:
    passes: list[tuple[int, int]] = []

    async def scenario() -> list[SampleResult]:
        service = SamplingService(
            _registry(sqlite_url, tiny_pair[0]),
            config=ServingConfig(batching=BatchingConfig(max_batch_samples=4, max_wait_s=0.5)),
            on_batch=lambda s, r, _: passes.append((s, r)),
        )
        await service.start(watch=False)
        try:
            return await _burst(service, 4)
        finally:
            await service.stop()

    results = asyncio.run(scenario())
    assert passes == [(4, 2), (4, 2)]
    assert [r.batch_requests for r in results] == [2, 2, 2, 2]


def test_requests_are_checked_before_they_queue(sqlite_url: str, tiny_pair: tuple[Checkpoint, Checkpoint]) -> None:
    async def scenario() -> None:
        empty = SamplingService(_registry(sqlite_url))
        await empty.start(watch=False)
        with pytest.raises(NoModelError):
            await empty.sample(stacked_state(partial_road()), 1)
        await empty.stop()
        service = SamplingService(_registry(sqlite_url, tiny_pair[0]), config=ServingConfig(max_samples=64))
        await service.start(watch=False)
        try:
            with pytest.raises(InvalidRequestError, match="at most 16"):  # the tiny preset's own cap
                await service.sample(stacked_state(partial_road()), 17)
            with pytest.raises(InvalidRequestError):
                await service.sample(stacked_state(partial_road()), 0)
            with pytest.raises(InvalidStateError, match="grid"):
                await service.sample(partial_state(np.full((32, 32), UNSEEN_ROAD, np.float32)), 1)
        finally:
            await service.stop()

    asyncio.run(scenario())


def test_a_promotion_is_loaded_and_swapped_and_a_broken_one_keeps_the_old(
    sqlite_url: str, data_dir: Path, tiny_pair: tuple[Checkpoint, Checkpoint]
) -> None:
    first, second = tiny_pair
    registry = _registry(sqlite_url, first, second)
    registry.register("world-model", "broken", data_dir / "missing", "tiny")
    swaps: list[str] = []

    async def scenario() -> None:
        service = SamplingService(registry, on_swap=lambda v: swaps.append(v.version))
        await service.start(watch=False)
        try:
            assert service.model_version == first.version
            assert await service.refresh() is False  # nothing new
            registry.promote(second.version)
            assert await service.refresh() is True
            result = await service.sample(stacked_state(partial_road()), 1, seed=0)
            assert result.model_version == second.version
            registry.promote("broken")
            assert await service.refresh() is False
            status = service.status()
            assert status.version == second.version and status.last_error is not None
            assert "broken" in status.last_error and "broken" in status.failed_versions
            assert (await service.sample(stacked_state(partial_road()), 1)).model_version == second.version
            assert await service.refresh() is False  # a failed version is not retried on every poll
            registry.promote(first.version)  # rollback
            assert await service.refresh() is True and service.model_version == first.version
        finally:
            await service.stop()

    asyncio.run(scenario())
    assert swaps == [first.version, second.version, first.version]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="threads have nice values of their own on Linux")
def test_the_first_load_runs_at_the_loops_priority_and_hot_swaps_below_it(
    sqlite_url: str, tiny_pair: tuple[Checkpoint, Checkpoint]
) -> None:
    """Nothing is served before the first model, so its load (an ONNX export under pwm run) must not yield the CPU
    to the bootstrap drives being simulated beside it; a hot swap runs niced, below the requests being served."""
    first, second = tiny_pair
    registry = _registry(sqlite_url, first, second)
    nice_at_load: list[int] = []

    def recording_loader(version: ModelVersion) -> ServableModel:
        nice_at_load.append(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))
        return load_world_model(version)

    async def scenario() -> None:
        service = SamplingService(registry, recording_loader, ServingConfig(batching=BatchingConfig(niceness=10)))
        await service.start(watch=False)
        try:
            assert service.model_version == first.version
            registry.promote(second.version)
            assert await service.refresh() is True and service.model_version == second.version
        finally:
            await service.stop()

    loop_nice = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    asyncio.run(scenario())
    assert nice_at_load == [loop_nice, min(19, loop_nice + 10)]


async def _queued(service: SamplingService, requests: int) -> None:
    """Let the event loop run until ``requests`` entries wait in the queue (the tasks have started)."""
    for _ in range(1000):
        if service.counters().queued_requests == requests:
            return
        await asyncio.sleep(0.001)
    raise AssertionError(f"queue never held {requests} requests: {service.counters()}")


def test_a_full_queue_sheds_at_once_counted_in_samples(
    sqlite_url: str, tiny_pair: tuple[Checkpoint, Checkpoint]
) -> None:
    async def scenario() -> None:
        # The batcher waits up to 1 s for more work, so the first two requests sit in the queue meanwhile.
        batching = BatchingConfig(max_queued_samples=8, max_wait_s=1.0)
        service = SamplingService(_registry(sqlite_url, tiny_pair[0]), config=ServingConfig(4, batching=batching))
        await service.start(watch=False)
        state = stacked_state(partial_road())
        try:
            waiting = [asyncio.ensure_future(service.sample(state, 4, seed=i)) for i in range(2)]
            await _queued(service, 2)
            assert service.counters().queued_samples == 8
            with pytest.raises(OverloadedError, match="8 of 8 samples") as refused:
                await service.sample(state, 1)
            assert refused.value.retry_after_s >= 1
            results = await asyncio.gather(*waiting)
            assert [r.samples.shape[0] for r in results] == [4, 4]
            after = service.counters()
            assert (after.shed, after.admitted, after.computed_requests, after.queued_samples) == (1, 2, 2, 0)
            assert (await service.sample(state, 4)).samples.shape[0] == 4  # room again once the queue drained
        finally:
            await service.stop()

    asyncio.run(scenario())
    with pytest.raises(ValueError, match="at least max_samples"):
        ServingConfig(max_samples=16, batching=BatchingConfig(max_queued_samples=8))


def test_cancelled_and_expired_requests_leave_the_queue_and_never_reach_the_model(
    sqlite_url: str, tiny_pair: tuple[Checkpoint, Checkpoint]
) -> None:
    async def scenario() -> None:
        batching = BatchingConfig(max_wait_s=0.5, max_queued_samples=64)
        service = SamplingService(_registry(sqlite_url, tiny_pair[0]), config=ServingConfig(batching=batching))
        await service.start(watch=False)
        state = stacked_state(partial_road())
        try:
            gone = asyncio.ensure_future(service.sample(state, 8))
            await _queued(service, 1)
            gone.cancel()  # what the API does when the client disconnects
            with pytest.raises(asyncio.CancelledError):
                await gone
            await asyncio.sleep(0)  # the future's done callback runs
            assert (service.counters().queued_samples, service.counters().abandoned) == (0, 1)
            with pytest.raises(DeadlineExceededError, match="0.05 s deadline"):
                await service.sample(state, 8, deadline_s=0.05)  # the batcher waits 0.5 s: too late
            await asyncio.sleep(0)
            assert (service.counters().queued_samples, service.counters().expired) == (0, 1)
            await asyncio.sleep(0.6)  # past the batcher's wait: it found nothing left to run
            assert service.counters().passes == 0 and service.counters().computed_requests == 0
            served = await service.sample(state, 2, seed=3)
            assert served.batch_requests == 1 and served.batch_samples == 2
            final = service.counters()
            assert (final.admitted, final.computed_requests, final.computed_samples) == (3, 1, 2)
        finally:
            await service.stop()

    asyncio.run(scenario())


def test_wire_channels_become_a_perception_state() -> None:
    road = np.array([[np.nan, 0.5], [1.0, 0.0]], dtype=np.float32)
    state = partial_state(road, intensity=np.array([[0.9, 0.9], [0.4, 0.2]], dtype=np.float32))
    np.testing.assert_array_equal(state[Channel.OBSERVED], [[0, 0], [1, 1]])
    np.testing.assert_array_equal(state[Channel.ROAD], [[0.5, 0.5], [1.0, 0.0]])
    np.testing.assert_allclose(state[Channel.INTENSITY], np.array([[0, 0], [0.4, 0.2]], np.float32))
    explicit = partial_state(np.full((2, 2), 0.5, np.float32), observed=np.ones((2, 2), np.float32))
    assert explicit[Channel.OBSERVED].all()  # an observed 0.5 stays observed when the mask says so
    with pytest.raises(InvalidStateError, match="square"):
        partial_state(np.zeros((2, 3), np.float32))
    with pytest.raises(InvalidStateError, match="infinite"):
        partial_state(np.full((2, 2), np.inf, np.float32))
    with pytest.raises(InvalidStateError, match=r"C in 1, 2, 3 or 6"):
        stacked_state(np.zeros((4, 2, 2), np.float32))
