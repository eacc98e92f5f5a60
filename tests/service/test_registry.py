"""The model registry on SQLite and PostgreSQL: first version promoted, promotion retires, rollback, races."""

from __future__ import annotations

import multiprocessing as mp
from multiprocessing.synchronize import Barrier

import pytest

from replay.db import make_engine, session_factory
from replay.schema import Base
from service.errors import ConflictError, NotFoundError
from service.registry import ModelRegistry


def _registry(url: str) -> ModelRegistry:
    engine = make_engine(url)
    Base.metadata.create_all(engine)
    return ModelRegistry(session_factory(engine))


def test_the_first_registered_version_is_promoted_and_later_ones_are_candidates(db_url: str) -> None:
    registry = _registry(db_url)
    assert registry.current() is None
    first = registry.register("world-model", "wm-1", "/ckpt/wm-1", "tiny", {"iou": 0.8})
    assert first.status == "promoted" and first.promoted_at is not None
    second = registry.register("world-model", "wm-2", "/ckpt/wm-2", "tiny", {"iou": 0.9}, parent="wm-1")
    assert second.status == "candidate" and second.promoted_at is None and second.parent == "wm-1"
    current = registry.current()
    assert current is not None and current.version == "wm-1" and current.metrics == {"iou": 0.8}
    # Kinds are independent: the first pseudo-GT model is promoted too.
    assert registry.register("pseudo-gt", "pg-1", "/ckpt/pg-1", "tiny").status == "promoted"
    assert [m.version for m in registry.list("world-model")] == ["wm-2", "wm-1"]
    assert len(registry.list()) == 3


def test_promotion_retires_the_previous_version_and_rollback_promotes_an_older_one(db_url: str) -> None:
    registry = _registry(db_url)
    registry.register("world-model", "wm-1", "/a", "tiny")
    registry.register("world-model", "wm-2", "/b", "tiny")
    promoted = registry.promote("wm-2")
    assert promoted.status == "promoted" and promoted.promoted_at is not None
    assert registry.get("wm-1").status == "retired"
    assert registry.get("wm-1").promoted_at is not None  # history kept
    rolled_back = registry.promote("wm-1")
    assert rolled_back.status == "promoted"
    assert rolled_back.promoted_at is not None and rolled_back.promoted_at >= promoted.promoted_at
    assert registry.get("wm-2").status == "retired"
    statuses = sorted(m.status for m in registry.list("world-model"))
    assert statuses == ["promoted", "retired"]
    # Promoting the promoted one is a no-op.
    assert registry.promote("wm-1").promoted_at == rolled_back.promoted_at


def test_rejected_unknown_and_duplicate_versions_are_refused(db_url: str) -> None:
    registry = _registry(db_url)
    registry.register("world-model", "wm-1", "/a", "tiny")
    registry.register("world-model", "wm-2", "/b", "tiny")
    rejected = registry.reject("wm-2", reason="IoU dropped by 0.05")
    assert rejected.status == "rejected" and rejected.metrics["rejected_reason"] == "IoU dropped by 0.05"
    with pytest.raises(ConflictError, match="rejected"):
        registry.promote("wm-2")
    with pytest.raises(ConflictError, match="is promoted"):
        registry.reject("wm-1")
    with pytest.raises(NotFoundError):
        registry.promote("wm-404")
    with pytest.raises(ConflictError, match="already registered"):
        registry.register("world-model", "wm-1", "/c", "tiny")
    with pytest.raises(ValueError, match="unknown model kind"):
        registry.register("diffusion", "d-1", "/d", "tiny")
    assert registry.update_metrics("wm-1", {"iou_all": 0.91}).metrics == {"iou_all": 0.91}


def _register_many(url: str, prefix: str, barrier: Barrier) -> None:
    registry = ModelRegistry(session_factory(make_engine(url)))
    barrier.wait()
    for i in range(10):
        registry.register("world-model", f"{prefix}-{i}", f"/{prefix}/{i}", "tiny")
        registry.promote(f"{prefix}-{i}")


def test_concurrent_registrations_and_promotions_leave_exactly_one_promoted(db_url: str) -> None:
    registry = _registry(db_url)
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(2)
    procs = [ctx.Process(target=_register_many, args=(db_url, name, barrier)) for name in ("a", "b")]
    for proc in procs:
        proc.start()
    for proc in procs:
        proc.join(timeout=120)
        assert proc.exitcode == 0
    versions = registry.list("world-model")
    assert len(versions) == 20
    assert sum(m.status == "promoted" for m in versions) == 1
    assert sum(m.status == "retired" for m in versions) == 19
