"""Thread budgets: the OpenMP environment pwm gives itself and the processes it spawns."""

from __future__ import annotations

import asyncio
import os
import sys
import threading

import pytest

from service.request_batching import BatchingConfig, RequestBatcher
from service.settings import ThreadSettings
from service.threads import child_environment, lower_thread_priority, openmp_env, prepare_process


def test_openmp_env_sleeps_instead_of_spinning_and_carries_the_budget() -> None:
    env = openmp_env(ThreadSettings(), num_threads=1)
    assert env == {
        "OMP_WAIT_POLICY": "PASSIVE",
        "GOMP_SPINCOUNT": "0",
        "KMP_BLOCKTIME": "0",
        "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
    }
    assert openmp_env(ThreadSettings(passive_wait=False)) == {}


def test_prepare_process_keeps_values_the_user_set(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    monkeypatch.delenv("GOMP_SPINCOUNT", raising=False)  # restored (absent) after the test
    monkeypatch.delenv("KMP_BLOCKTIME", raising=False)
    prepare_process(ThreadSettings())
    assert os.environ["OMP_WAIT_POLICY"] == "ACTIVE" and os.environ["GOMP_SPINCOUNT"] == "0"


def test_child_environment_is_set_for_the_spawn_only(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    monkeypatch.delenv("GOMP_SPINCOUNT", raising=False)
    with child_environment({"OMP_NUM_THREADS": "1", "GOMP_SPINCOUNT": "0"}):
        assert os.environ["OMP_NUM_THREADS"] == "1" and os.environ["GOMP_SPINCOUNT"] == "0"
    assert os.environ["OMP_NUM_THREADS"] == "2" and "GOMP_SPINCOUNT" not in os.environ


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="threads have nice values of their own on Linux")
def test_the_api_sampler_thread_runs_below_the_event_loop() -> None:
    """The sampler's forward passes must not take the CPU from the event loop that answers the probes: its thread
    is niced by ``threads.api_niceness`` (a 200-request burst put /healthz's p99 at 138 ms on 2 busy cores with
    both at one priority), the loop's thread is not."""

    def nice() -> int:
        return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    async def sampler_and_loop() -> tuple[int, int]:
        batcher = RequestBatcher(lambda: None, BatchingConfig(niceness=ThreadSettings().api_niceness))
        batcher.start()
        try:
            loop = asyncio.get_running_loop()
            return await loop.run_in_executor(batcher._sampler, nice), nice()
        finally:
            await batcher.stop()

    before = nice()
    in_sampler, in_loop = asyncio.run(sampler_and_loop())
    assert ThreadSettings().api_niceness == 10
    assert in_sampler == min(19, before + 10) and in_loop == before == nice()
    lower_thread_priority(0)  # no change asked: none made
    assert nice() == before
