"""The faults themselves: each waits for its moment on the running stack (a job in the right stage, read from the
shared database), adds a random delay, injects the fault and returns the window it lasted. What a fault did to the
service is read afterwards from the sampler's record and the invariants (``benchmarks._faults_invariants``).
"""

from __future__ import annotations

import random
import signal
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy import create_engine, func, select, text
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from benchmarks._console import wait_until
from benchmarks._faults_disk import SmallDisk
from benchmarks._faults_drives import Drive
from benchmarks._faults_postgres import PrivatePostgres
from benchmarks._faults_stack import LEASE_S, WORKERS, Stack, post_log, upload
from durable import TMP_PREFIX
from replay.schema import JobRow, LogRow, ModelRow, SampleRow
from service.base_models import WORLD_MODEL
from service.model_folders import MODELS
from service.runtime import get_store
from service.uploads import upload_key
from service.worker import POSTPONED

# The policy queues a round within a poll of an ingestion's end: a queue empty this long has no round coming.
NUDGE_IDLE_S = 3.0
WAIT_S = 300.0  # for a job to reach its stage, or to end, on a busy 2-core machine: a few rounds
API_BACK_S = 90.0  # an API not ready again within three times the recovery target has failed its round


class FaultMissed(RuntimeError):
    """The moment a fault waits for never came (say, no round started): the round is reported, not counted."""


@dataclass
class Context:
    stack: Stack
    postgres: PrivatePostgres
    drives: Iterator[Drive]
    rng: random.Random
    expected: dict[int, frozenset[int]] = field(default_factory=dict)  # log id -> frames it must hold
    engine: Engine | None = None
    idle_since: float | None = None  # since when no job has been queued or running (None: one is)

    def db(self) -> Session:
        if self.engine is None:
            self.engine = create_engine(self.stack.database_url, pool_pre_ping=True)
        return Session(self.engine)

    def running(self, kind: str, ready: Callable[[JobRow], bool] = lambda _: True) -> JobRow | None:
        """A running job of ``kind`` whose owner is one of the stack's workers and for which ``ready`` holds."""
        rows = self.running_jobs()
        return next((r for r in rows if r.kind == kind and r.worker in self.stack.procs and ready(r)), None)

    def running_jobs(self) -> list[JobRow]:
        """Every running job (none while the database is down)."""
        try:
            with self.db() as session:
                return list(session.scalars(select(JobRow).where(JobRow.status == "running")).all())
        except Exception:  # the database is down for a moment (a restart fault of an earlier round)
            return []

    def job(self, job_id: int) -> JobRow:
        with self.db() as session:
            row = session.get(JobRow, job_id)
            assert row is not None
            return row

    def samples(self, log_id: int) -> int:
        with self.db() as session:
            return int(session.scalar(select(func.count()).where(SampleRow.log_id == log_id)) or 0)

    def upload_next(self, drive: Drive | None = None) -> dict[str, Any]:
        """Upload ``drive`` (default: the next one); it is then expected to be ingested exactly once."""
        drive = drive or next(self.drives)
        answer = upload(self.stack.url, drive.path)
        self.idle_since = None
        self.expected[int(answer["log_id"])] = drive.frames
        return answer

    def disk(self, name: str) -> SmallDisk:
        """The small filesystem ``name``'s data is on; the fault is missed when there is none."""
        if name not in self.stack.disks:
            raise FaultMissed(f"no small filesystem to fill: {self.stack.no_disks or 'not mounted'}")
        return self.stack.disks[name]

    def logs(self) -> int:
        with self.db() as session:
            return int(session.scalar(select(func.count()).select_from(LogRow)) or 0)

    def versions(self) -> set[str]:
        with self.db() as session:
            return set(session.scalars(select(ModelRow.version).where(ModelRow.kind == WORLD_MODEL)))

    def jitter(self, most_s: float) -> None:
        time.sleep(self.rng.uniform(0.0, most_s))


def wait(pred: Callable[[], Any], timeout_s: float, what: str) -> Any:
    return wait_until(pred, timeout_s, what, FaultMissed)


