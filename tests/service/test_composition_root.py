"""The composition root: each process (API, worker, a CLI command) builds one engine, runs the migrations once,
and leaves no database connection open after it shuts down."""

from __future__ import annotations

import gc
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from alembic import command
from fastapi.testclient import TestClient
from sqlalchemy import Engine, event

import replay.buffer
import replay.db
import service.runtime
from api.app import create_app
from cli import main
from service.assembly import build_worker
from service.embedded import queue_local_log
from service.runtime import open_runtime
from service.settings import Settings, load_settings
from tests.service.conftest import SimLogs, loop_settings

pytestmark = pytest.mark.filterwarnings("error")  # an unclosed connection's ResourceWarning fails the test


@dataclass
class Census:
    """Engines made through ``replay.db.make_engine``, the DBAPI connections they opened and closed, and the
    migration calls: the composition root's and Alembic's actual runs."""

    engines: list[Engine] = field(default_factory=list)
    connects: int = 0
    closes: int = 0
    root_migrations: int = 0
    buffer_migrations: int = 0  # the buffer's own migration check, which a runtime's buffer must not repeat
    alembic_runs: int = 0

    @property
    def open_connections(self) -> int:
        return self.connects - self.closes

    def assert_one_engine_migrated_once_and_closed(self) -> None:
        """What a whole run of an entry point must leave: it built one engine, the composition root checked the
        schema once (the buffer not again), and every connection it opened is closed."""
        assert len(self.engines) == 1
        assert self.root_migrations == 1
        assert self.buffer_migrations == 0
        assert self.open_connections == 0


@pytest.fixture
def census(monkeypatch: pytest.MonkeyPatch) -> Census:
    # Objects an earlier test left for the garbage collector (a PostgreSQL connection, say) are finalised now,
    # with warnings as usual, so that warnings-as-errors below judge only what this test opens.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gc.collect()
    counts = Census()
    real_create_engine = replay.db.create_engine

    def counting_create_engine(*args: Any, **kwargs: Any) -> Engine:
        engine = real_create_engine(*args, **kwargs)
        counts.engines.append(engine)

        def on_connect(*_: Any) -> None:
            counts.connects += 1

        def on_close(*_: Any) -> None:
            counts.closes += 1

        event.listen(engine, "connect", on_connect)
        event.listen(engine, "close", on_close)
        return engine

    def counting(fn: Callable[..., Any], attribute: str) -> Callable[..., Any]:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            setattr(counts, attribute, getattr(counts, attribute) + 1)
            return fn(*args, **kwargs)

        return wrapper

    monkeypatch.setattr(replay.db, "create_engine", counting_create_engine)
    monkeypatch.setattr(service.runtime, "upgrade", counting(service.runtime.upgrade, "root_migrations"))
    monkeypatch.setattr(command, "upgrade", counting(command.upgrade, "alembic_runs"))
    monkeypatch.setattr(replay.buffer, "upgrade", counting(replay.buffer.upgrade, "buffer_migrations"))
    return counts


def _settings(data_dir: Path) -> Settings:
    return load_settings(data_dir=data_dir, api={"model_poll_s": 0.2})


def test_the_api_builds_one_engine_migrates_once_and_closes_everything(data_dir: Path, census: Census) -> None:
    app = create_app(_settings(data_dir))
    with TestClient(app) as client:
        assert client.get("/readyz").status_code == 503  # no model yet; the database answered through the runtime
        assert client.get("/v1/replay/stats").json()["samples"] == 0
        assert len(census.engines) == 1
        assert census.open_connections >= 1  # the pool holds the connection the requests used
    assert app.state.services is None
    census.assert_one_engine_migrated_once_and_closed()
    assert census.alembic_runs == 1
    assert census.connects >= 1


def test_the_worker_builds_one_engine_migrates_once_and_closes_everything(data_dir: Path, census: Census) -> None:
    worker, runtime = build_worker(_settings(data_dir), name="census", policy=False)
    try:
        assert worker.run(until_idle=True) == 0
        assert runtime.buffer.engine is runtime.engine  # the buffer, queue and registry share the one engine
    finally:
        runtime.close()
    census.assert_one_engine_migrated_once_and_closed()
    assert census.alembic_runs == 1


def test_a_runtime_over_a_migrated_database_does_not_migrate_again(data_dir: Path, census: Census) -> None:
    settings = _settings(data_dir)
    with open_runtime(settings):
        pass
    with open_runtime(settings) as again:
        assert again.buffer.stats().samples == 0
    assert len(census.engines) == 2  # one per start
    assert census.root_migrations == 2  # one check per start...
    assert census.alembic_runs == 1  # ...and the schema built once
    assert census.open_connections == 0


@pytest.mark.parametrize("argv", [["db", "upgrade"], ["replay", "stats"], ["replay", "check"]])
def test_a_cli_command_builds_one_engine_and_closes_it(
    data_dir: Path, census: Census, argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["--data-dir", str(data_dir), *argv]) == 0
    assert capsys.readouterr().out
    assert len(census.engines) == 1
    assert census.alembic_runs == 1
    assert census.open_connections == 0


def test_a_broken_buffer_leaves_the_api_serving_on_its_one_engine(data_dir: Path, census: Census) -> None:
    settings = _settings(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    settings.blob_dir.write_text("a file where the blob folder belongs")
    app = create_app(settings)
    with TestClient(app) as client:
        response = client.get("/v1/replay/stats")
        assert response.status_code == 503
        assert "replay buffer could not be opened" in response.json()["detail"]
    assert len(census.engines) == 1
    assert census.open_connections == 0


def test_a_whole_training_round_runs_on_the_workers_one_engine(
    sim_logs: SimLogs, data_dir: Path, sqlite_url: str, census: Census
) -> None:
    # Stage-1 training, x_star regeneration, fine-tuning and the gate each look models up in the registry; all of
    # them must use the worker's runtime rather than open engines of their own; so must the where-next map that the
    # promotion queues.
    worker, runtime = build_worker(loop_settings(data_dir, sqlite_url), name="census-round")
    try:
        queue_local_log(runtime, sim_logs.train[0])
        queue_local_log(runtime, sim_logs.val[0])
        worker.run(until_idle=True)
        kinds = [(j.kind, j.status) for j in runtime.queue.recent(newest_first=False)]
        assert [k for k, _ in kinds] == ["ingest", "ingest", "pseudo-gt", "fine-tune", "evaluate", "where-next"]
        assert {s for _, s in kinds} == {"done"}
        assert runtime.registry.current("pseudo-gt") is not None
    finally:
        runtime.close()
    census.assert_one_engine_migrated_once_and_closed()
