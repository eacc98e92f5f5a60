"""A worker whose PostgreSQL goes away mid-job and comes back (a restart, as ``pg_ctl restart -m fast`` does it):
the worker process must ride it out and resume the job, not exit. The fault benchmark found both workers gone
after one PostgreSQL restart: the job's failure could not be recorded while the database was down, and that error
left the worker's loop. Here the connection runs through a TCP relay to the real test database that the job cuts
(every connection closed, new ones refused) and that comes back 1.5 s later."""

from __future__ import annotations

import socket
import threading
from typing import Any
from urllib.parse import urlsplit

from replay.db import make_engine, session_factory
from replay.migrate import upgrade
from service.jobs import JobQueue
from service.settings import load_settings
from service.worker import JobContext, Worker
from tests.api.conftest import free_port


class Relay:
    """127.0.0.1:``port`` relayed to ``target``; ``cut`` drops every connection and stops listening, ``open``
    listens again on the same port."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target, self.port = target, free_port()
        self._sockets: list[socket.socket] = []
        self._listener: socket.socket | None = None
        self.open()

    def open(self) -> None:
        listener = socket.socket()
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", self.port))
        listener.listen()
        self._listener = listener
        threading.Thread(target=self._accept, args=(listener,), daemon=True).start()

    def _accept(self, listener: socket.socket) -> None:
        while True:
            try:
                client, _ = listener.accept()
            except OSError:
                return
            upstream = socket.create_connection(self.target)
            self._sockets += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                s.close()

    def cut(self) -> None:
        assert self._listener is not None
        self._listener.shutdown(socket.SHUT_RDWR)  # wakes the accept
        self._listener.close()
        for s in self._sockets:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        self._sockets.clear()


def test_a_worker_rides_out_a_database_restart_and_resumes_its_job(pg_url: str, tmp_path: Any) -> None:
    upgrade(pg_url)
    parts = urlsplit(pg_url)
    relay = Relay((parts.hostname or "127.0.0.1", parts.port or 5432))
    via_relay = pg_url.replace(f"{parts.hostname}:{parts.port}", f"127.0.0.1:{relay.port}")
    settings = load_settings(
        data_dir=tmp_path, database_url=via_relay, scheduler={"lease_s": 1.0, "heartbeat_s": 0.2, "poll_s": 0.1}
    )
    queue = JobQueue(session_factory(make_engine(via_relay)), max_attempts=3)
    job = queue.enqueue("evaluate", {"version": "v1"})
    attempts: list[int] = []

    def work(ctx: JobContext) -> dict[str, Any]:
        attempts.append(ctx.job.attempts)
        if len(attempts) == 1:
            relay.cut()
            threading.Timer(1.5, relay.open).start()
            ctx.queue.get(ctx.job.id)  # the database is gone: this raises, and so does recording the failure
        return {"attempt": ctx.job.attempts}

    ran = Worker(settings, queue, {"evaluate": work}, name="w").run(until_idle=True)
    done = queue.get(job.id)
    assert ran == 1 and attempts == [1, 2]
    assert done.status == "done" and done.result == {"attempt": 2} and done.worker == "w"
