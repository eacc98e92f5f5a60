"""Continual-learning state from the database (the jobs of each round, the registry) and a manual trigger."""

from __future__ import annotations

import asyncio
import dataclasses
import datetime as dt
from typing import Any

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from api.deps import ApiKeyDep, Services, ServicesDep
from api.problems import problem_responses
from api.schemas import PolicyDecision, TrainingJob, TrainingState, TrainingTriggered
from service.job_payloads import JobProgress, RoundPayload
from service.jobs import Job, JobKind
from service.registry import WORLD_MODEL
from service.scheduler import ROUND_KINDS, ContinualPolicy

router = APIRouter(tags=["training"])

_HISTORY = 10


def _job_out(job: Job, last_evaluation: dict[str, Any] | None) -> TrainingJob:
    progress = JobProgress.model_validate(job.progress)
    payload = RoundPayload.model_validate(job.payload)
    # The job's own fields by name (kind, status, error, worker, times, result), then what its progress and
    # payload say.
    return TrainingJob.model_validate(
        {
            **dataclasses.asdict(job),
            "job_id": job.id,
            "stage": progress.stage,
            "reason": payload.reason,
            "round": progress.round if "round" in job.progress else _non_negative(payload.round),
            "step": progress.step,
            "steps": progress.steps if "steps" in job.progress else _non_negative(job.payload.get("steps")),
            "losses": progress.losses,
            "eta_s": progress.eta_s,
            "last_evaluation": last_evaluation,
        }
    )


def _non_negative(value: Any) -> int | None:
    """A payload's count as the progress model reads counts (an absent or negative one is None)."""
    return JobProgress.model_validate({"step": value}).step


@router.get("/v1/training", summary="Continual-learning state and recent rounds", response_model=TrainingState)
def training_state(services: ServicesDep) -> TrainingState:
    jobs = services.jobs
    rounds = [job for kind in ROUND_KINDS for job in jobs.recent(kind=kind, limit=_HISTORY)]
    history = sorted(rounds, key=lambda job: job.id, reverse=True)[:_HISTORY]
    evaluations = jobs.recent(kind=JobKind.EVALUATE, status="done", limit=1)
    last_evaluation = evaluations[0].result if evaluations else None
    running = [job for job in history if job.status == "running"]
    queued = sorted(
        (job for kind in ROUND_KINDS for job in jobs.recent(kind=kind, status="queued", limit=1000)),
        key=lambda job: job.id,
    )
    active = running[0] if running else (queued[0] if queued else None)
    current = services.registry.current(WORLD_MODEL)
    policy = None
    if services.settings.scheduler.enabled:
        # The same decision the worker's next tick takes (read-only here): why the next round starts or waits.
        decision = ContinualPolicy(services.factory, jobs, services.settings.scheduler).decide()
        policy = PolicyDecision(
            start=decision.start, idle=decision.idle, reason=decision.reason, new_samples=max(0, decision.new_samples)
        )
    # Workers heartbeat only while they hold a job: the newest beat of any running job says one is alive.
    beats = [job.heartbeat_at for job in jobs.recent(status="running", limit=50) if job.heartbeat_at is not None]
    heartbeat = max(beats) if beats else None
    return TrainingState(
        heartbeat_at=heartbeat,
        heartbeat_age_s=max(0.0, (dt.datetime.now(dt.UTC) - heartbeat).total_seconds()) if heartbeat else None,
        state="running" if running else ("queued" if queued else "idle"),
        current_model=current.version if current is not None else None,
        active=_job_out(active, last_evaluation) if active is not None else None,
        history=[_job_out(job, last_evaluation) for job in history],
        queued=len(queued),
        policy=policy,
    )


def _trigger(services: Services) -> tuple[Job, bool]:
    policy = ContinualPolicy(services.factory, services.jobs, services.settings.scheduler)
    before = policy.last_round()
    job = policy.trigger(reason="manual")
    return job, before is None or job.id != before.id


@router.post(
    "/v1/training/trigger",
    status_code=202,
    summary="Start a continual-learning round now (one round at a time)",
    response_model=TrainingTriggered,
    responses={200: {"description": "a round was already under way: that one"}, **problem_responses(401)},
    dependencies=[ApiKeyDep],
)
async def trigger_training(services: ServicesDep) -> JSONResponse:
    job, created = await asyncio.to_thread(_trigger, services)
    body = TrainingTriggered(job_id=job.id, status=job.status)
    return JSONResponse(body.model_dump(), status_code=202 if created else 200)
