"""The job queue over the ``jobs`` table: enqueue, claim under a lease, heartbeat, finish and fail.

Workers share one database. On PostgreSQL a claim is ``SELECT … FOR UPDATE SKIP LOCKED`` (many workers never
block on, nor double-claim, the same row). SQLite has no ``SKIP LOCKED``: a claim there picks a candidate and takes
it with one conditional ``UPDATE`` whose ``WHERE`` repeats the claimability test, so of two racing workers exactly
one sees a changed row. Either way a job is held under a lease (``lease_until``) that heartbeats renew; a worker
that goes silent loses the job when the lease expires and another worker may claim it again (``attempts`` counts
the claims, and a job that keeps losing its worker is failed after ``max_attempts``).
"""

from __future__ import annotations

import builtins
import datetime as dt
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Literal, get_args

from sqlalchemy import Engine, and_, func, or_, select, text, update
from sqlalchemy.orm import Session, sessionmaker

from replay.db import as_utc, snapshot, transaction
from replay.schema import JobRow
from service.errors import ConflictError, NotFoundError, ServiceError

log = logging.getLogger(__name__)


class JobKind(StrEnum):
    """Every kind of job the queue holds: the one definition the handlers, payloads, scheduler, API and CLI use.
    A member is its string (``JobKind.INGEST == "ingest"``), which is what the ``jobs`` table stores."""

    INGEST = "ingest"
    PSEUDO_GT = "pseudo-gt"  # a round's step 1: stage 1, then x_star
    FINE_TUNE = "fine-tune"  # a round's step 2: the world model on the replay mix
    EVALUATE = "evaluate"  # a round's step 3: the promotion gate
    ROAD_LABELLER = "road-labeller"
    WHERE_NEXT = "where-next"  # after a promotion: the map of what the promoted model does not know


JobStatus = Literal["queued", "running", "done", "failed"]
JOB_KINDS: tuple[str, ...] = tuple(kind.value for kind in JobKind)
JOB_STATUSES: tuple[str, ...] = get_args(JobStatus)


def _utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


@dataclass(frozen=True)
class Job:
    """A snapshot of one job row, detached from any session."""

    id: int
    kind: str
    status: str
    payload: dict[str, Any] = field(default_factory=dict)
    progress: dict[str, Any] = field(default_factory=dict)
    result: dict[str, Any] = field(default_factory=dict)
    worker: str | None = None
    attempts: int = 0
    lease_until: dt.datetime | None = None
    heartbeat_at: dt.datetime | None = None
    error: str | None = None
    created_at: dt.datetime | None = None
    updated_at: dt.datetime | None = None

    @classmethod
    def from_row(cls, row: JobRow) -> Job:
        return snapshot(cls, row)


