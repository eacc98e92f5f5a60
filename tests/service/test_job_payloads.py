"""Job payload and progress models: stored JSON from before the models still parses and round-trips."""

from __future__ import annotations

from service.job_payloads import (
    EvaluatePayload,
    FineTunePayload,
    IngestPayload,
    JobProgress,
    PseudoGtPayload,
    RoadLabellerPayload,
    parse_payload,
)


def test_an_old_ingest_row_parses_and_dumps_back_unchanged() -> None:
    stored = {"log_id": 3, "path": "/var/uploads/ab.mcap", "sha256": "ab" * 32}
    payload = parse_payload("ingest", stored)
    assert isinstance(payload, IngestPayload)
    assert (payload.log_id, payload.path, payload.topic) == (3, "/var/uploads/ab.mcap", None)
    assert payload.dump() == stored


def test_round_payloads_omit_defaults_and_keep_unknown_keys() -> None:
    data_round = PseudoGtPayload(round=2, since_seq=-1, until_seq=40, reason="manual")
    assert data_round.dump() == {"round": 2, "since_seq": -1, "until_seq": 40, "reason": "manual"}
    idle = FineTunePayload(round=3, since_seq=40, until_seq=40, reason="idle round 1", idle=True)
    assert idle.dump()["idle"] is True
    queued_by_hand = FineTunePayload.model_validate({"dedup_key": "k1"})
    assert queued_by_hand.round is None and queued_by_hand.idle is False
    assert queued_by_hand.dump() == {"dedup_key": "k1"}


def test_the_next_job_of_a_round_gets_the_round_fields_only() -> None:
    fine_tune = FineTunePayload.model_validate({"round": 4, "until_seq": 9, "idle": True, "dedup_key": "x"})
    evaluate = EvaluatePayload(**fine_tune.round_fields(), version="wm-4")
    assert evaluate.dump() == {"round": 4, "until_seq": 9, "idle": True, "version": "wm-4"}
    follow = FineTunePayload(**evaluate.round_fields())
    assert "version" not in follow.dump()


def test_road_labeller_payload() -> None:
    payload = RoadLabellerPayload(reason="3 logs", relabel_only=True, key="relabel:rl-2")
    assert payload.dump() == {"key": "relabel:rl-2", "reason": "3 logs", "relabel_only": True}
    assert RoadLabellerPayload.model_validate({"key": "train:2", "reason": "r"}).relabel_only is False


def test_progress_reads_bad_values_as_absent() -> None:
    progress = JobProgress.model_validate(
        {"stage": 5, "round": 3.0, "step": True, "steps": -1, "eta_s": 2, "losses": {"nll": 1, "x": "y"}, "phase": "p"}
    )
    assert (progress.stage, progress.round, progress.step, progress.steps) == (None, 3, None, None)
    assert progress.eta_s == 2.0
    assert progress.losses == {"nll": 1.0}
    assert progress.model_extra == {"phase": "p"}


def test_progress_dump_keeps_only_what_was_set() -> None:
    report = JobProgress(stage="ingest", frames=10, frames_total=None, eta_s=None)
    assert report.dump() == {"stage": "ingest", "frames": 10, "frames_total": None, "eta_s": None}
    assert JobProgress().dump() == {}
