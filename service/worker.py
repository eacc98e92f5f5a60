"""The background worker: claims jobs from the shared queue and runs them under a renewed lease.

Several workers may share one database (PostgreSQL claims with ``FOR UPDATE SKIP LOCKED``; SQLite with a
conditional update, see :mod:`service.jobs`). While a job runs, a heartbeat thread renews its lease and publishes
the handler's latest progress; when the heartbeat learns that the lease was lost (the worker stalled past it and
another worker took the job over) the handler is told to stop at its next progress report, so two workers never
keep writing results for the same job. A worker killed outright simply stops heartbeating: its lease expires and
the next claim resumes the job from what it committed (ingestion skips stored frames, training resumes from its
last checkpoint). A job that meets a full disk goes back to the queue the same way, its attempt uncounted, and the
worker waits before its next claim (longer while the disk stays full), so the job resumes once space is freed.

Between jobs the worker runs the continual-learning policy (:mod:`service.scheduler`), which enqueues the next
training round when enough new data arrived. After each job it hands the heap the job freed back to the operating
system (:mod:`service.memory`): a round frees hundreds of MB that malloc would otherwise keep, and fragment.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy.exc import InterfaceError, OperationalError

from durable import is_disk_full
from perception.errors import PerceptionError
from replay.errors import ReplayError
from service import memory
from service.errors import ConflictError, JobInterruptedError, ServiceError, first_line
from service.heartbeat import clear_heartbeat, write_heartbeat
from service.jobs import JOB_KINDS, Job, JobKind, JobQueue
from service.settings import Settings
from worldmodel.errors import WorldModelError

log = logging.getLogger(__name__)

# What a lost or restarting database raises through SQLAlchemy (psycopg's connection errors among them).
DATABASE_DOWN = (OperationalError, InterfaceError)


# Job kinds a worker claims before any other, and that make a running job of another kind yield: an uploaded log
# should start ingesting within seconds even while a training round runs (issue 27).
URGENT_KINDS: tuple[str, ...] = (JobKind.INGEST,)
# How often a running job's should_yield() asks the database; a training step calls it once per step.
YIELD_CHECK_S = 1.0

# Errors that say "this input is bad", not "this attempt was unlucky": retrying cannot help.
PERMANENT_ERRORS: tuple[type[BaseException], ...] = (PerceptionError, WorldModelError, ReplayError, ServiceError)


class LeaseLostError(ServiceError):
    """The worker no longer holds the job's lease: another worker took it over, so this one must stop."""


# Progress key: how many times a job gave way to an upload (``Job.progress``; kept across its attempts).
YIELDS = "yields"


def yields_of(job: Job) -> int:
    """How many times ``job`` gave way to queued ingestion before this attempt."""
    value = job.progress.get(YIELDS, 0)
    return value if isinstance(value, int) else 0


# Progress keys of a job given back because the disk was full: how many times, and the error's first line.
POSTPONED = "postponed"
POSTPONED_BECAUSE = "postponed_because"
# A full disk is freed by someone else (an operator, a sweep): the worker tries again after a wait that doubles, from
# a poll, while its disk stays full, up to this bound.
DISK_FULL_MAX_WAIT_S = 60.0


class JobYieldedError(JobInterruptedError):
    """A handler gave its job back because more urgent work is queued (an upload waiting while a round trains):
    the worker puts the job back in the queue, uncounted, as for a stop, and it resumes from the checkpoint the
    handler wrote before raising this."""


class WorkerStoppingError(JobInterruptedError):
    """The worker was asked to stop (SIGINT / SIGTERM): the running job goes back to the queue at its next progress
    report, so a stop takes a step, not the whole job, and the job resumes from what it committed."""


def default_worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


