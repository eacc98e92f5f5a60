"""The continual-learning loop end to end on real parts: simulated MCAP drives, KISS-ICP ingestion into a real
buffer, stage-1 and HVAE training rounds, evaluation and promotion, run by real worker processes that are
SIGKILLed mid-job and restarted, and two workers sharing a PostgreSQL queue."""

from __future__ import annotations

import signal
from pathlib import Path

from sqlalchemy import func, select

from replay.schema import JobRow, ModelRow, SampleRow
from service.assembly import build_worker
from service.continual import gate_metrics, validation_ids
from service.embedded import queue_local_log
from service.evaluation import score_baselines
from service.runtime import Runtime, open_runtime
from service.scheduler import ContinualPolicy
from tests.service.conftest import SimLogs, loop_settings, start_worker, wait_for, write_config
from worldmodel.model import WorldModel


def _jobs(rt: Runtime, kind: str) -> list[JobRow]:
    with rt.factory() as session:
        return list(session.scalars(select(JobRow).where(JobRow.kind == kind).order_by(JobRow.id)))


def _sample_count(rt: Runtime, log_id: int | None = None) -> int:
    query = select(func.count()).select_from(SampleRow)
    if log_id is not None:
        query = query.where(SampleRow.log_id == log_id)
    with rt.factory() as session:
        return int(session.scalar(query) or 0)


def _duplicate_frames(rt: Runtime) -> int:
    with rt.factory() as session:
        per_frame = (
            select(SampleRow.log_id, SampleRow.frame_index, func.count().label("n"))
            .group_by(SampleRow.log_id, SampleRow.frame_index)
            .subquery()
        )
        return int(session.scalar(select(func.count()).select_from(per_frame).where(per_frame.c.n > 1)) or 0)


def _assert_models_whole(rt: Runtime) -> list[ModelRow]:
    """Every registered version is a complete checkpoint whose weights hash to its version."""
    with rt.factory() as session:
        rows = list(session.scalars(select(ModelRow).where(ModelRow.kind == "world-model").order_by(ModelRow.id)))
    for row in rows:
        assert WorldModel.load(row.path, device="cpu", verify=True).version == row.version
    return rows


def test_rounds_train_evaluate_and_promote(sim_logs: SimLogs, data_dir: Path, sqlite_url: str) -> None:
    settings = loop_settings(data_dir, sqlite_url)
    worker, rt = build_worker(settings, name="w1")
    try:
        first = queue_local_log(rt, sim_logs.train[0])
        queue_local_log(rt, sim_logs.val[0])
        worker.run(until_idle=True)
        kinds = [(j.kind, j.status) for j in rt.queue.recent(newest_first=False)]
        assert kinds == [
            ("ingest", "done"),
            ("ingest", "done"),
            ("pseudo-gt", "done"),
            ("fine-tune", "done"),
            ("evaluate", "done"),
            ("where-next", "done"),  # queued by the promotion
        ], kinds
        current = rt.registry.current("world-model")
        assert current is not None and current.status == "promoted" and current.parent is None
        evaluation = current.metrics["eval"]
        assert evaluation["states"] > 0 and evaluation["n_samples"] == 2
        assert all(v is not None and 0.0 <= v <= 100.0 for v in evaluation["gate"].values())
        # Beside the gate: the nearest-observed-cell fill of the very states scored, and what labelled their road
        # (the simulated drives carry labels, so no warning).
        val = validation_ids(rt.buffer.ids(split="val"), settings.scheduler.eval_max_states)
        baselines = score_baselines(rt.buffer, val, tuple(evaluation["table"]["ns"]))
        nearest = evaluation["baseline"]["nearest_observed"]
        assert nearest == gate_metrics(baselines.tables["nearest_observed"], 2) and set(nearest) == set(
            evaluation["gate"]
        )
        assert all(v is not None and 0.0 <= v <= 100.0 for v in nearest.values())
        assert evaluation["label_sources"] == {"labels": evaluation["states"]} and evaluation["label_warning"] is None
        stage1 = rt.registry.current("pseudo-gt")
        assert stage1 is not None
        # Every training sample got pseudo ground truth from the promoted stage-1 version.
        with rt.factory() as session:
            versions = set(session.scalars(select(SampleRow.pseudo_gt_version).where(SampleRow.split == "train")))
        assert versions == {stage1.version}

        # A second drive arrives: the next round fine-tunes from the current model on new + replayed samples.
        second = queue_local_log(rt, sim_logs.train[1])
        worker.run(until_idle=True)
        fine_tunes = _jobs(rt, "fine-tune")
        assert len(fine_tunes) == 2 and fine_tunes[1].payload["round"] == 2
        assert fine_tunes[1].payload["since_seq"] == fine_tunes[0].payload["until_seq"]
        assert fine_tunes[1].result["train"]["new_samples"] == _sample_count(rt, second[0])
        assert fine_tunes[0].result["train"]["new_samples"] == _sample_count(rt, first[0])
        newest = rt.registry.current("world-model")
        assert newest is not None and newest.version != current.version and newest.parent == current.version
        history = _assert_models_whole(rt)
        assert [(r.version, r.status) for r in history] == [(current.version, "retired"), (newest.version, "promoted")]
        # Each round's evaluation removed the finished rounds' run folders (the resumable checkpoints); what stays of
        # a version is what serves, without the optimizer state (service.retention).
        rounds = settings.checkpoint_dir / "world-model" / "rounds"
        assert list(rounds.iterdir()) == []
        assert sorted(p.name for p in Path(newest.path).iterdir()) == ["config.json", "ema.safetensors", "state.json"]
        # Nothing new: the policy stays idle.
        assert ContinualPolicy(rt.factory, rt.queue, settings.scheduler).tick() is None
    finally:
        rt.close()


