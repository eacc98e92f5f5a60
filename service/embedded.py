"""``pwm run``: the whole service in one process tree on the embedded defaults.

The parent process serves the API under uvicorn; one child process runs the worker (ingestion, pseudo ground
truth, fine-tuning, evaluation and the continual-learning policy), so training never competes with request
handling for the GIL. On an empty buffer the parent first simulates a few drive logs and queues them exactly as
uploads are queued; the worker ingests them, the policy starts the first round, and the first trained model is
promoted and picked up by the server's registry poll. From then on uploaded logs feed the same loop.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import shutil
import signal
import threading
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path
from typing import Any

from starlette.types import ASGIApp

from service.assembly import build_worker
from service.jobs import JobKind
from service.runtime import Runtime, open_runtime
from service.settings import Settings
from service.threads import child_environment, openmp_env, prepare_process

log = logging.getLogger(__name__)

BOOTSTRAP_STYLES = ("suburban", "grid", "rural")


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM, so long loops stop between jobs instead of dying mid-write."""
    stop = threading.Event()

    def _handler(signum: int, _frame: Any) -> None:
        log.info("signal %d: stopping; a running job goes back to the queue at its next step", signum)
        stop.set()

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)
    return stop


def queue_local_log(
    runtime: Runtime,
    path: Path,
    original_name: str | None = None,
    split: str | None = None,
    sha256: str | None = None,
) -> tuple[int, int, str]:
    """Store a log from this machine like an upload (``uploads/<sha256>.mcap``), register it (``split`` overrides
    the hash-based split), queue its ingestion. Returns (log id, job id, split). Idempotent: the same bytes give
    the same log and job. ``sha256``: the file's digest when the caller already has it."""
    from service.ingestion import file_sha256

    settings = runtime.settings
    sha = sha256 or file_sha256(path)
    settings.upload_dir.mkdir(parents=True, exist_ok=True)
    stored = settings.upload_dir / f"{sha}.mcap"
    if not stored.exists():
        partial = stored.with_suffix(".incoming")
        try:
            os.link(path, partial)  # same filesystem: no second copy of a log that may be gigabytes
        except OSError:
            shutil.copyfile(path, partial)
        partial.replace(stored)
    record = runtime.buffer.register_log(
        sha, original_name or path.name, stored.stat().st_size, path=str(stored), split=split
    )
    job = runtime.queue.enqueue(
        JobKind.INGEST, {"log_id": int(record.id), "path": str(stored), "sha256": sha}, unique_on="log_id"
    )
    return int(record.id), job.id, str(record.split)


def _simulate(path: str, seed: int, style: str, duration_s: float, world_m: float | None = None) -> str:
    """One bootstrap drive (runs in a pool process, so the drives simulate in parallel); ``world_m``: the side of
    its world, None for the simulator's default."""
    from sim.log import SimConfig, simulate_log

    size = {} if world_m is None else {"size_m": world_m}
    summary = simulate_log(path, SimConfig(seed=seed, world=style, duration_s=duration_s, **size))
    return f"{summary.frames} frames, {summary.path_length_m:.0f} m in {summary.seconds:.0f} s"


def bootstrap_logs(runtime: Runtime, parallel: int = 2) -> list[int]:
    """On a buffer without logs, simulate ``bootstrap_logs`` drives and queue them for ingestion. Returns the new
    log ids (empty when the buffer already had logs).

    Splits follow the content hash as for any log, except that when none of the drives would land in the
    validation split the last one is designated a validation drive: the promotion gate needs one to compare
    models on. All drives are queued together once simulated, so the continual-learning policy (which waits while
    ingestion jobs are pending) starts the first round on all of them rather than on the first alone."""
    from replay.buffer import assign_split
    from service.ingestion import file_sha256

    settings, sched = runtime.settings, runtime.settings.scheduler
    if sched.bootstrap_logs == 0 or runtime.buffer.stats().logs > 0:
        return []
    sim_dir = settings.data_dir / "sim"
    sim_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    with ProcessPoolExecutor(max_workers=parallel, mp_context=mp.get_context("spawn")) as pool:
        pending: list[tuple[Path, Future[str]]] = []
        for seed in range(sched.bootstrap_logs):
            style = BOOTSTRAP_STYLES[seed % len(BOOTSTRAP_STYLES)]
            path = sim_dir / f"bootstrap-{style}-{seed}.mcap"
            paths.append(path)
            if path.exists():  # simulated by an earlier, interrupted start (written atomically, so whole)
                continue
            log.info("bootstrap: simulating a %.0f s %s drive (seed %d)", sched.bootstrap_duration_s, style, seed)
            drive = (str(path), seed, style, sched.bootstrap_duration_s, sched.bootstrap_world_m)
            pending.append((path, pool.submit(_simulate, *drive)))
        for path, future in pending:
            log.info("bootstrap: %s: %s", path.name, future.result())
    r = settings.replay
    digests = [file_sha256(p) for p in paths]
    splits = [assign_split(d, r.val_fraction, r.seed) for d in digests]
    if "val" not in splits and len(paths) > 1 and r.val_fraction > 0:
        splits[-1] = "val"
    ids: list[int] = []
    for path, split, digest in zip(paths, splits, digests, strict=True):
        log_id, job_id, got = queue_local_log(runtime, path, split=split, sha256=digest)
        log.info("bootstrap: log %d (%s split) queued as ingest job %d", log_id, got, job_id)
        ids.append(log_id)
    return ids


