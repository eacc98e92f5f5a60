"""What each job kind does. A handler gets a :class:`service.worker.JobContext`, does its work resumably, reports
progress (which also checks that the worker still holds the job) and returns the job's JSON result.

Resumability is what makes a SIGKILL harmless: ingestion skips the frames a log already has in the buffer, training
resumes from the newest checkpoint in the job's own run folder (keyed by the job id, which a re-claim keeps), and a
model version is registered only after its checkpoint folder is complete, so no half-written version is ever visible.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

from replay.queries import BEFORE_FIRST_SEQ, new_sample_ids, newest_seq
from service.continual import (
    ReplayMixSource,
    gate_metrics,
    primary_metric,
    promotion_gate,
    score_buffer_states,
    validation_ids,
)
from service.errors import NonFiniteSamplesError, NotFoundError
from service.job_payloads import (
    EvaluatePayload,
    FineTunePayload,
    IngestPayload,
    JobProgress,
    PseudoGtPayload,
    RoadLabellerPayload,
    WhereNextPayload,
)
from service.jobs import JobKind
from service.registry import PSEUDO_GT, WORLD_MODEL, CorruptModelError, ModelVersion
from service.retention import apply_retention, best_promoted
from service.runtime import Runtime
from service.scheduler import queue_where_next
from service.uploads import CorruptUploadError, fetch_upload, quarantine_local_upload
from service.worker import Handler, JobContext, JobYieldedError
from storage import StorageError
from worldmodel.metrics import EvalTable, sample_counts_up_to

log = logging.getLogger(__name__)

EVAL_CHUNK = 16  # validation states loaded from the buffer at a time


def _eta(step: int, steps: int, steps_per_s: float) -> float | None:
    return round((steps - step) / steps_per_s, 1) if steps_per_s > 0 else None


def handle_ingest(ctx: JobContext, rt: Runtime) -> dict[str, Any]:
    """Ingest one stored log into the buffer (payload: ``log_id``, ``path``, optional ``topic``, ``pose_topic``)."""
    from service.ingestion import ingest_into_buffer

    payload = IngestPayload.model_validate(ctx.job.payload)
    path = Path(payload.path)
    if payload.object_key is not None and rt.uploads is not None and payload.sha256 is not None:
        # Accepted by a replica on any host: fetched from the bucket into this host's upload folder (scratch).
        try:
            path = fetch_upload(
                rt.uploads, payload.object_key, rt.settings.upload_dir / payload.object_key, payload.sha256
            )
        except CorruptUploadError as exc:  # quarantined in the bucket
            _failed_upload(rt, payload.log_id, exc)
    if not path.is_file():
        raise NotFoundError(f"log file {path} of job {ctx.job.id} is missing")
    started = time.monotonic()
    # A re-claimed job re-reads the frames its earlier attempt covered: its progress must not fall back below them
    # (ingest_into_buffer already floors at what that attempt committed; this floors at what it reported).
    before = ctx.job.progress.get("frames") if ctx.job.attempts > 1 else None
    floor = before if isinstance(before, int) else 0

    def on_progress(frames: int, total: int | None) -> None:
        frames = max(frames, floor)
        elapsed = time.monotonic() - started
        eta = round(elapsed * (total - frames) / frames, 1) if total and frames else None
        progress = JobProgress(
            stage="ingest", frames=frames, frames_total=total, elapsed_s=round(elapsed, 1), eta_s=eta
        )
        ctx.report(**progress.dump())

    from service.road_labeller import promoted_labeller

    try:
        report = ingest_into_buffer(
            path,
            rt.buffer,
            rt.settings,
            topic=payload.topic,
            pose_topic=payload.pose_topic,
            on_progress=on_progress,
            road_labeller=promoted_labeller(rt.registry, rt.settings),
            expected_sha256=payload.sha256,
        )
    except CorruptUploadError as exc:  # this host's copy: quarantined when it is the upload folder's
        if path.parent.resolve() == rt.settings.upload_dir.resolve():
            where = quarantine_local_upload(path, rt.settings.upload_dir, str(payload.sha256), str(exc))
            exc = CorruptUploadError(f"{exc}: quarantined as {where}; upload the log again")
        _failed_upload(rt, payload.log_id, exc)
    return report.model_dump(mode="json")


def _failed_upload(rt: Runtime, log_id: int, exc: CorruptUploadError) -> NoReturn:
    """Fail an ingestion for good: bytes that fail their sha256 fail every attempt. The log says why (the logs
    API shows it)."""
    rt.buffer.update_log(log_id, status="failed", error=f"{type(exc).__name__}: {exc}")
    raise exc


# Progress key of a pseudo-GT job: the stage-1 summary once trained (kept across a yield or a re-claim).
STAGE1_DONE = "stage1_done"


def handle_pseudo_gt(ctx: JobContext, rt: Runtime) -> dict[str, Any]:
    """Round step 1: fine-tune stage 1 on the buffer, regenerate stale x_star, then queue the HVAE fine-tune."""
    from service.pseudo_gt import regenerate, train_stage1
    from service.training import TrainRequest

    payload = PseudoGtPayload.model_validate(ctx.job.payload)
    sched = rt.settings.scheduler
    ctx.report(**JobProgress(stage="pseudo-gt: training stage 1", round=payload.round).dump())

    def reporter(step_name: str) -> Any:
        def on_progress(progress: Any) -> None:
            values = progress if isinstance(progress, dict) else getattr(progress, "__dict__", {})
            detail = values.get("stage")
            stage = f"pseudo-gt: {step_name}" + (f" ({detail})" if detail else "")
            ctx.report(
                **JobProgress.model_validate({**_jsonable(values), "stage": stage, "round": payload.round}).dump()
            )

        return on_progress

    # Stage 1 trained (and promoted) by an earlier piece of this job that then gave way to an upload, or died
    # while regenerating: that version is this round's; training it again would only cost time.
    trained = ctx.job.progress.get(STAGE1_DONE)
    if not isinstance(trained, dict):
        # First attempt: fine-tune from the promoted stage-1 version (fresh on the first round). A re-claimed job
        # (its worker died) continues the newest stage-1 checkpoint, which is this round's own partial one.
        resume = ctx.job.attempts > 1
        current = rt.registry.current(PSEUDO_GT)
        init_from = current.version if current is not None and not resume else None
        request = TrainRequest(steps=sched.stage1_steps_per_round, resume=resume, init_from=init_from)
        report_training = reporter("training stage 1")

        def training_progress(progress: Any) -> None:
            report_training(progress)
            # Its checkpoint cannot be resumed mid-phase (the step counters run on from the last round's), so
            # the training starts over after a yield: it gives way once, as the evaluation does.
            if ctx.should_yield_once():
                raise JobYieldedError("stage-1 training gave way to queued ingestion (it starts over next time)")

        trained = train_stage1(rt, request, on_progress=training_progress)
    ctx.report(**{STAGE1_DONE: trained})  # each piece's progress starts empty: carried on to the next one
    # Regeneration rewrites every stale x_star, the whole buffer after a new stage 1: it gives way to a queued
    # upload between batches and resumes where it stopped (stale mode skips what is done).
    regenerated = regenerate(
        rt, mode="stale", on_progress=reporter("regenerating x_star"), should_stop=ctx.should_yield
    )
    if regenerated.get("stopped"):
        done = regenerated["processed"]
        raise JobYieldedError(f"x_star regeneration gave way to queued ingestion after {done} samples")
    follow = rt.queue.enqueue(JobKind.FINE_TUNE, FineTunePayload(**payload.round_fields()).dump(), unique_on="round")
    return {"stage1": trained, "regenerated": regenerated, "next_job": follow.id}


def _jsonable(values: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in values.items() if isinstance(v, str | int | float | bool) or v is None}


def handle_fine_tune(ctx: JobContext, rt: Runtime) -> dict[str, Any]:
    """Round step 2: fine-tune the HVAE from the promoted checkpoint on the replay mix; register the candidate
    (through :func:`service.training.train_and_register`, the path ``pwm train`` takes too); the round's evaluate
    job, queued next, decides on its promotion."""
    from service.training import augmentation, build_train_config, train_and_register, world_model_root

    settings, sched, wm = rt.settings, rt.settings.scheduler, rt.settings.worldmodel
    payload = FineTunePayload.model_validate(ctx.job.payload)
    round_no = payload.round or 0
    since = payload.since_seq if payload.since_seq is not None else BEFORE_FIRST_SEQ
    until = payload.until_seq if payload.until_seq is not None else newest_seq(rt.factory)
    parent = rt.registry.current(WORLD_MODEL)
    steps = sched.steps_per_round if parent is not None else sched.bootstrap_steps
    new_ids = new_sample_ids(rt.factory, since, until)
    source = ReplayMixSource(
        rt.buffer,
        new_ids,
        new_fraction=sched.new_fraction,
        strategy=sched.strategy,
        seed=wm.seed + ctx.job.id,
        augment=augmentation(settings),
        beta_start=sched.priority_beta_start,
        anneal_steps=steps,
        source_weights=wm.label_source_weights,
    )
    # The settings' recipe, with the parent's preset so its weights fit; the buffer must hold the recipe's geometry.
    config = build_train_config(
        settings,
        steps=steps,
        seed=wm.seed + round_no,
        checkpoint_every=sched.checkpoint_every,
        preset=parent.preset if parent is not None else None,
    )
    run_dir = world_model_root(settings) / "rounds" / f"round-{round_no:04d}-job-{ctx.job.id}"
    ctx.report(**JobProgress(stage="fine-tune", round=round_no, step=0, steps=steps, new_samples=len(new_ids)).dump())

    def on_progress(p: Any) -> None:
        progress = JobProgress(
            stage="fine-tune",
            round=round_no,
            step=p.step,
            steps=p.steps,
            losses={
                "total": round(p.loss, 5),
                "nll": round(p.nll, 5),
                "kl_prior": round(p.kl_prior, 5),
                "kl_match": round(p.kl_match, 5),
            },
            steps_per_s=round(p.steps_per_s, 3),
            eta_s=_eta(p.step, p.steps, p.steps_per_s),
        )
        ctx.report(**progress.dump())

    round_metrics = {"new_samples": len(new_ids), "new_fraction": sched.new_fraction, "round": round_no}
    trained = train_and_register(
        rt,
        source,
        config,
        run_dir,
        resume=True,  # a re-claimed job continues from its own last checkpoint
        init_from=Path(parent.path) if parent is not None else None,
        parent=parent.version if parent is not None else None,
        on_progress=on_progress,
        train_metrics=round_metrics,
        # An upload waiting for this worker: checkpoint now, give the job back, resume here after the ingestion.
        should_stop=ctx.should_yield,
        # Never served unscored, not even as the first model: the evaluate job promotes it once it has a score.
        auto_promote=False,
    )
    result = trained.result
    if result.step < steps:
        raise JobYieldedError(f"fine-tune stopped at step {result.step} of {steps} for queued ingestion")
    if trained.published is None or result.version is None:
        raise RuntimeError(f"training in {run_dir} produced no checkpoint")
    evaluate = EvaluatePayload(**payload.round_fields(), version=result.version)
    follow = rt.queue.enqueue(JobKind.EVALUATE, evaluate.dump(), unique_on="version")
    return {
        "version": result.version,
        "train": trained.metrics,
        "steps_run": result.steps_run,  # below the run's steps when it resumed (after a yield or a crash)
        "next_job": follow.id,
        "path": str(trained.published),
    }


def handle_evaluate(ctx: JobContext, rt: Runtime) -> dict[str, Any]:
    """Round step 3: score the candidate, the current model and the best promoted model on the fixed validation
    states (identical noise); promote the candidate unless it is worse than the best beyond the margin."""
    from service.evaluation import label_sources_warning

    sched = rt.settings.scheduler
    payload = EvaluatePayload.model_validate(ctx.job.payload)
    version = payload.version
    try:
        candidate = rt.registry.get(version, WORLD_MODEL)
    except CorruptModelError as exc:  # this host downloaded it: its stored copy is corrupt, and now quarantined
        log.info("round %s: %s quarantined (%s)", payload.round, version, exc)
        return {"version": version, "outcome": "quarantined", "reason": str(exc), "idle": payload.idle}
    # Which version only: the references are fetched one by one below, and a corrupt one is skipped.
    current = rt.registry.current(WORLD_MODEL, local=False)
    val = validation_ids(rt.buffer.ids(split="val"), sched.eval_max_states)
    n = sched.eval_samples
    ctx.report(**JobProgress(stage="evaluate", version=version, states=len(val)).dump())
    if not val:
        # Nothing to score on: a model is never promoted without a validation score. The buffer's next log after
        # the first training one joins the validation split while it has none (replay.logs), so this lasts only
        # while the buffer holds a single usable log, or its validation logs hold no states yet.
        gate = _Gate(promote=False, reason="no validation states to score the candidate on; not promoted")
    else:
        gate = _run_gate(ctx, rt, candidate, current, val, n)
    best_before = primary_metric(gate.scored[gate.best]) if gate.best else None
    best_after = best_before
    cand_primary = primary_metric(gate.candidate)
    if gate.promote and cand_primary is not None and (best_before is None or cand_primary > best_before):
        best_after = cand_primary
    current_gate = gate.scored.get(current.version) if current else None
    best_entry = {"version": gate.best, "gate": gate.scored.get(gate.best) if gate.best else None}
    evaluation = {
        "states": len(val),
        "n_samples": n,
        "gate": gate.candidate,
        "current": {"version": current.version if current else None, "gate": current_gate},
        "best": best_entry,
        "table": gate.table,
        "baseline": gate.baseline,
        "label_sources": gate.label_sources,
        "label_warning": label_sources_warning(gate.label_sources),
        "decision": "promote" if gate.promote else "reject",
        "reason": gate.reason,
        "round": payload.round,
        "idle": payload.idle,
        # How far this round raised the best promoted model (IoU points): what the idle-training plateau sums.
        "best_before": best_before,
        "best_after": best_after,
        "best_gain": round(best_after - best_before, 4) if best_after is not None and best_before is not None else 0.0,
    }
    rt.registry.update_metrics(version, {**candidate.metrics, "eval": evaluation}, WORLD_MODEL)
    outcome, reason = _act_on_gate(rt, version, current, evaluation)
    log.info("round %s: %s %s (%s)", payload.round, version, outcome, reason)
    _retain(rt)
    return {
        "version": version,
        "outcome": outcome,
        "reason": reason,
        "gate": gate.candidate,
        "current_gate": current_gate,
        "best": best_entry,
        "idle": evaluation["idle"],
        "best_gain": evaluation["best_gain"],
    }


@dataclasses.dataclass
class _Gate:
    """What the promotion gate saw and decided: the candidate's metrics and table, the nearest-observed-cell
    baseline and label sources of the states, each reference version's metrics, the best of them."""

    promote: bool
    reason: str
    candidate: dict[str, Any] = dataclasses.field(default_factory=dict)
    table: dict[str, Any] = dataclasses.field(default_factory=dict)
    baseline: dict[str, Any] = dataclasses.field(default_factory=dict)
    label_sources: dict[str, int] = dataclasses.field(default_factory=dict)
    scored: dict[str, dict[str, float | None]] = dataclasses.field(
        default_factory=dict
    )  # reference version -> gate metrics
    best: str | None = None


