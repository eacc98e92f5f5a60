"""The continual-learning policy: when to start a training round, and what a round covers.

A round is a chain of three jobs sharing a ``round`` number in their payload:

1. ``pseudo-gt``: fine-tune the stage-1 models on a replay mix, then regenerate stale ``x_star``;
2. ``fine-tune``: fine-tune the HVAE from the promoted checkpoint on a replay mix of the round's new samples and
   the whole buffer (the replay that prevents forgetting);
3. ``evaluate``: score the candidate and the current model on the fixed validation states; promote the candidate
   when it is not worse beyond the promotion margin, else keep it as a rejected candidate.

Each job enqueues the next when it finishes, so a round survives worker restarts job by job. The new data of a
round are the training samples whose insertion ``seq`` lies in ``(since_seq, until_seq]``; the next round starts
where the last one (successful or not) ended, so no sample is counted as "new" twice.
"""

from __future__ import annotations

import datetime as dt
import logging
from dataclasses import dataclass
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from replay.schema import JobRow, SampleRow
from service.jobs import Job, JobQueue
from service.settings import SchedulerSettings

log = logging.getLogger(__name__)

ROUND_KINDS = ("pseudo-gt", "fine-tune", "evaluate")
LIVE = ("queued", "running")


@dataclass(frozen=True)
class RoundDecision:
    """What the policy saw and decided on one tick (logged, and shown by ``GET /v1/training``)."""

    start: bool
    reason: str
    new_samples: int
    since_seq: int
    until_seq: int


# Insertion sequence numbers start at 0, so "nothing seen yet" is one below.
BEFORE_FIRST_SEQ = -1


def newest_seq(factory: sessionmaker[Session], split: str = "train") -> int:
    """The insertion sequence number of the newest sample of ``split`` (``BEFORE_FIRST_SEQ`` when empty)."""
    with factory() as session:
        value = session.scalar(select(func.max(SampleRow.seq)).where(SampleRow.split == split))
    return int(value) if value is not None else BEFORE_FIRST_SEQ


def count_new(
    factory: sessionmaker[Session], since_seq: int, until_seq: int | None = None, split: str = "train"
) -> int:
    """Training samples inserted after ``since_seq`` (and up to ``until_seq``): one indexed range count."""
    query = select(func.count()).select_from(SampleRow).where(SampleRow.split == split, SampleRow.seq > since_seq)
    if until_seq is not None:
        query = query.where(SampleRow.seq <= until_seq)
    with factory() as session:
        return int(session.scalar(query) or 0)


def new_sample_ids(factory: sessionmaker[Session], since_seq: int, until_seq: int, split: str = "train") -> list[int]:
    """Ids of the round's new samples, oldest first."""
    query = (
        select(SampleRow.id)
        .where(SampleRow.split == split, SampleRow.seq > since_seq, SampleRow.seq <= until_seq)
        .order_by(SampleRow.seq)
    )
    with factory() as session:
        return [int(i) for i in session.scalars(query)]


class ContinualPolicy:
    """Decides, on every worker tick, whether to start the next round; at most one round runs at a time."""

    def __init__(self, factory: sessionmaker[Session], queue: JobQueue, settings: SchedulerSettings) -> None:
        self._factory = factory
        self._queue = queue
        self._settings = settings
        self.last_decision: RoundDecision | None = None

    def last_round(self) -> Job | None:
        """The newest round-opening job (``pseudo-gt`` with a round number), whatever its status."""
        for job in self._queue.recent(kind="pseudo-gt", limit=20):
            if "round" in job.payload:
                return job
        return None

    def _live(self, kinds: tuple[str, ...]) -> int:
        with self._factory() as session:
            live = session.scalar(
                select(func.count()).select_from(JobRow).where(JobRow.kind.in_(kinds), JobRow.status.in_(LIVE))
            )
        return int(live or 0)

    def round_running(self) -> bool:
        return self._live(ROUND_KINDS) > 0

    def decide(self, now: dt.datetime | None = None) -> RoundDecision:
        now = now or dt.datetime.now(dt.UTC)
        last = self.last_round()
        since = int(last.payload.get("until_seq", BEFORE_FIRST_SEQ)) if last is not None else BEFORE_FIRST_SEQ
        until = newest_seq(self._factory)
        new = count_new(self._factory, since, until)
        if self.round_running():
            return RoundDecision(False, "a round is running", new, since, until)
        if new == 0:
            return RoundDecision(False, "no new samples", new, since, until)
        if self._live(("ingest",)):
            # Logs still being ingested: wait, so one round covers a whole batch of uploads instead of
            # starting on the first log's samples and immediately needing another.
            return RoundDecision(False, f"{new} new samples, waiting for ingestion to finish", new, since, until)
        if new >= self._settings.min_new_samples:
            return RoundDecision(
                True, f"{new} new samples (threshold {self._settings.min_new_samples})", new, since, until
            )
        started = last.created_at if last is not None and last.created_at is not None else None
        waited_min = (now - started).total_seconds() / 60 if started is not None else None
        if waited_min is not None and waited_min >= self._settings.max_wait_minutes:
            return RoundDecision(
                True, f"{new} new samples and {waited_min:.0f} min since the last round", new, since, until
            )
        return RoundDecision(
            False, f"{new} new samples, waiting for {self._settings.min_new_samples}", new, since, until
        )

    def tick(self) -> Job | None:
        """Run the policy once; returns the round's first job when one was started."""
        if not self._settings.enabled:
            return None
        decision = self.decide()
        self.last_decision = decision
        if not decision.start:
            return None
        return self.start_round(decision.since_seq, decision.until_seq, reason=decision.reason)

    def start_round(self, since_seq: int, until_seq: int, reason: str) -> Job:
        last = self.last_round()
        number = int(last.payload.get("round", 0)) + 1 if last is not None else 1
        payload: dict[str, Any] = {"round": number, "since_seq": since_seq, "until_seq": until_seq, "reason": reason}
        job = self._queue.enqueue(
            "pseudo-gt", payload, unique_on="round", unique_among=("queued", "running", "done", "failed")
        )
        log.info("round %d started: %s (job %d)", number, reason, job.id)
        return job

    def trigger(self, reason: str = "manual trigger") -> Job:
        """Start a round now if any new data exists since the last one (else one over the newest data anyway)."""
        last = self.last_round()
        if last is not None and self.round_running():
            return last  # one round at a time: a trigger during a round is that round
        since = int(last.payload.get("until_seq", BEFORE_FIRST_SEQ)) if last is not None else BEFORE_FIRST_SEQ
        until = newest_seq(self._factory)
        return self.start_round(since, until, reason=reason)