@dataclass
class JobContext:
    """What a handler gets: the job, the settings, and a way to report progress (which also checks the lease)."""

    job: Job
    settings: Settings
    queue: JobQueue
    worker: str
    _progress: dict[str, Any] = field(default_factory=dict)
    _lost: threading.Event = field(default_factory=threading.Event)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _stopping: threading.Event = field(default_factory=threading.Event)  # the worker's stop event
    # Whether more urgent work waits for this worker (see Worker._urgent_waiting); never, unless the worker says.
    _urgent: Callable[[], bool] = field(default=lambda: False)

    def report(self, **progress: Any) -> None:
        """Record progress (published by the next heartbeat); raises :class:`LeaseLostError` once the lease is gone
        and :class:`WorkerStoppingError` once the worker is asked to stop."""
        with self._lock:
            self._progress.update(progress)
        self.check()

    def check(self) -> None:
        if self._lost.is_set():
            raise LeaseLostError(f"job {self.job.id} was taken over by another worker")
        if self._stopping.is_set():
            raise WorkerStoppingError(f"job {self.job.id}: the worker is stopping")

    def should_yield(self) -> bool:
        """True when this job should give way: an ingestion job is queued for a worker that could run it. Long
        handlers (training, evaluation) ask between steps, write what lets them resume, and raise
        :class:`JobYieldedError`; ingestion itself never yields."""
        return self.job.kind not in URGENT_KINDS and self._urgent()

    def should_yield_once(self) -> bool:
        """:meth:`should_yield` for a job that cannot resume where it stopped (it starts over, or rescores): true
        only while it has never given way, so that uploads arriving again and again cannot starve it."""
        return yields_of(self.job) == 0 and self.should_yield()

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            return dict(self._progress)

    @property
    def lost(self) -> bool:
        return self._lost.is_set()


Handler = Callable[[JobContext], dict[str, Any]]


def _short(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_short(v)}" for k, v in value.items()) + "}"
    return str(value)


class _Heartbeat(threading.Thread):
    """Renews the lease every ``interval`` seconds and publishes progress until stopped."""

    def __init__(
        self, ctx: JobContext, interval_s: float, lease_s: float, alive: Callable[[], None] = lambda: None
    ) -> None:
        super().__init__(name=f"heartbeat-{ctx.job.id}", daemon=True)
        self._ctx = ctx
        self._alive = alive
        self._interval = interval_s
        self._lease = lease_s
        self._stop_event = threading.Event()

    def run(self) -> None:
        while not self._stop_event.wait(self._interval):
            self.beat()

    def beat(self) -> None:
        self._alive()
        progress = self._ctx.snapshot()
        if progress:  # the CLI's view of long jobs: one line per heartbeat
            shown = ", ".join(f"{k}={_short(v)}" for k, v in progress.items() if v is not None)
            log.info("%s job %d: %s", self._ctx.job.kind, self._ctx.job.id, shown)
        try:
            self._ctx.queue.heartbeat(self._ctx.job.id, self._ctx.worker, progress, lease_s=self._lease)
        except ConflictError:
            log.warning("lost the lease on job %d; stopping it", self._ctx.job.id)
            self._ctx._lost.set()
            self._stop_event.set()
        except Exception:  # a database hiccup: keep trying, the lease has slack for a missed beat
            log.exception("heartbeat for job %d failed", self._ctx.job.id)

    def stop(self) -> None:
        self._stop_event.set()