def test_sigkilled_worker_resumes_ingestion_and_training(sim_logs: SimLogs, data_dir: Path, sqlite_url: str) -> None:
    settings = loop_settings(
        data_dir, sqlite_url, scheduler={"bootstrap_steps": 40, "checkpoint_every": 5}, replay={"insert_batch": 2}
    )
    config = write_config(settings, data_dir / "pwm.yaml")
    rt = open_runtime(settings)
    logs = data_dir / "worker.log"
    try:
        log_id, job_id, _ = queue_local_log(rt, sim_logs.train[2])
        queue_local_log(rt, sim_logs.val[0])

        # Mid-ingestion: kill once some samples of the first log are committed but the job is not finished.
        proc = start_worker(config, "--name", "doomed-1", log_file=logs)
        wait_for(lambda: _sample_count(rt, log_id) > 0, 180, "the first committed samples")
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        before = _sample_count(rt, log_id)
        assert rt.queue.get(job_id).status == "running"  # orphaned under a lease that will expire

        # Mid-training: a second worker takes the job over after the lease, finishes ingestion, starts round 1,
        # and is killed once the fine-tune run has written a checkpoint.
        proc = start_worker(config, "--name", "doomed-2", log_file=logs)
        run_root = settings.checkpoint_dir / "world-model" / "rounds"
        wait_for(lambda: any(run_root.glob("*/step-*")), 300, "a fine-tune checkpoint")
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        ingest = rt.queue.get(job_id)
        assert ingest.status == "done" and ingest.attempts == 2 and ingest.worker == "doomed-2"
        assert ingest.result["samples_existing"] >= before > 0
        (fine_tune,) = _jobs(rt, "fine-tune")
        assert fine_tune.status == "running"
        assert _jobs(rt, "evaluate") == []  # the candidate was never registered half-way

        # A third worker resumes the round from the checkpoint and completes it.
        proc = start_worker(config, "--name", "survivor", "--until-idle", log_file=logs)
        assert proc.wait(timeout=600) == 0, logs.read_text()[-3000:]
        (fine_tune,) = _jobs(rt, "fine-tune")
        assert fine_tune.status == "done" and fine_tune.attempts == 2 and fine_tune.worker == "survivor"
        assert fine_tune.result["train"]["steps"] == 40
        assert "resuming" in logs.read_text()
        assert _duplicate_frames(rt) == 0
        reference = loop_settings(data_dir / "reference", f"sqlite:///{data_dir / 'reference.db'}")
        ref = open_runtime(reference)
        try:
            from service.ingestion import ingest_into_buffer

            clean = ingest_into_buffer(sim_logs.train[2], ref.buffer, reference)
        finally:
            ref.close()
        assert _sample_count(rt, log_id) == clean.samples
        rows = _assert_models_whole(rt)
        assert len(rows) == 1 and rows[0].status == "promoted"
    finally:
        rt.close()


def test_two_workers_drain_a_postgres_queue_without_double_work(sim_logs: SimLogs, data_dir: Path, pg_url: str) -> None:
    settings = loop_settings(data_dir, pg_url, scheduler={"enabled": False})
    config = write_config(settings, data_dir / "pwm.yaml")
    rt = open_runtime(settings)
    try:
        logs = [*sim_logs.train[:3], sim_logs.val[0]]
        queued = [queue_local_log(rt, path) for path in logs]
        procs = [start_worker(config, "--name", f"w{i}", "--kinds", "ingest", "--until-idle") for i in (1, 2)]
        assert [p.wait(timeout=600) for p in procs] == [0, 0]
        jobs = _jobs(rt, "ingest")
        assert sorted(j.id for j in jobs) == sorted(job_id for _, job_id, _ in queued)
        assert all(j.status == "done" and j.attempts == 1 for j in jobs), [(j.id, j.status, j.attempts) for j in jobs]
        assert {j.worker for j in jobs} == {"w1", "w2"}
        for job in jobs:
            assert job.result["samples"] == _sample_count(rt, int(job.payload["log_id"])) > 0
        assert _duplicate_frames(rt) == 0
    finally:
        rt.close()