def _run_gate(ctx: JobContext, rt: Runtime, candidate: ModelVersion, current: Any, val: list[int], n: int) -> _Gate:
    """Score the candidate and the reference versions on the validation states ``val`` (identical noise) and
    decide; a candidate that samples non-finite values is rejected, a reference that does is skipped."""
    from service.evaluation import score_baselines
    from worldmodel.model import WorldModel

    device = rt.settings.worldmodel.device
    try:
        cand_eval = _evaluate_ids(ctx, rt, WorldModel.load(candidate.path, device=device), val, n, "candidate")
    except NonFiniteSamplesError as exc:
        return _Gate(promote=False, reason=f"not promoted: {exc}")
    gate = _Gate(promote=False, reason="", candidate=gate_metrics(cand_eval, n), table=cand_eval.as_dict())
    # The nearest-observed-cell fill of the same states (cheap: no model), so a score can be read against copying
    # what was seen; and what labelled those states, since a score against pwm's own labels can mislead.
    scored_baselines = score_baselines(rt.buffer, val, cand_eval.ns)
    gate.baseline = {name: gate_metrics(t, n) for name, t in scored_baselines.tables.items()}
    gate.label_sources = scored_baselines.label_sources
    for ref in _references(rt, current, exclude=candidate.version):
        try:
            ref = rt.registry.local(ref)
            table = _evaluate_ids(ctx, rt, WorldModel.load(ref.path, device=device), val, n, ref.version)
        except (CorruptModelError, NonFiniteSamplesError) as exc:  # the candidate is compared with the others
            log.warning("evaluate %s: reference %s skipped: %s", candidate.version, ref.version, exc)
            continue
        gate.scored[ref.version] = gate_metrics(table, n)
        # Kept with the reference, so the next evaluation picks the best by a recent score on these states.
        rt.registry.update_metrics(ref.version, {"latest_gate": {**gate.scored[ref.version], "states": len(val)}})
    if gate.scored:
        gate.best = max(gate.scored, key=lambda v: _or_minus_inf(primary_metric(gate.scored[v])))
    best_gate = gate.scored[gate.best] if gate.best else None
    decision = promotion_gate(gate.candidate, best_gate, rt.settings.scheduler.promotion_margin * 100.0)
    gate.promote, gate.reason = decision.promote, decision.reason + (f" ({gate.best})" if gate.best else "")
    return gate