def _worker_process(settings_data: dict[str, Any], parent_pid: int) -> None:
    """Entry point of the worker child (spawned: a fresh interpreter, no inherited locks or threads)."""
    from service.logging_setup import configure_logging
    from service.threads import lower_process_priority

    settings = Settings(**settings_data)
    configure_logging(settings.log_level)
    lower_process_priority(settings.threads.worker_niceness)  # before any thread starts: they inherit it
    worker, runtime = build_worker(settings, name="embedded-worker")
    stop = stop_on_signals()
    _stop_when_orphaned(stop, parent_pid)
    try:
        worker.run(stop=stop)
    finally:
        runtime.close()


def _stop_when_orphaned(stop: threading.Event, parent: int, poll_s: float = 1.0) -> threading.Thread:
    """Set ``stop`` once the parent process ``parent`` is gone (this process re-parented), however it died: a
    SIGKILLed ``pwm run`` must not leave a worker training on its own. ``parent`` comes from the parent itself:
    read here, it would already be the new parent if the old one died while this child was still starting."""

    def watch() -> None:
        while True:
            if os.getppid() != parent:
                log.warning("parent process %d is gone: stopping after the current step", parent)
                stop.set()
                return
            if stop.wait(poll_s):
                return

    thread = threading.Thread(target=watch, name="parent-watch", daemon=True)
    thread.start()
    return thread


def _exit_on_signal(signum: int, _frame: Any) -> None:
    raise SystemExit(128 + signum)


def _bootstrap_in_background(settings: Settings) -> threading.Thread:
    def work() -> None:
        runtime = open_runtime(settings)
        try:
            new = bootstrap_logs(runtime)
            if new:
                log.info("bootstrap: %d simulated logs queued; the first model trains once they are ingested", len(new))
        except Exception:  # the server keeps running; the log says why there is no demo data
            log.exception("bootstrap failed")
        finally:
            runtime.close()

    thread = threading.Thread(target=work, name="bootstrap", daemon=True)
    thread.start()
    return thread


# Builds the ASGI app to serve (``api.app.create_app``): passed down by the CLI, so this layer never imports ``api``.
AppFactory = Callable[[Settings], ASGIApp]


def run_embedded(settings: Settings, create_app: AppFactory, host: str | None = None, port: int | None = None) -> int:
    """Serve the app ``create_app`` builds, run the worker child, and (on an empty buffer) simulate bootstrap drives
    meanwhile."""
    import uvicorn

    from service.base_models import register_base_models
    from service.http_server import check_bind, server_config

    check_bind(settings, host)  # before the database, the worker or the bootstrap: a refused start changes nothing
    settings = settings.model_copy(update={"data_dir": settings.data_dir.resolve()})
    prepare_process(settings.threads)  # before torch loads here; the worker child inherits it
    with open_runtime(settings) as runtime:  # migrates the database before any child touches it
        # Before the server starts: on an empty registry it then answers with the shipped base model at once.
        register_base_models(settings, runtime.registry)

    ctx = mp.get_context("spawn")
    child = ctx.Process(target=_worker_process, args=(settings.model_dump(mode="json"), os.getpid()), name="pwm-worker")
    # A spawned child is a fresh interpreter: its libgomp reads the wait policy and thread count from the
    # environment it starts with, so they are set for the spawn (GOMP_SPINCOUNT cannot be changed later).
    with child_environment(openmp_env(settings.threads, settings.threads.worker)):
        child.start()
    log.info("worker process %d started", child.pid)
    _bootstrap_in_background(settings)
    host = host or settings.api.host
    port = port if port is not None else settings.api.port
    server = uvicorn.Server(server_config(create_app(settings), settings, host=host, port=port, access_log=True))
    log.info("serving on http://%s:%d (docs at /docs); Ctrl-C stops", host, port)
    # Uvicorn shuts down gracefully on SIGTERM/SIGINT, then restores the handlers it found and re-raises the
    # signal. With the default SIGTERM handler that killed this process on the spot, skipping the ``finally``
    # below, and the worker child lived on (seen after `kill <pwm run>`). These handlers turn the re-raised
    # signal into SystemExit, so the child is always stopped.
    signal.signal(signal.SIGTERM, _exit_on_signal)
    try:
        server.run()
    finally:
        if child.is_alive():
            child.terminate()  # SIGTERM: the worker stops between steps; an interrupted job resumes next start
            child.join(timeout=30)
            if child.is_alive():
                child.kill()
                child.join()
    return 0
