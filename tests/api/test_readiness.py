"""``/readyz`` answers from the API's database monitor (api/readiness.py): no I/O per probe, yet a database that
stops answering turns it 503 within a few seconds, and one that answers again turns it back."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from sqlalchemy import create_engine, text

from api.readiness import DatabaseMonitor
from tests.api.conftest import Checkpoint, LiveServer, make_settings, register_model
from tests.conftest import PG_ADMIN_URL
from tests.service.conftest import wait_for


class _Switch:
    """A ping that fails while ``down`` is set, as a driver's connect does when the server is gone."""

    def __init__(self) -> None:
        self.down = threading.Event()
        self.calls = 0

    def __call__(self) -> None:
        self.calls += 1
        if self.down.is_set():
            raise ConnectionRefusedError("connection refused\nsecond line")


def test_a_failing_ping_is_reported_with_its_first_line_and_recovers() -> None:
    ping = _Switch()
    monitor = DatabaseMonitor(ping, interval_s=0.05)
    monitor.start()
    try:
        assert monitor.unready_reason() is None
        ping.down.set()
        reason = wait_for(lambda: monitor.unready_reason(), 5, "the monitor to see the failure")
        assert reason == "database unreachable: connection refused"
        ping.down.clear()
        wait_for(lambda: monitor.unready_reason() is None, 5, "the monitor to see the database again")
    finally:
        monitor.stop()


def test_an_answer_older_than_the_bound_is_not_ready() -> None:
    """A ping that hangs (a database that accepts connections and never answers) leaves the last answer to age."""
    monitor = DatabaseMonitor(lambda: None, interval_s=0.05)
    monitor.check_now()
    monitor.stale_after_s = 0.2
    assert monitor.unready_reason() is None
    time.sleep(0.3)
    reason = monitor.unready_reason()
    assert reason is not None and reason.startswith("database unreachable: no answer for")


def test_the_monitor_refuses_a_nonpositive_interval() -> None:
    with pytest.raises(ValueError, match="interval_s must be positive"):
        DatabaseMonitor(lambda: None, interval_s=0)


def test_readyz_turns_503_while_postgresql_lacks_the_database_and_ready_again_after(
    live_server: Callable[..., LiveServer], data_dir: Path, pg_url: str, tiny_models: tuple[Checkpoint, Checkpoint]
) -> None:
    """Over real HTTP (uvicorn): ready with a model; the database dropped under the running API makes /readyz 503
    naming it within seconds, while /healthz stays 200; created again, /readyz is 200 again without a restart."""
    settings = make_settings(data_dir, pg_url, readiness_interval_s=0.2)
    register_model(settings, tiny_models[0])
    server = live_server(settings)
    name = pg_url.rsplit("/", 1)[1]
    admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    try:
        with server.client() as client:
            wait_for(lambda: client.get("/readyz").status_code == 200, 30, "the model to load")
            with admin.connect() as conn:
                conn.execute(text(f'DROP DATABASE "{name}" WITH (FORCE)'))
            answer = wait_for(lambda: (r := client.get("/readyz")).status_code == 503 and r, 10, "readyz 503")
            assert "database unreachable" in answer.json()["detail"]
            assert "no world model" not in answer.json()["detail"]  # the model stays loaded
            assert client.get("/healthz").status_code == 200
            with admin.connect() as conn:
                conn.execute(text(f'CREATE DATABASE "{name}"'))
            wait_for(lambda: client.get("/readyz").status_code == 200, 10, "readyz 200 again")
    finally:
        admin.dispose()
