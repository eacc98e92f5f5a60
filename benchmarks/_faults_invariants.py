"""What must hold after every fault, read from the shared database and the product's own check.

- ``pwm replay check`` passes (every row's blobs exist, hash right and decode; counters and trees add up);
- every accepted upload is ingested exactly once: its samples' frame indices are exactly those an undisturbed
  ingestion of the same drive makes (none missing, none twice);
- at most one world-model version is promoted, no version is registered twice, and every version the API served
  was promoted at some point (or is the shipped base model);
- no job is running past its lease by more than a grace (a job left without a live owner), none queued for long.
"""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from sqlalchemy import create_engine, func, select
from sqlalchemy.orm import Session

from replay.schema import JobRow, ModelRow, SampleRow
from service.base_models import WORLD_MODEL, default_base_dir, read_manifest


@dataclass
class Verdict:
    check_ok: bool
    missing: int  # samples an accepted upload should have and does not (data lost)
    duplicated: int  # samples stored more than once
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.check_ok and not self.problems and self.missing == 0 and self.duplicated == 0


def base_versions() -> set[str]:
    return {m.version for m in read_manifest(default_base_dir()).models if m.kind == WORLD_MODEL}


def _samples_per_log(session: Session, expected: Mapping[int, frozenset[int]]) -> tuple[int, int, list[str]]:
    missing = duplicated = 0
    problems: list[str] = []
    for log_id, frames in expected.items():
        rows = session.execute(
            select(SampleRow.frame_index, func.count())
            .where(SampleRow.log_id == log_id)
            .group_by(SampleRow.frame_index)
        ).all()
        stored = {int(frame): int(n) for frame, n in rows}
        lost = frames - stored.keys()
        extra = stored.keys() - frames
        twice = sum(n - 1 for n in stored.values() if n > 1)
        missing += len(lost)
        duplicated += twice
        if extra:
            problems.append(f"log {log_id}: {len(extra)} samples at frames no undisturbed ingestion makes")
    return missing, duplicated, problems


def _models(session: Session, served: Iterable[str]) -> list[str]:
    problems: list[str] = []
    rows = list(session.scalars(select(ModelRow).where(ModelRow.kind == WORLD_MODEL)))
    promoted_now = [r.version for r in rows if r.status == "promoted"]
    if len(promoted_now) > 1:
        problems.append(f"{len(promoted_now)} world models promoted at once: {promoted_now}")
    versions = [r.version for r in rows]
    twice = sorted({v for v in versions if versions.count(v) > 1})
    if twice:
        problems.append(f"versions registered more than once: {twice}")
    ever = {r.version for r in rows if r.promoted_at is not None} | base_versions()
    never = sorted(set(served) - ever)
    if never:
        problems.append(f"served versions never promoted: {never}")
    return problems


def _jobs(session: Session, grace_s: float) -> list[str]:
    now = dt.datetime.now(dt.UTC)  # as the queue compares (service.jobs)
    late = now - dt.timedelta(seconds=grace_s)
    stuck = session.scalars(
        select(JobRow).where(JobRow.status == "running", JobRow.lease_until.is_not(None), JobRow.lease_until < late)
    ).all()
    ownerless = session.scalars(select(JobRow).where(JobRow.status == "running", JobRow.worker.is_(None))).all()
    return [f"job {j.id} ({j.kind}) running {grace_s:.0f} s past its lease" for j in stuck] + [
        f"job {j.id} ({j.kind}) running without an owner" for j in ownerless
    ]


def verify(
    database_url: str,
    check_output: tuple[int, str],
    expected: Mapping[int, frozenset[int]],
    served: Iterable[str],
    lease_grace_s: float,
) -> Verdict:
    """The invariants above, given ``pwm replay check --json``'s exit code and output."""
    code, output = check_output
    problems: list[str] = []
    if code != 0:
        try:
            problems += [f"replay check: {p}" for p in json.loads(output).get("problems", [])][:5]
        except json.JSONDecodeError:
            problems.append(f"replay check exited {code}: {output[-300:]}")
    engine = create_engine(database_url)
    try:
        with Session(engine) as session:
            missing, duplicated, sample_problems = _samples_per_log(session, expected)
            problems += sample_problems + _models(session, served) + _jobs(session, lease_grace_s)
    finally:
        engine.dispose()
    return Verdict(code == 0, missing, duplicated, problems)