class JobQueue:
    """Background work shared by the API (which enqueues) and workers (which claim and run).

    >>> queue = JobQueue(factory)                      # doctest: +SKIP
    >>> job = queue.enqueue("ingest", {"log_id": 3})   # doctest: +SKIP
    >>> mine = queue.claim("worker-1", ["ingest"], lease_s=60)  # doctest: +SKIP
    >>> queue.heartbeat(mine.id, "worker-1", {"frames": 10})    # doctest: +SKIP
    >>> queue.finish(mine.id, "worker-1", {"samples": 42})      # doctest: +SKIP
    """

    def __init__(self, factory: sessionmaker[Session], max_attempts: int = 3) -> None:
        if max_attempts < 1:
            raise ValueError(f"max_attempts must be at least 1, got {max_attempts}")
        self._factory = factory
        self._max_attempts = max_attempts
        bind = factory.kw.get("bind")
        self._postgres = isinstance(bind, Engine) and bind.dialect.name == "postgresql"

    # -- producers ------------------------------------------------------------------------------------------

    def enqueue(
        self,
        kind: str,
        payload: dict[str, Any] | None = None,
        unique_on: str | None = None,
        unique_among: Sequence[str] = ("queued", "running", "done"),
        dedup_key: str | None = None,
    ) -> Job:
        """Queue a job. With ``unique_on`` naming a payload key, an existing job of the same kind, in one of the
        ``unique_among`` states, with the same value of that key is returned instead of a new one (uploads use
        it so the same log never gets two ingestion jobs).

        ``dedup_key`` is the short form for work without a natural key: it is stored in the payload and a
        queued or running job of the same kind with the same key is returned instead of a new one.
        """
        _check_kind(kind)
        payload = dict(payload or {})
        if dedup_key is not None:
            if unique_on is not None:
                raise ValueError("give unique_on or dedup_key, not both")
            payload["dedup_key"] = dedup_key
            unique_on, unique_among = "dedup_key", ("queued", "running")
        with transaction(self._factory) as session:
            if unique_on is not None:
                if unique_on not in payload:
                    raise ValueError(f"unique_on={unique_on!r} is not a key of the payload")
                self._serialise_writers(session, f"jobs:{kind}:{unique_on}")
                existing = self._find_live(session, kind, unique_on, payload[unique_on], unique_among)
                if existing is not None:
                    return Job.from_row(existing)
            row = JobRow(kind=kind, status="queued", payload=payload, progress={}, result={}, attempts=0)
            session.add(row)
            session.flush()
            log.info("queued %s job %d", kind, row.id)
            return Job.from_row(row)

    def claim(self, worker: str, kinds: Sequence[str], lease_s: float) -> Job | None:
        """Take the oldest claimable job of one of ``kinds`` for ``worker``, or None when there is none.

        Claimable: queued, or running with an expired lease (its worker went silent)."""
        if not worker:
            raise ValueError("worker must be a non-empty name")
        if not lease_s > 0:
            raise ValueError(f"lease_s must be positive, got {lease_s}")
        for kind in kinds:
            _check_kind(kind)
        if not kinds:
            return None
        self._fail_exhausted(list(kinds))
        if self._postgres:
            return self._claim_skip_locked(worker, list(kinds), lease_s)
        return self._claim_conditional(worker, list(kinds), lease_s)

    def heartbeat(
        self, job_id: int, worker: str, progress: dict[str, Any] | None = None, lease_s: float | None = None
    ) -> Job:
        """Renew the lease (by ``lease_s``, default the length granted at claim) and store ``progress``.

        Raises ``ConflictError`` when the worker no longer holds the job (its lease expired and someone else
        claimed it, or it was finished): the caller should stop working on it."""
        with transaction(self._factory) as session:
            row = self._held(session, job_id, worker)
            now = _utcnow()
            if lease_s is None:
                granted = (as_utc(row.lease_until) or now) - (as_utc(row.heartbeat_at) or now)
                lease = max(granted, dt.timedelta(seconds=1))
            else:
                if not lease_s > 0:
                    raise ValueError(f"lease_s must be positive, got {lease_s}")
                lease = dt.timedelta(seconds=lease_s)
            values: dict[str, Any] = {"lease_until": now + lease, "heartbeat_at": now, "updated_at": now}
            if progress is not None:
                values["progress"] = dict(progress)
            self._guarded_update(session, job_id, worker, values)
            return self._get(session, job_id)

    def finish(self, job_id: int, worker: str, result: dict[str, Any] | None = None) -> Job:
        """Mark a held job done with its ``result``."""
        with transaction(self._factory) as session:
            self._held(session, job_id, worker)
            now = _utcnow()
            values = {"status": "done", "result": dict(result or {}), "lease_until": None, "updated_at": now}
            self._guarded_update(session, job_id, worker, values)
            log.info("job %d done", job_id)
            return self._get(session, job_id)

    def fail(self, job_id: int, worker: str, error: str, retry: bool = False) -> Job:
        """Mark a held job failed with ``error``; with ``retry`` it goes back to the queue while attempts last."""
        with transaction(self._factory) as session:
            row = self._held(session, job_id, worker)
            now = _utcnow()
            again = retry and (row.attempts or 0) < self._max_attempts
            values: dict[str, Any] = {
                "status": "queued" if again else "failed",
                "error": error,
                "lease_until": None,
                "updated_at": now,
            }
            if again:
                values["worker"] = None
            self._guarded_update(session, job_id, worker, values)
            log.warning("job %d %s: %s", job_id, "requeued" if again else "failed", error)
            return self._get(session, job_id)

    def release(self, job_id: int, worker: str, progress: dict[str, Any] | None = None) -> Job:
        """Put a held job back in the queue, unfinished and not failed (its worker is stopping, or it gave way to an
        upload): the attempt it was given is not counted, so stopping a worker again and again never exhausts a job.
        ``progress``, when given, is stored with it (what the next attempt reads in ``Job.progress``)."""
        with transaction(self._factory) as session:
            row = self._held(session, job_id, worker)
            values: dict[str, Any] = {
                "status": "queued",
                "worker": None,
                "lease_until": None,
                "attempts": max((row.attempts or 0) - 1, 0),
                "updated_at": _utcnow(),
            }
            if progress is not None:
                values["progress"] = dict(progress)
            self._guarded_update(session, job_id, worker, values)
            log.info("job %d back in the queue: its worker is stopping", job_id)
            return self._get(session, job_id)

    # -- readers --------------------------------------------------------------------------------------------

    def get(self, job_id: int) -> Job:
        with self._factory() as session:
            return self._get(session, job_id)

    def recent(
        self, kind: str | None = None, status: str | None = None, limit: int = 100, newest_first: bool = True
    ) -> builtins.list[Job]:
        """Jobs, newest first by default, optionally of one kind and status."""
        query = select(JobRow)
        if kind is not None:
            query = query.where(JobRow.kind == kind)
        if status is not None:
            query = query.where(JobRow.status == status)
        query = query.order_by(JobRow.id.desc() if newest_first else JobRow.id.asc()).limit(max(0, limit))
        with self._factory() as session:
            return [Job.from_row(row) for row in session.scalars(query)]

    def list(self, kind: str | None = None, status: str | None = None, limit: int = 100) -> builtins.list[Job]:
        """Jobs newest first (the same as :meth:`recent`)."""
        return self.recent(kind=kind, status=status, limit=limit)

    def find(self, kind: str, key: str, value: Any) -> Job | None:
        """The newest job of ``kind`` whose payload holds ``key == value``."""
        with self._factory() as session:
            row = session.scalars(
                select(JobRow)
                .where(JobRow.kind == kind, _payload_equals(key, value))
                .order_by(JobRow.id.desc())
                .limit(1)
            ).first()
            return Job.from_row(row) if row is not None else None

    def find_each(self, kind: str, key: str, values: Sequence[int]) -> dict[int, Job]:
        """The newest job of ``kind`` for each of ``values`` of the integer payload field ``key`` (one query, so a
        page of logs costs one scan of the jobs, not one per log); values without a job are absent."""
        wanted = sorted({int(v) for v in values})
        if not wanted:
            return {}
        element = JobRow.payload[key].as_integer()
        query = select(JobRow).where(JobRow.kind == kind, element.in_(wanted)).order_by(JobRow.id.desc())
        found: dict[int, Job] = {}
        with self._factory() as session:
            for row in session.scalars(query):
                found.setdefault(int(row.payload[key]), Job.from_row(row))
        return found

    def count(self, kinds: Sequence[str], statuses: Sequence[str]) -> int:
        """How many jobs of one of ``kinds`` are in one of ``statuses``."""
        query = (
            select(func.count())
            .select_from(JobRow)
            .where(JobRow.kind.in_(list(kinds)), JobRow.status.in_(list(statuses)))
        )
        with self._factory() as session:
            return int(session.scalar(query) or 0)

    def claimable_count(self, kinds: Sequence[str]) -> int:
        """How many jobs of one of ``kinds`` a worker could claim now: queued, or running past their lease (their
        worker froze or died). A worker deciding whether to give way must see both, or a frozen worker's job waits
        until the busy one's whole round is done."""
        query = select(func.count()).select_from(JobRow).where(JobRow.kind.in_(list(kinds)), self._claimable(_utcnow()))
        with self._factory() as session:
            return int(session.scalar(query) or 0)

    def counts(self) -> dict[str, dict[str, int]]:
        """Jobs per kind and status, e.g. ``{"ingest": {"queued": 2, "done": 5}}``."""
        with self._factory() as session:
            query = select(JobRow.kind, JobRow.status, func.count()).group_by(JobRow.kind, JobRow.status)
            rows = session.execute(query)
            out: dict[str, dict[str, int]] = {}
            for kind, status, count in rows:
                out.setdefault(kind, {})[status] = int(count)
            return out

    # -- internals ------------------------------------------------------------------------------------------

    def _claimable(self, now: dt.datetime) -> Any:
        return or_(
            JobRow.status == "queued",
            and_(JobRow.status == "running", JobRow.lease_until.is_not(None), JobRow.lease_until < now),
        )

    def _claim_values(self, worker: str, lease_s: float, now: dt.datetime) -> dict[str, Any]:
        return {
            "status": "running",
            "worker": worker,
            "attempts": JobRow.attempts + 1,
            "lease_until": now + dt.timedelta(seconds=lease_s),
            "heartbeat_at": now,
            "updated_at": now,
        }

    def _claim_skip_locked(self, worker: str, kinds: builtins.list[str], lease_s: float) -> Job | None:
        with transaction(self._factory) as session:
            now = _utcnow()
            row = session.scalars(
                select(JobRow)
                .where(JobRow.kind.in_(kinds), self._claimable(now))
                .order_by(JobRow.id)
                .limit(1)
                .with_for_update(skip_locked=True)
            ).first()
            if row is None:
                return None
            values = self._claim_values(worker, lease_s, now)
            session.execute(update(JobRow).where(JobRow.id == row.id).values(**values))
            claimed = self._get(session, row.id)
        log.info("%s claimed %s job %d (attempt %d)", worker, claimed.kind, claimed.id, claimed.attempts)
        return claimed

    def _claim_conditional(self, worker: str, kinds: builtins.list[str], lease_s: float) -> Job | None:
        # A few rounds: a lost race means another worker took that row, so look again.
        for _ in range(16):
            with transaction(self._factory) as session:
                now = _utcnow()
                candidates = session.scalars(
                    select(JobRow.id).where(JobRow.kind.in_(kinds), self._claimable(now)).order_by(JobRow.id).limit(8)
                ).all()
                if not candidates:
                    return None
                for job_id in candidates:
                    taken = session.execute(
                        update(JobRow)
                        .where(JobRow.id == job_id, self._claimable(now))
                        .values(**self._claim_values(worker, lease_s, now))
                        .execution_options(synchronize_session=False)
                    )
                    if _rowcount(taken) == 1:
                        claimed = self._get(session, job_id)
                        log.info("%s claimed %s job %d (attempt %d)", worker, claimed.kind, job_id, claimed.attempts)
                        return claimed
        return None

    def _fail_exhausted(self, kinds: builtins.list[str]) -> None:
        """Jobs whose lease expired after the last allowed attempt are failed, not handed out again."""
        now = _utcnow()
        with transaction(self._factory) as session:
            result = session.execute(
                update(JobRow)
                .where(
                    JobRow.kind.in_(kinds),
                    JobRow.status == "running",
                    JobRow.lease_until.is_not(None),
                    JobRow.lease_until < now,
                    JobRow.attempts >= self._max_attempts,
                )
                .values(
                    status="failed",
                    lease_until=None,
                    updated_at=now,
                    error=f"lease expired {self._max_attempts} times: the worker stopped without reporting",
                )
                .execution_options(synchronize_session=False)
            )
            if exhausted := _rowcount(result):
                log.warning("failed %d job(s) whose workers kept going silent", exhausted)

    def _held(self, session: Session, job_id: int, worker: str) -> JobRow:
        row = session.get(JobRow, job_id)
        if row is None:
            raise NotFoundError(f"job {job_id} does not exist")
        if row.status != "running" or row.worker != worker:
            holder = f"held by {row.worker}" if row.status == "running" else row.status
            raise ConflictError(f"job {job_id} is not held by {worker} (it is {holder})")
        return row

    def _guarded_update(self, session: Session, job_id: int, worker: str, values: dict[str, Any]) -> None:
        # The WHERE repeats the ownership test, so a worker whose lease was taken over cannot overwrite.
        result = session.execute(
            update(JobRow)
            .where(JobRow.id == job_id, JobRow.worker == worker, JobRow.status == "running")
            .values(**values)
            .execution_options(synchronize_session=False)
        )
        if _rowcount(result) != 1:
            raise ConflictError(f"job {job_id} is no longer held by {worker}")

    def _get(self, session: Session, job_id: int) -> Job:
        session.expire_all()
        row = session.get(JobRow, job_id)
        if row is None:
            raise NotFoundError(f"job {job_id} does not exist")
        return Job.from_row(row)

    def _find_live(self, session: Session, kind: str, key: str, value: Any, statuses: Sequence[str]) -> JobRow | None:
        return session.scalars(
            select(JobRow)
            .where(JobRow.kind == kind, JobRow.status.in_(list(statuses)), _payload_equals(key, value))
            .order_by(JobRow.id.desc())
            .limit(1)
        ).first()

    def _serialise_writers(self, session: Session, key: str) -> None:
        """Make check-then-insert atomic: a transaction-scoped advisory lock on PostgreSQL; on SQLite a no-op
        write takes the database write lock up front, so a second writer waits instead of racing."""
        if self._postgres:
            session.execute(text("SELECT pg_advisory_xact_lock(hashtext(:key))"), {"key": key})
        else:
            session.execute(update(JobRow).where(JobRow.id == -1).values(status="queued"))


def _payload_equals(key: str, value: Any) -> Any:
    element = JobRow.payload[key]
    if isinstance(value, bool):
        return element.as_boolean() == value
    if isinstance(value, int):
        return element.as_integer() == value
    if isinstance(value, float):
        return element.as_float() == value
    if isinstance(value, str):
        return element.as_string() == value
    raise ServiceError(f"cannot match job payloads on a {type(value).__name__}")


def _rowcount(result: Any) -> int:
    # UPDATE results are CursorResults; their rowcount is what makes the conditional claim atomic.
    return int(getattr(result, "rowcount", 0) or 0)


def _check_kind(kind: str) -> None:
    if kind not in JOB_KINDS:
        raise ValueError(f"unknown job kind {kind!r}; known: {', '.join(JOB_KINDS)}")