def _act_on_gate(rt: Runtime, version: str, current: Any, evaluation: dict[str, Any]) -> tuple[str, str]:
    """Promote or reject ``version`` as ``evaluation`` decided; the outcome and its reason."""
    reason = str(evaluation["reason"])
    if current is not None and current.version == version:
        return "already current", reason
    if evaluation["decision"] != "promote":
        rt.registry.reject(version, WORLD_MODEL, reason=reason)
        return "rejected", reason
    try:
        # Checks the stored copy every other host downloads, not the one this host scored.
        rt.registry.promote(version, WORLD_MODEL)
    except CorruptModelError as exc:
        rt.registry.update_metrics(version, {"eval": {**evaluation, "decision": "quarantine", "reason": str(exc)}})
        return "quarantined", str(exc)
    if rt.settings.where_next.enabled:
        queue_where_next(rt.queue, version)
    return "promoted", reason


def _retain(rt: Runtime) -> None:
    """The round is decided: its fine-tune's run folder and versions past the retention policy can go. A failure
    here (a full or read-only disk, an unreachable store) leaves them for the next round, never fails this job."""
    try:
        apply_retention(rt)
    except (OSError, StorageError) as exc:
        log.warning("retention sweep skipped: %s", exc)


def _or_minus_inf(value: float | None) -> float:
    return value if value is not None else float("-inf")


