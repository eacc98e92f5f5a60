"""A world model is never promoted without a validation score (issue 27): not even a registry's first, trained by
a round before any model is served; once validation states exist the first round's model is scored, then promoted."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from perception.sample import BevSample
from service.assembly import build_worker
from service.job_payloads import FineTunePayload
from service.jobs import JobKind
from service.registry import WORLD_MODEL
from service.runtime import Runtime
from tests.replay.helpers import fake_sha
from tests.service.conftest import loop_settings
from tests.service.test_idle_training import _fill, _wide_road


def _round(rt: Runtime, worker_run: object, round_no: int) -> dict[str, object]:
    """Queue one round's fine-tune, run the worker until idle; the round's evaluate job's result."""
    payload = FineTunePayload(round=round_no, since_seq=0, until_seq=0, reason="test round", idle=False)
    rt.queue.enqueue(JobKind.FINE_TUNE, payload.dump(), unique_on="round")
    assert callable(worker_run)
    worker_run(until_idle=True)
    jobs = [j for j in rt.queue.recent(newest_first=False) if j.kind in (JobKind.FINE_TUNE, JobKind.EVALUATE)]
    assert [j.status for j in jobs[-2:]] == ["done", "done"], [(j.kind, j.status, j.error) for j in jobs]
    assert jobs[-1].kind == JobKind.EVALUATE
    return dict(jobs[-1].result)


def test_the_first_rounds_model_waits_for_a_validation_score(data_dir: Path, sqlite_url: str) -> None:
    settings = loop_settings(data_dir, sqlite_url, scheduler={"enabled": False})
    worker, rt = build_worker(settings, name="gate", policy=False)
    try:
        _fill(rt, train=8, val=0)  # a buffer whose one log is a training log: nothing to score on
        unscored = _round(rt, worker.run, 1)
        assert unscored["outcome"] == "rejected" and "no validation states" in str(unscored["reason"])
        assert rt.registry.current(WORLD_MODEL) is None  # trained, registered, never served
        assert rt.registry.get(str(unscored["version"]), WORLD_MODEL).status == "rejected"

        val_log = rt.buffer.register_log(fake_sha("val"), "val.mcap", 1, split="val")
        states: list[BevSample] = [_wide_road(10_000 + i, frame=i) for i in range(4)]
        rt.buffer.add(val_log.id, states)
        scored = _round(rt, worker.run, 2)
        assert scored["outcome"] == "promoted", scored
        current = rt.registry.current(WORLD_MODEL)
        assert current is not None and current.version == scored["version"]
        evaluation = current.metrics["eval"]
        assert evaluation["states"] == 4 and evaluation["decision"] == "promote"
        assert all(v is not None for v in evaluation["gate"].values())
    finally:
        rt.close()


def test_scoring_refuses_a_model_that_samples_nan(data_dir: Path, sqlite_url: str) -> None:
    """NaN reads as "not road", so a model whose samples hold NaN would score as an ordinary poor model and could
    pass the margin: scoring refuses it by name (the gate then rejects the candidate, or skips the reference)."""
    from service.continual import score_buffer_states
    from service.errors import NonFiniteSamplesError
    from worldmodel.model import WorldModel

    settings = loop_settings(data_dir, sqlite_url, scheduler={"enabled": False})
    worker, rt = build_worker(settings, name="gate", policy=False)
    try:
        _fill(rt, train=8, val=4)
        assert _round(rt, worker.run, 1)["outcome"] == "promoted"
        served = rt.registry.current(WORLD_MODEL)
        assert served is not None
        model = WorldModel.load(served.path, device="cpu")
        ids = rt.buffer.ids(split="val")
        scores = score_buffer_states(model, rt.buffer, ids, 2, [1, 2])
        assert scores.table.value("mean_unobserved", 2) is not None
        with torch.no_grad():
            model.network.head.proj.bias.fill_(float("nan"))
        with pytest.raises(NonFiniteSamplesError, match=f"state {ids[0]}: the model sampled non-finite values"):
            score_buffer_states(model, rt.buffer, ids, 2, [1, 2])
    finally:
        rt.close()
