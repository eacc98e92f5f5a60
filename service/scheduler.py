"""The continual-learning policy: when to start a training round, and what a round covers.

A round is a chain of three jobs sharing a ``round`` number in their payload:

1. ``pseudo-gt``: fine-tune the stage-1 models on a replay mix, then regenerate stale ``x_star``;
2. ``fine-tune``: fine-tune the HVAE from the promoted checkpoint on a replay mix of the round's new samples and
   the whole buffer (the replay that prevents forgetting);
3. ``evaluate``: score the candidate, the current and the best promoted model on the fixed validation states;
   promote the candidate when it is not worse than the best beyond the promotion margin, else reject it.

With no new data the policy keeps training in *idle rounds* (``scheduler.idle_training``): a ``fine-tune`` from the
promoted model on replay from the whole buffer, then the same ``evaluate`` (stage 1 is left as it is: nothing new
to fit). They go on while the best promoted model gains ``plateau_min_gain`` IoU points over ``plateau_rounds``
idle rounds, then wait for new data; the next data round restarts the count.

Each job enqueues the next when it finishes, so a round survives worker restarts job by job. The new data of a
round are the training samples whose insertion ``seq`` lies in ``(since_seq, until_seq]``; the next round starts
where the last one (successful or not) ended, so no sample is counted as "new" twice.
"""

from __future__ import annotations

import datetime as dt
import logging
from collections.abc import Sequence
from dataclasses import dataclass

from sqlalchemy.orm import Session, sessionmaker

from replay.queries import BEFORE_FIRST_SEQ, count_new, count_samples, newest_seq
from service.job_payloads import FineTunePayload, PseudoGtPayload, RoundPayload, WhereNextPayload
from service.jobs import Job, JobKind, JobQueue
from service.registry import WORLD_MODEL, ModelRegistry
from service.settings import SchedulerSettings

log = logging.getLogger(__name__)

ROUND_KINDS = (JobKind.PSEUDO_GT, JobKind.FINE_TUNE, JobKind.EVALUATE)
LIVE = ("queued", "running")


@dataclass(frozen=True)
class RoundDecision:
    """What the policy saw and decided on one tick (logged, and shown by ``GET /v1/training``)."""

    start: bool
    reason: str
    new_samples: int
    since_seq: int
    until_seq: int
    idle: bool = False


@dataclass(frozen=True)
class IdleVerdict:
    """Whether another idle round (no new data) is worth training, and why (shown by ``GET /v1/training``)."""

    train: bool
    reason: str


def idle_verdict(gains: Sequence[float], plateau_rounds: int, min_gain_points: float) -> IdleVerdict:
    """Decide on the next idle round from the gains of the idle rounds since the last data round, oldest first.

    A round's gain is how many IoU points the best promoted model rose in it (0 for a rejected candidate or a
    round that failed), so the sum over a window is the best model's rise over it. Idle rounds go on while the
    last ``plateau_rounds`` of them raised it by at least ``min_gain_points``; fewer rounds than that always go on.
    """
    done = len(gains)
    if done < plateau_rounds:
        return IdleVerdict(True, f"idle round {done + 1}: improving ({done} of {plateau_rounds} rounds before a check)")
    window = float(sum(gains[-plateau_rounds:]))
    if window < min_gain_points:
        return IdleVerdict(
            False,
            f"plateau: {window:+.1f} IoU over the last {plateau_rounds} rounds (needs {min_gain_points:+.1f}); "
            "waiting for new data",
        )
    return IdleVerdict(
        True, f"idle round {done + 1}: improving ({window:+.1f} IoU over the last {plateau_rounds} rounds)"
    )