def _references(rt: Runtime, current: ModelVersion | None, exclude: str) -> list[ModelVersion]:
    """What a candidate is compared with: the current model and the best model ever promoted (by its most recent
    score), re-scored on today's validation states so all three numbers are comparable."""
    refs = [current] if current is not None and current.version != exclude else []
    best = best_promoted(rt.registry.list(WORLD_MODEL), exclude=exclude)
    if best is not None and all(best.version != r.version for r in refs):
        refs.append(best)
    return refs


def _evaluate_ids(ctx: JobContext, rt: Runtime, model: Any, ids: list[int], n: int, which: str) -> EvalTable:
    """Table 3 over the validation states; seeded per state, so candidate and current see identical noise."""

    def progress(done: int, total: int) -> None:
        ctx.report(**JobProgress(stage="evaluate", which=which, done=done, states=total).dump())
        # Scoring keeps no partial state, so it gives way once: an attempt after a yield runs to the end, or a
        # fleet that uploads more often than an evaluation takes would keep every candidate from its gate.
        if ctx.should_yield_once():
            raise JobYieldedError(f"evaluation gave way to queued ingestion after {done} of {total} states")

    return score_buffer_states(
        model, rt.buffer, ids, n, sample_counts_up_to(n), on_progress=progress, chunk=EVAL_CHUNK
    ).table