def _ingesting(ctx: Context) -> JobRow:
    """Upload a drive and wait until its ingestion job has committed its first samples (then a random delay)."""
    answer = ctx.upload_next()
    job_id, log_id = int(answer["job_id"]), int(answer["log_id"])
    wait(lambda: ctx.samples(log_id) > 0, WAIT_S, f"log {log_id}'s first samples")
    ctx.jitter(1.0)
    return ctx.job(job_id)


def _done(ctx: Context, job_id: int) -> None:
    def ended() -> bool:
        dead = [name for name, proc in ctx.stack.procs.items() if proc.poll() is not None]
        if dead:
            raise AssertionError(f"{', '.join(dead)} exited while job {job_id} was under way")
        return ctx.job(job_id).status in ("done", "failed")

    wait(ended, WAIT_S, f"job {job_id} to end")


def _in_stage_nudge(ctx: Context) -> None:
    """Upload another drive once no job has been queued or running for ``NUDGE_IDLE_S``: rounds start only on new
    training samples."""
    with ctx.db() as session:
        busy = session.scalar(select(func.count()).where(JobRow.status.in_(["queued", "running"])))
    now = time.monotonic()
    if busy:
        ctx.idle_since = None
    elif ctx.idle_since is None:
        ctx.idle_since = now
    elif now - ctx.idle_since >= NUDGE_IDLE_S:
        ctx.upload_next()


def _in_stage(ctx: Context, kind: str, ready: Callable[[JobRow], bool] = lambda _: True) -> JobRow:
    """Wait for a running ``kind`` job where ``ready`` holds. Rounds start only on new training samples, so while
    no round and no ingestion is under way, another drive is uploaded (a drive may land in the validation split)."""

    def found() -> JobRow | None:
        row = ctx.running(kind, ready)
        if row is None:
            _in_stage_nudge(ctx)
        return row

    row: JobRow = wait(found, WAIT_S, f"a running {kind} job")
    return row


def _step(row: JobRow) -> tuple[int, int]:
    progress = row.progress or {}
    return int(progress.get("step") or 0), int(progress.get("steps") or 0)


def _during(ctx: Context, job: JobRow, fault: Callable[[], object]) -> tuple[float, float]:
    """Inject ``fault`` while ``job`` is under way, then wait until the job has ended; the fault's start and end."""
    start = time.monotonic()
    fault()
    end = time.monotonic()
    _done(ctx, job.id)
    return start, end


def _kill_owner(ctx: Context, job: JobRow) -> tuple[float, float]:
    """SIGKILL the worker that holds ``job``, then wait until the job has ended; the kill's start and end."""
    return _during(ctx, job, lambda: ctx.stack.kill(str(job.worker)))


def kill_worker_ingesting(ctx: Context) -> tuple[float, float]:
    job = _ingesting(ctx)
    return _kill_owner(ctx, job)


def kill_worker_training(ctx: Context) -> tuple[float, float]:
    """In the training loop: the job reports its step only every few steps, so "before the last step" is the
    moment, plus a random delay (still before the last step when the kill comes)."""
    first = _in_stage(ctx, "fine-tune", lambda r: _step(r)[1] > 0 and _step(r)[0] < _step(r)[1])
    ctx.jitter(3.0)
    job = ctx.running("fine-tune", lambda r: r.id == first.id and _step(r)[0] < _step(r)[1])
    if job is None:
        raise FaultMissed(f"fine-tune job {first.id} left its training loop during the random delay")
    return _kill_owner(ctx, job)


def kill_worker_publishing(ctx: Context) -> tuple[float, float]:
    """At the last step: what is left of the job is writing, uploading and registering the checkpoint."""
    job = _in_stage(ctx, "fine-tune", lambda r: _step(r)[1] > 0 and _step(r)[0] >= _step(r)[1])
    return _kill_owner(ctx, job)


def kill_worker_regenerating(ctx: Context) -> tuple[float, float]:
    job = _in_stage(ctx, "pseudo-gt", lambda r: "regenerating" in str((r.progress or {}).get("stage", "")))
    return _kill_owner(ctx, job)


class _EndedFirst(FaultMissed):
    """The job a fault waited to freeze ended before the signal landed: a missed moment, known at once."""


