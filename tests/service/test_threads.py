"""Thread budgets: the OpenMP environment pwm gives itself and the processes it spawns."""

from __future__ import annotations

import os

import pytest

from service.settings import ThreadSettings
from service.threads import child_environment, openmp_env, prepare_process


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