# Progress key of a road-labeller job: the training's summary once done (kept across a yield or a re-claim).
LABELLER_DONE = "labeller_done"


def handle_road_labeller(ctx: JobContext, rt: Runtime) -> dict[str, Any]:
    """Train, gate and maybe promote a road-labeller version on the labelled logs, then re-label the samples an
    older labeller or the geometric fallback labelled (payload ``relabel_only``: skip the training).

    Gives way to an upload waiting for this worker: once while it collects and trains (what it collected is not
    kept, so a second yield could starve it; seen in ``make run``: an upload waited 1 min 42 s for the training),
    and between the re-labelled logs every time (a log done stays done); a piece after a yield skips the training
    it finished."""
    from service.road_labeller import relabel_buffer, train_road_labeller

    trained = ctx.job.progress.get(LABELLER_DONE)
    if not isinstance(trained, dict):
        trained = {}
        if not RoadLabellerPayload.model_validate(ctx.job.payload).relabel_only:

            def on_progress(stage: str, done: int, total: int) -> None:
                ctx.report(**JobProgress(stage=f"road labeller: {stage}", step=done, steps=total).dump())
                if ctx.should_yield_once():
                    raise JobYieldedError(f"road labeller gave way to queued ingestion at {stage} {done} of {total}")

            trained = train_road_labeller(rt, on_progress=on_progress)
        ctx.report(**{LABELLER_DONE: trained})  # each piece's progress starts empty: carried on to the next one

    def on_relabel(done: int, total: int) -> None:
        ctx.report(**JobProgress(stage="road labeller: re-label", logs_done=done, logs_total=total).dump())

    relabelled = relabel_buffer(rt, on_progress=on_relabel, should_stop=ctx.should_yield)
    if relabelled.get("stopped"):
        raise JobYieldedError(f"re-labelling gave way to queued ingestion after {relabelled['logs']} logs")
    return {**trained, "relabelled": relabelled}  # plain JSON values all the way down