class ContinualPolicy:
    """Decides, on every worker tick, whether to start the next round; at most one round runs at a time."""

    def __init__(self, factory: sessionmaker[Session], queue: JobQueue, settings: SchedulerSettings) -> None:
        self._factory = factory
        self._queue = queue
        self._registry = ModelRegistry(factory)
        self._settings = settings
        self.last_decision: RoundDecision | None = None

    def last_round(self) -> Job | None:
        """The opening job of the newest round, whatever its status: ``pseudo-gt`` for a data round,
        ``fine-tune`` for an idle one (both carry the round number)."""
        openers = [
            (job, number)
            for kind in (JobKind.PSEUDO_GT, JobKind.FINE_TUNE)
            for job in self._queue.recent(kind=kind, limit=20)
            if (number := _round_of(job)) is not None
        ]
        if not openers:
            return None
        newest = max(number for _, number in openers)
        return min((job for job, number in openers if number == newest), key=lambda job: job.id)

    def idle_gains(self, limit: int = 200) -> list[float]:
        """The gains (IoU points of the best promoted model) of the idle rounds since the last data round, oldest
        first; a round whose evaluation did not finish counts 0, so failing rounds also reach a plateau."""
        rounds: dict[int, tuple[bool, float]] = {}
        for kind in ROUND_KINDS:
            for job in self._queue.recent(kind=kind, limit=limit):
                payload = RoundPayload.model_validate(job.payload)
                if payload.round is None:
                    continue
                number = payload.round
                idle, gain = rounds.get(number, (False, 0.0))
                idle = idle or payload.idle
                if kind == JobKind.EVALUATE and job.status == "done":
                    gain = float(job.result.get("best_gain") or 0.0)
                rounds[number] = (idle, gain)
        gains: list[float] = []
        for number in sorted(rounds, reverse=True):
            idle, gain = rounds[number]
            if not idle:
                break
            gains.append(gain)
        return gains[::-1]

    def _idle(self, waiting: RoundDecision, last: Job | None) -> RoundDecision:
        """An idle round instead of ``waiting`` (no data round due), when one is worth training."""
        if last is None or self._live((JobKind.INGEST,)):
            return waiting
        if not self._has_model() or self._count_val() == 0:
            needs = "a promoted model" if not self._has_model() else "validation states to measure progress"
            return RoundDecision(False, f"{waiting.reason}; idle training needs {needs}", *_counts(waiting))
        verdict: IdleVerdict = idle_verdict(
            self.idle_gains(), self._settings.plateau_rounds, self._settings.plateau_min_gain
        )
        if not verdict.train:
            detail = "" if waiting.new_samples == 0 else f" ({waiting.reason})"
            return RoundDecision(False, verdict.reason + detail, *_counts(waiting))
        # The round's data window stays where the last round ended, so samples arriving meanwhile stay "new".
        seq = _until_seq(last, waiting.since_seq)
        return RoundDecision(True, verdict.reason, waiting.new_samples, seq, seq, idle=True)

    def _has_model(self) -> bool:
        return self._registry.current(WORLD_MODEL) is not None

    def _count_val(self) -> int:
        return count_samples(self._factory, "val")

    def _live(self, kinds: tuple[str, ...]) -> int:
        return self._queue.count(kinds, LIVE)

    def round_running(self) -> bool:
        return self._live(ROUND_KINDS) > 0

    def decide(self, now: dt.datetime | None = None) -> RoundDecision:
        """The next step: a data round when enough new samples arrived, else an idle round while they improve
        the model (``idle_training``), else wait; ``reason`` says which and why."""
        decision = self._decide_data(now)
        if decision.start or not self._settings.idle_training or self.round_running():
            return decision
        return self._idle(decision, self.last_round())

    def _decide_data(self, now: dt.datetime | None = None) -> RoundDecision:
        now = now or dt.datetime.now(dt.UTC)
        last = self.last_round()
        since = _until_seq(last, BEFORE_FIRST_SEQ)
        until = newest_seq(self._factory)
        new = count_new(self._factory, since, until)
        if self.round_running():
            return RoundDecision(False, "a round is running", new, since, until)
        if new == 0:
            return RoundDecision(False, "no new samples", new, since, until)
        if self._live((JobKind.INGEST,)):
            # Logs still being ingested: wait, so one round covers a whole batch of uploads instead of
            # starting on the first log's samples and immediately needing another.
            return RoundDecision(False, f"{new} new samples, waiting for ingestion to finish", new, since, until)
        if new >= self._settings.min_new_samples:
            return RoundDecision(
                True, f"{new} new samples (threshold {self._settings.min_new_samples})", new, since, until
            )
        # The wait counts from the last data round: idle rounds in between do not postpone new data.
        data_round = next(
            (j for j in self._queue.recent(kind=JobKind.PSEUDO_GT, limit=20) if _round_of(j) is not None), None
        )
        started = data_round.created_at if data_round is not None else None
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
        if self.last_decision is None or decision.reason != self.last_decision.reason:
            log.info("continual learning: %s", decision.reason)
        self.last_decision = decision
        if not decision.start:
            return None
        return self.start_round(decision.since_seq, decision.until_seq, reason=decision.reason, idle=decision.idle)

    def start_round(self, since_seq: int, until_seq: int, reason: str, idle: bool = False) -> Job:
        """Queue a round's first job: ``pseudo-gt`` for a data round, ``fine-tune`` for an idle one."""
        last = self.last_round()
        number = (_round_of(last) or 0) + 1 if last is not None else 1
        opener = FineTunePayload if idle else PseudoGtPayload
        payload = opener(round=number, since_seq=since_seq, until_seq=until_seq, reason=reason, idle=idle)
        job = self._queue.enqueue(
            JobKind.FINE_TUNE if idle else JobKind.PSEUDO_GT,
            payload.dump(),
            unique_on="round",
            unique_among=("queued", "running", "done", "failed"),
        )
        log.info("round %d started: %s (job %d)", number, reason, job.id)
        return job

    def trigger(self, reason: str = "manual trigger") -> Job:
        """Start a round now if any new data exists since the last one (else one over the newest data anyway)."""
        last = self.last_round()
        if last is not None and self.round_running():
            return last  # one round at a time: a trigger during a round is that round
        since = _until_seq(last, BEFORE_FIRST_SEQ)
        until = newest_seq(self._factory)
        return self.start_round(since, until, reason=reason)


def queue_where_next(queue: JobQueue, version: str) -> Job:
    """After a promotion: queue the map of what ``version`` does not know (once per version), outside any round,
    so the next round never waits for it."""
    return queue.enqueue(JobKind.WHERE_NEXT, WhereNextPayload(version=version).dump(), unique_on="version")


def _round_of(job: Job) -> int | None:
    """The round number a job carries, None for a job outside any round (queued by hand)."""
    return RoundPayload.model_validate(job.payload).round


def _until_seq(job: Job | None, default: int) -> int:
    """Where a round's data window ended (``default`` when there was no round or it named no end)."""
    until = RoundPayload.model_validate(job.payload).until_seq if job is not None else None
    return until if until is not None else default


def _counts(decision: RoundDecision) -> tuple[int, int, int]:
    return decision.new_samples, decision.since_seq, decision.until_seq