def pause_worker_past_lease(ctx: Context) -> tuple[float, float]:
    """SIGSTOP the ingesting worker until the other took the job over (or 3 leases), then SIGCONT it."""
    job = _ingesting(ctx)
    name = str(job.worker)
    proc = ctx.stack.procs[name]
    others: list[str] = []  # what the other workers were running while the job waited, for a miss's reason

    def taken() -> bool:
        current = ctx.job(job.id)
        if current.worker == name and current.status in ("done", "failed"):
            # It ended before the SIGSTOP landed (a short drive's ingestion can finish within the random delay):
            # nothing was frozen, so no one can take it over (seen in CI: a 60 s wait for a finished job).
            raise _EndedFirst(f"job {job.id} ended ({current.status}) on {name} before the SIGSTOP landed")
        for row in ctx.running_jobs():
            if row.worker != name:
                doing = f"{row.kind} ({(row.progress or {}).get('stage', '')})"
                if doing not in others:
                    others.append(doing)
        return current.worker != name

    start = time.monotonic()
    proc.send_signal(signal.SIGSTOP)
    try:
        wait(taken, 3 * LEASE_S + 30, f"job {job.id} taken from {name}")
    except _EndedFirst:
        raise
    except FaultMissed as exc:
        why = f"the other worker ran {', '.join(others) or 'nothing'} meanwhile; {_why_not_taken(ctx, job.id)}"
        raise FaultMissed(f"{exc}; {why}") from exc
    finally:
        proc.send_signal(signal.SIGCONT)
    end = time.monotonic()
    _done(ctx, job.id)
    return start, end


def _why_not_taken(ctx: Context, job_id: int) -> str:
    """Whether ``job_id``'s row is locked (a claim's ``SKIP LOCKED`` passes over it) and which sessions sit in an
    open transaction: a frozen worker stopped inside one keeps its locks until it runs again."""
    try:
        with ctx.db() as session:
            idle = session.execute(
                text(
                    "SELECT pid, state, now() - xact_start AS age, left(query, 100) FROM pg_stat_activity"
                    " WHERE state LIKE 'idle in transaction%' OR (state = 'active' AND pid <> pg_backend_pid()"
                    " AND xact_start < now() - interval '5 seconds')"
                )
            ).all()
            row = session.execute(
                text(
                    "SELECT status, attempts, EXTRACT(EPOCH FROM lease_until - now()) AS left FROM jobs WHERE id = :id"
                ),
                {"id": job_id},
            ).one()
            try:
                session.execute(text("SELECT id FROM jobs WHERE id = :id FOR UPDATE NOWAIT"), {"id": job_id})
                locked = "not locked"
            except Exception as exc:  # LockNotAvailable: another transaction holds the row
                locked = f"locked ({type(getattr(exc, 'orig', exc)).__name__})"
            session.rollback()
    except Exception as exc:  # the diagnosis must not hide the miss
        return f"could not read the locks: {exc}"
    sessions = "; ".join(f"pid {p} {state} for {age} running {query!r}" for p, state, age, query in idle)
    lease = f"{row.status}, attempt {row.attempts}, lease ends in {float(row.left or 0):.1f} s"
    return f"job {job_id} ({lease}): its row {locked}; open transactions: {sessions or 'none'}"


def restart_postgres_ingesting(ctx: Context) -> tuple[float, float]:
    return _during(ctx, _ingesting(ctx), ctx.postgres.restart)


def restart_postgres_promoting(ctx: Context) -> tuple[float, float]:
    job = _in_stage(ctx, "evaluate")
    ctx.jitter(0.5)
    return _during(ctx, job, ctx.postgres.restart)


def kill_api(ctx: Context) -> tuple[float, float]:
    ctx.jitter(2.0)
    start = time.monotonic()
    ctx.stack.kill("api")
    try:
        wait(ctx.stack.api_up, API_BACK_S, "the API back up")
    except FaultMissed as exc:  # the fault landed: an API that does not come back is the service's failure
        raise AssertionError(f"the restarted API not ready: {exc}") from exc
    return start, time.monotonic()