def handle_where_next(ctx: JobContext, rt: Runtime) -> dict[str, Any]:
    """After a promotion: map what the promoted model does not know over the buffer (``service.where_next``).
    A version no longer promoted when the job runs is skipped: the newer promotion queued its own map."""
    from service.where_next import compute_map
    from worldmodel.model import WorldModel

    version = WhereNextPayload.model_validate(ctx.job.payload).version
    current = rt.registry.current(WORLD_MODEL)
    if current is None or current.version != version:
        return {"version": version, "skipped": "no longer the promoted model"}

    def progress(done: int, total: int) -> None:
        ctx.report(**JobProgress(stage="where-next", version=version, states_done=done, states_total=total).dump())
        # Keeps no partial state, so it gives way to an upload once, as the evaluation does.
        if ctx.should_yield_once():
            raise JobYieldedError(f"where-next map gave way to queued ingestion after {done} of {total} states")

    model = WorldModel.load(current.path, device=rt.settings.worldmodel.device)
    summary = compute_map(rt.settings, rt.factory, rt.buffer, model, version, on_progress=progress)
    return dataclasses.asdict(summary)


def build_handlers(rt: Runtime) -> dict[str, Handler]:
    """The handler of every job kind, bound to one runtime."""

    def bind(fn: Callable[[JobContext, Runtime], dict[str, Any]]) -> Handler:
        return lambda ctx: fn(ctx, rt)

    return {
        JobKind.INGEST: bind(handle_ingest),
        JobKind.PSEUDO_GT: bind(handle_pseudo_gt),
        JobKind.FINE_TUNE: bind(handle_fine_tune),
        JobKind.EVALUATE: bind(handle_evaluate),
        JobKind.ROAD_LABELLER: bind(handle_road_labeller),
        JobKind.WHERE_NEXT: bind(handle_where_next),
    }