class Worker:
    """Claims and runs jobs of the given kinds; between jobs runs the continual-learning policy."""

    def __init__(
        self,
        settings: Settings,
        queue: JobQueue,
        handlers: Mapping[str, Handler],
        name: str | None = None,
        kinds: Sequence[str] | None = None,
        policy: Callable[[], object] | None = None,
        release_memory: bool = True,
    ) -> None:
        self.settings = settings
        # Limit malloc's arenas when the loop starts and release the heap after each job (off only for the memory
        # benchmark's baseline).
        self.release_memory = release_memory
        self._releasing: threading.Thread | None = None  # the heap release after the last job (_release_heap)
        self.queue = queue
        self.name = name or default_worker_name()
        self.kinds = [k for k in (kinds or JOB_KINDS) if k in handlers]
        self._handlers = dict(handlers)
        self._policy = policy
        self._urgent_kinds = [k for k in self.kinds if k in URGENT_KINDS]
        # Urgent kinds first, so a job that yielded to an upload (older, so first by id) waits for it.
        self._claim_order = [
            group for group in (self._urgent_kinds, [k for k in self.kinds if k not in URGENT_KINDS]) if group
        ]
        self._urgent_checked = float("-inf")
        self._urgent_seen = False
        self._yielded_last = False  # whether run_once's job gave way to an upload (it is queued again, not done)
        self._postponed_last = False  # whether run_once's job met a full disk (it is queued again, not done)
        self._disk_full_wait_s = 0.0  # the wait before the next claim while jobs meet a full disk
        self.heartbeat_file = settings.worker_heartbeat_file

    def touch_heartbeat(self) -> None:
        """Mark this worker alive for ``pwm worker --check`` (the container health check): the idle loop touches
        the file every poll, a running job's heartbeat thread every beat."""
        try:
            write_heartbeat(self.heartbeat_file)
        except OSError:  # a full or read-only disk must not stop the work; the health check then says so
            log.warning("cannot write the worker heartbeat %s", self.heartbeat_file, exc_info=True)

    def _urgent_waiting(self) -> bool:
        """Is an urgent job (an ingestion) waiting that this worker could take: queued, or orphaned past its lease by
        a frozen or dead worker? Asked at most every YIELD_CHECK_S;
        False for a worker that does not take ingestion jobs, since giving way would not start them sooner."""
        if not self._urgent_kinds:
            return False
        now = time.monotonic()
        if now - self._urgent_checked >= YIELD_CHECK_S:
            self._urgent_checked = now
            try:
                self._urgent_seen = self.queue.claimable_count(self._urgent_kinds) > 0
            except Exception:  # a database hiccup: keep training, ask again next time
                log.warning("could not look for queued ingestion jobs", exc_info=True)
                self._urgent_seen = False
        return self._urgent_seen

    def _claim(self) -> Job | None:
        lease_s = self.settings.scheduler.lease_s
        for kinds in self._claim_order:
            job = self.queue.claim(self.name, kinds, lease_s=lease_s)
            if job is not None:
                return job
        return None

    def run_once(self, stop: threading.Event | None = None) -> Job | None:
        """Claim one job and run it to the end (or, once ``stop`` is set, to its next progress report: then it goes
        back to the queue). Returns the finished, failed or released job, or None when idle."""
        sched = self.settings.scheduler
        self._yielded_last = self._postponed_last = False
        job = self._claim()
        if job is None:
            return None
        log.info("worker %s took %s job %d (attempt %d)", self.name, job.kind, job.id, job.attempts)
        ctx = JobContext(
            job=job,
            settings=self.settings,
            queue=self.queue,
            worker=self.name,
            _stopping=stop or threading.Event(),
            _urgent=self._urgent_waiting,
        )
        self._urgent_checked = float("-inf")  # a fresh job asks afresh
        beat = _Heartbeat(ctx, interval_s=sched.heartbeat_s, lease_s=sched.lease_s, alive=self.touch_heartbeat)
        beat.start()
        try:
            result = self._handlers[job.kind](ctx)
        except LeaseLostError:
            log.warning("job %d abandoned: its lease passed to another worker", job.id)
            return self.queue.get(job.id)
        except JobInterruptedError as exc:  # stopping, or giving way to an upload: back to the queue
            beat.stop()
            progress = None
            if isinstance(exc, JobYieldedError):
                log.info("job %d yields to queued ingestion: %s", job.id, exc)
                self._yielded_last = True
                # Counted with the job, so a handler that restarts from scratch can refuse to give way twice.
                progress = {**ctx.snapshot(), YIELDS: yields_of(job) + 1}
            try:
                return self.queue.release(job.id, self.name, progress=progress)
            except ConflictError:
                return self.queue.get(job.id)
        except Exception as exc:
            beat.stop()
            if is_disk_full(exc):  # whatever layer wrapped it: no fault of the job, nor one more attempt of it
                return self._postpone(ctx, exc)
            if isinstance(exc, PERMANENT_ERRORS):
                return self._settle(ctx, error=f"{type(exc).__name__}: {exc}", retry=False)
            log.exception("job %d crashed", job.id)
            return self._settle(ctx, error=f"{type(exc).__name__}: {exc}", retry=True)
        finally:
            beat.stop()
        try:
            return self.queue.finish(job.id, self.name, result)
        except ConflictError:
            log.warning("job %d finished after its lease was lost; the other worker's result stands", job.id)
            return self.queue.get(job.id)

    def _pending(self) -> bool:
        """Jobs of this worker's kinds still queued or running (perhaps under the lease of a dead worker, which
        this worker takes over once it expires): "idle" means none are left."""
        counts = self.queue.counts()
        return any(counts.get(kind, {}).get(status, 0) for kind in self.kinds for status in ("queued", "running"))

    def _postpone(self, ctx: JobContext, exc: Exception) -> Job:
        """Give a job that met a full disk back to the queue, its attempt uncounted (as for a stop), with why in its
        progress; this worker then waits before its next claim, so another host with room may take it meanwhile.
        What the job wrote is whole or gone (every write is atomic), so the next attempt resumes from it."""
        self._postponed_last = True
        self._disk_full_wait_s = min(
            DISK_FULL_MAX_WAIT_S, max(1.0, self.settings.scheduler.poll_s, 2 * self._disk_full_wait_s)
        )
        count = ctx.job.progress.get(POSTPONED, 0)
        because = f"disk full: {first_line(exc)[:300]}"  # a folder copy's error lists every file it could not write
        progress = {
            **ctx.snapshot(),
            POSTPONED: (count if isinstance(count, int) else 0) + 1,
            POSTPONED_BECAUSE: because,
        }
        log.warning(
            "job %d postponed (%s): trying again in %.0f s",
            ctx.job.id,
            because,
            self._disk_full_wait_s,
        )
        try:
            return self.queue.release(ctx.job.id, self.name, progress=progress)
        except ConflictError:
            return self.queue.get(ctx.job.id)

    def _settle(self, ctx: JobContext, error: str, retry: bool) -> Job:
        try:
            return self.queue.fail(ctx.job.id, self.name, error, retry=retry)
        except ConflictError:
            return self.queue.get(ctx.job.id)

    def run(self, stop: threading.Event | None = None, max_jobs: int | None = None, until_idle: bool = False) -> int:
        """Work until ``stop`` is set (or ``max_jobs`` ran, or with ``until_idle`` no job of its kinds is left).

        Returns the number of jobs run."""
        stop = stop or threading.Event()
        if self.release_memory:
            memory.limit_arenas()  # before the jobs' threads (heartbeats, torch's pool) exist
        log.info("worker %s serving job kinds %s", self.name, ", ".join(self.kinds))
        try:
            return self._loop(stop, max_jobs, until_idle)
        finally:
            if self._releasing is not None:
                self._releasing.join()
            try:
                clear_heartbeat(self.heartbeat_file)
            except OSError:
                log.warning("cannot remove the worker heartbeat %s", self.heartbeat_file, exc_info=True)

    def _release_heap(self) -> None:
        """Hand the heap the job freed back to the OS, on a thread of its own: ``malloc_trim`` runs without the GIL
        but for as long as the heap is big (most of a second in a process of gigabytes, a test run's), and on this
        loop it aged the liveness file past its limit. No full garbage collection: it would hold the GIL that long;
        what only cycles keep alive is left to Python's own collector. One release at a time."""
        if self._releasing is not None and self._releasing.is_alive():
            return
        self._releasing = threading.Thread(target=memory.release_memory, name="pwm-heap-release", daemon=True)
        self._releasing.start()

    def _loop(self, stop: threading.Event, max_jobs: int | None, until_idle: bool) -> int:
        done = 0
        while not stop.is_set():
            self.touch_heartbeat()
            if self._policy is not None:
                try:
                    self._policy()
                except Exception:  # the policy must never take the worker down
                    log.exception("continual-learning policy failed")
            started = time.monotonic()
            try:
                job = self.run_once(stop)
            except DATABASE_DOWN as exc:
                # The database restarts or cannot be reached (a job's end could not be recorded, or no claim made):
                # a job in hand keeps its row as it was, and once its lease expires this or another worker resumes
                # it. Exiting instead took every worker down with a PostgreSQL restart (benchmarks/bench_faults.py).
                wait_s = max(1.0, self.settings.scheduler.poll_s)
                log.warning("database unavailable (%s); trying again in %.0f s", first_line(exc), wait_s)
                stop.wait(wait_s)
                continue
            if job is not None and self.release_memory:
                self._release_heap()
            if job is not None and stop.is_set():
                break  # released back to the queue (or finished just as the stop came)
            if job is not None and self._postponed_last:
                stop.wait(self._disk_full_wait_s)  # queued again, not done
                continue
            if job is not None:
                self._disk_full_wait_s = 0.0  # the disk had room for this one
                if not self._yielded_last:  # one that yielded to an upload comes back later: not done yet
                    done += 1
                if max_jobs is not None and done >= max_jobs:
                    break
                continue
            if until_idle and not self._pending():
                break
            stop.wait(max(0.0, self.settings.scheduler.poll_s - (time.monotonic() - started)))
        return done