def corrupt_blob(ctx: Context) -> tuple[float, float]:
    """Flip one byte of one stored sample blob in the bucket; ``pwm replay check`` must name it, the service keep
    serving. The blob is put back afterwards, so that later rounds' checks read a sound buffer."""
    with ctx.db() as session:
        keys = list(session.scalars(select(SampleRow.blob_key).limit(50)))
    if not keys:
        raise FaultMissed("no stored blob to corrupt")
    key = ctx.rng.choice(keys)
    store = get_store(ctx.stack.settings("api")).child("blobs")
    name = next((o.key for o in store.list() if key in o.key), None)
    if name is None:
        raise FaultMissed(f"blob {key} not found in the bucket")
    good = store.get(name)
    bad = bytearray(good)
    bad[len(bad) // 2] ^= 0xFF
    start = time.monotonic()
    store.put(name, bytes(bad))
    check = ctx.stack.pwm("api", "replay", "check", "--json")
    detected = check.returncode == 1 and f"blob {key[:12]}" in check.stdout  # the check names a blob by 12 digits
    store.put(name, good)
    end = time.monotonic()
    if not detected:
        raise AssertionError(f"replay check did not name the corrupt blob {key}: {check.stdout[-500:]}")
    return start, end


def corrupt_upload(ctx: Context) -> tuple[float, float]:
    """An accepted upload whose bytes in the bucket change before a worker fetches it (both workers paused for the
    moment): the worker must refuse it by its sha256 (the job fails with the reason), never ingest it."""
    workers = [ctx.stack.procs[name] for name in WORKERS]
    for proc in workers:
        proc.send_signal(signal.SIGSTOP)
    try:
        answer = upload(ctx.stack.url, next(ctx.drives).path)
        store = get_store(ctx.stack.settings("api")).child("uploads")
        key = upload_key(str(answer["sha256"]))
        start = time.monotonic()
        bad = bytearray(store.get(key))
        bad[len(bad) // 2] ^= 0xFF
        store.put(key, bytes(bad))
    finally:
        for proc in workers:
            proc.send_signal(signal.SIGCONT)
    job_id, log_id = int(answer["job_id"]), int(answer["log_id"])
    _done(ctx, job_id)
    end = time.monotonic()
    job = ctx.job(job_id)
    if job.status != "failed" or ctx.samples(log_id) != 0:
        raise AssertionError(f"a corrupt upload was ingested: job {job_id} {job.status}, {ctx.samples(log_id)} samples")
    return start, end


def corrupt_checkpoint(ctx: Context) -> tuple[float, float]:
    """One file of the next published candidate changes in the bucket before anyone downloads it; every host that
    reads it must refuse it by the manifest's sha256 and the API keep serving the model it has."""
    with ctx.db() as session:
        known = set(session.scalars(select(ModelRow.version)))

    def new_candidate() -> str | None:
        with ctx.db() as session:
            rows = session.scalars(select(ModelRow.version).where(ModelRow.kind == WORLD_MODEL)).all()
        fresh = [v for v in rows if v not in known]
        if not fresh:
            _in_stage_nudge(ctx)
        return fresh[0] if fresh else None

    version = str(wait(new_candidate, WAIT_S, "a newly published world model"))
    store = get_store(ctx.stack.settings("api")).child(f"{MODELS}/{WORLD_MODEL}/{version}")
    name = next(o.key for o in store.list() if o.key.endswith(".safetensors"))
    start = time.monotonic()
    bad = bytearray(store.get(name))
    bad[len(bad) // 2] ^= 0xFF
    store.put(name, bytes(bad))
    # Until its round ends: the evaluation on another host, and the API's next look at the registry.
    wait(lambda: not ctx.running("evaluate"), WAIT_S, "the candidate's evaluation to end")
    time.sleep(3 * ctx.stack.settings("api").api.model_poll_s)
    return start, time.monotonic()


def _left_behind(folder: Path, since: float, before: float) -> list[str]:
    """Temporary files or folders under ``folder`` last changed between ``since`` and ``before`` (wall clock): a
    write failed by this fault's full disk left them. Older ones are an earlier fault's (a SIGKILL mid-write leaves
    its temporary folder in the run folder, removed with the run or by retention's sweep of stale temporaries)."""
    return [str(p) for p in folder.rglob(f"{TMP_PREFIX}*") if since <= p.lstat().st_mtime < before]


def fill_disk_uploading(ctx: Context) -> tuple[float, float]:
    """The API's data folder fills while a drive streams in (at a random point of it): the upload is a 507 problem
    and keeps nothing (no part file, no log row) while sampling goes on; once space is freed the same drive is
    accepted and ingested."""
    disk = ctx.disk("api")
    drive = next(ctx.drives)
    logs = ctx.logs()
    start = time.monotonic()
    disk.fill(leave_bytes=int(drive.path.stat().st_size * ctx.rng.uniform(0.1, 0.9)))
    try:
        answer = post_log(ctx.stack.url, drive.path)
        left = [p.name for p in disk.path.rglob("*.part")]
        logged = ctx.logs()
    finally:
        disk.free()
    end = time.monotonic()
    problem = answer.json() if answer.headers.get("content-type", "").startswith("application/problem+json") else {}
    if answer.status_code != 507 or problem.get("type") != "urn:pwm:problem:insufficient-storage":
        raise AssertionError(f"an upload into a full disk was answered {answer.status_code}: {answer.text[:200]}")
    if "retry-after" not in answer.headers or left or logged != logs:
        raise AssertionError(f"the refused upload left {left} and {logged - logs} log rows, or no Retry-After")
    accepted = ctx.upload_next(drive)
    _done(ctx, int(accepted["job_id"]))
    return start, end


def fill_disk_publishing(ctx: Context) -> tuple[float, float]:
    """Both workers' checkpoint folders fill while a fine-tune job trains (then a random delay): the job's next
    checkpoint write or the copy it publishes finds no space, and the job goes back to the queue (postponed, not
    failed) with nothing of its version registered or left half-written, while the API serves the model it has.
    Once space is freed the job publishes and its version is registered."""
    disks = [ctx.disk(name) for name in WORKERS]
    first = _in_stage(ctx, "fine-tune", lambda r: _step(r)[1] > 0 and _step(r)[0] < _step(r)[1])
    ctx.jitter(2.0)
    versions = ctx.versions()

    def met_full_disk() -> JobRow | None:
        row = ctx.job(first.id)
        return row if row.status in ("done", "failed") or (row.progress or {}).get(POSTPONED) else None

    start, filled = time.monotonic(), time.time()
    for disk in disks:
        disk.fill()
    try:
        if wait(met_full_disk, WAIT_S, f"fine-tune job {first.id} to meet the full disks").status in ("done", "failed"):
            raise FaultMissed(f"fine-tune job {first.id} ended before the disks filled")
        ctx.jitter(3.0)  # the disks stay full a while: the job is postponed again and again, never failed
        held, registered = ctx.job(first.id), ctx.versions() - versions
    finally:
        for disk in disks:
            disk.free()
    end, freed = time.monotonic(), time.time()
    if held.status == "failed" or registered:
        raise AssertionError(f"on full disks job {first.id} was {held.status} ({held.error}); registered {registered}")
    _done(ctx, first.id)
    done = ctx.job(first.id)
    if done.status != "done" or str((done.result or {}).get("version")) not in ctx.versions():
        raise AssertionError(f"fine-tune job {first.id} did not publish once space was freed: {done.error}")
    left = [p for disk in disks for p in _left_behind(disk.path, filled, freed)]
    if left:
        raise AssertionError(f"the full disks' failed writes left {left[:3]}")
    return start, end


FAULTS: dict[str, Callable[[Context], tuple[float, float]]] = {
    "SIGKILL worker during ingestion": kill_worker_ingesting,
    "SIGKILL worker during training": kill_worker_training,
    "SIGKILL worker during checkpoint publishing": kill_worker_publishing,
    "SIGKILL worker during stage-1 regeneration": kill_worker_regenerating,
    "SIGSTOP worker past its lease, then SIGCONT": pause_worker_past_lease,
    "restart PostgreSQL during ingestion": restart_postgres_ingesting,
    "restart PostgreSQL during promotion": restart_postgres_promoting,
    "corrupt one stored blob": corrupt_blob,
    "SIGKILL the API under load": kill_api,
    "corrupt one stored upload": corrupt_upload,
    "corrupt one checkpoint file": corrupt_checkpoint,
    "fill the disk during an upload": fill_disk_uploading,
    "fill the disk during checkpoint publishing": fill_disk_publishing,
}
