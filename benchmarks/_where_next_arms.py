"""The two arms of the where-next benchmark, both run by the service's own worker: each added drive is queued as
an upload would be (``service.embedded.queue_local_log``), and the worker with its continual-learning policy
(``service.assembly.build_worker``) ingests it and runs the round its arrival starts (pseudo-gt, fine-tune,
evaluate and the promotion gate), exactly the jobs ``pwm worker`` runs. No private training loop.

The ranked arm orders the remaining candidates by the map the service's where-next job computes
(``service.where_next.compute_map``) over the candidates' scans, with the arm's current model, under the settings'
``where_next`` section (its ``measure`` and ``density_weight`` included, so ``PWM_WHERE_NEXT__*`` chooses the
ranking): a candidate's score is the service's whole-log score (``service.where_next.log_scores``), the mean of the
map's measure (bits) over all unobserved cells of its sampled scan states times its density factor (the where-next
score before any visit discount, which no candidate has yet). It recomputes the map after every addition. The
random arm adds candidates in a seeded random order.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from benchmarks._where_next_data import Candidate, HeldOut
from service.assembly import build_worker
from service.continual import score_states
from service.embedded import queue_local_log
from service.ingestion import ingest_into_buffer
from service.registry import WORLD_MODEL
from service.runtime import Runtime, open_runtime
from service.settings import Settings
from service.where_next import LogScore, compute_map, log_scores
from worldmodel.model import WorldModel

METRIC = "mean_unobserved"


@dataclass
class Curve:
    """One arm's held-out score after 0, 1, 2, ... added drives, and what it added."""

    arm: str
    seed: int
    scores: list[float] = field(default_factory=list)
    added: list[str] = field(default_factory=list)
    outcomes: list[str] = field(default_factory=list)  # the round's gate decision per added drive


def score(model_dir: Path, held: HeldOut, n: int) -> float:
    """Mean-of-N road IoU (points) on the held-out states' unobserved cells, as the service's evaluation scores."""
    table = score_states(WorldModel.load(model_dir, device="cpu"), held.x_past, held.x_full, n, seed=0)
    value = table.value(METRIC, n)
    return float("nan") if value is None else float(value)


def build_start(settings: Settings, train: Sequence[Path], val: Sequence[Path], snapshot: Path) -> str:
    """The start model: the service's first round on ``train`` (the validation split holds ``val``), its data
    folder kept in ``snapshot`` so every arm starts from the same buffer, registry and model. Returns its version."""
    worker, rt = build_worker(settings, name="start")
    try:
        for path in train:
            queue_local_log(rt, path, split="train")
        for path in val:
            queue_local_log(rt, path, split="val")
        worker.run(until_idle=True)
        current = rt.registry.current(WORLD_MODEL)
        if current is None:
            raise SystemExit("bench_where_next: the start round promoted no model")
        version = current.version
    finally:
        rt.close()
    shutil.rmtree(snapshot, ignore_errors=True)
    shutil.copytree(settings.data_dir, snapshot)
    return version


class ScanRanker:
    """The candidates' scans in a buffer of their own, ranked by the where-next map of a given model."""

    def __init__(self, settings: Settings, pool: Sequence[Candidate]) -> None:
        self.settings = settings
        self.rt: Runtime = open_runtime(settings)
        self.states: dict[str, int] = {}
        for candidate in pool:
            report = ingest_into_buffer(candidate.scan, self.rt.buffer, settings)
            self.states[candidate.scan.name] = report.samples
        self.by_scan = {c.scan.name: c for c in pool}

    def close(self) -> None:
        self.rt.close()

    def scores(self, model_dir: Path, version: str) -> dict[str, LogScore]:
        """Each candidate's where-next score under the model in ``model_dir``, by candidate name (a scan that gave
        no state is not in the map, and left out: nothing to say about it)."""
        model = WorldModel.load(model_dir, device="cpu")
        compute_map(self.settings, self.rt.factory, self.rt.buffer, model, version)
        return {self.by_scan[s.name].name: s for s in log_scores(self.rt.factory) if s.name in self.by_scan}


Chooser = Callable[[list[Candidate], Path, str], Candidate]


def ranked_chooser(ranker: ScanRanker, log: Callable[[str], None]) -> Chooser:
    """Pick the remaining candidate the service ranks first (ties, and scans not in the map last: pool order)."""

    def choose(remaining: list[Candidate], model_dir: Path, version: str) -> Candidate:
        scores = ranker.scores(model_dir, version)
        ranked = sorted(remaining, key=lambda c: -scores[c.name].score if c.name in scores else 1.0)
        log("      ranking (score = uncertainty x density^w): " + ", ".join(_describe(c.name, scores) for c in ranked))
        return ranked[0]

    return choose


def _describe(name: str, scores: dict[str, LogScore]) -> str:
    s = scores.get(name)
    if s is None:
        return f"{name} (not mapped)"
    density = "-" if s.density is None else f"{s.density:.2f}"
    return f"{name} {s.score:.3f} ({s.uncertainty:.3f}, {density})"


def random_chooser(seed: int, pool: Sequence[Candidate]) -> Chooser:
    """Candidates in one seeded random order of the whole pool."""
    order = [pool[i].name for i in np.random.default_rng(seed).permutation(len(pool))]

    def choose(remaining: list[Candidate], model_dir: Path, version: str) -> Candidate:
        return min(remaining, key=lambda c: order.index(c.name))

    return choose


def run_arm(
    curve: Curve,
    settings: Settings,
    snapshot: Path,
    pool: Sequence[Candidate],
    choose: Chooser,
    held: HeldOut,
    adds: int,
    n: int,
    log: Callable[[str], None],
) -> Curve:
    """From the start snapshot, add ``adds`` drives one at a time, each followed by the round it starts; score
    the promoted model on the held-out states before the first addition and after each."""
    shutil.rmtree(settings.data_dir, ignore_errors=True)
    shutil.copytree(snapshot, settings.data_dir)
    worker, rt = build_worker(settings, name=f"{curve.arm}-{curve.seed}")
    try:
        remaining = list(pool)
        current = rt.registry.current(WORLD_MODEL)
        assert current is not None
        curve.scores.append(score(Path(current.path), held, n))
        log(f"    {curve.arm:6s} seed {curve.seed}: start {curve.scores[-1]:.1f}")
        for k in range(1, adds + 1):
            pick = choose(remaining, Path(current.path), current.version)
            remaining.remove(pick)
            queue_local_log(rt, pick.drive, split="train")
            worker.run(until_idle=True)
            evaluations = rt.queue.recent(kind="evaluate", limit=1)
            outcome = str(evaluations[0].result.get("outcome", "?")) if evaluations else "no round"
            current = rt.registry.current(WORLD_MODEL)
            assert current is not None
            curve.added.append(pick.name)
            curve.outcomes.append(outcome)
            curve.scores.append(score(Path(current.path), held, n))
            log(
                f"    {curve.arm:6s} seed {curve.seed}: +{pick.name:<18s} {k:2d} drives "
                f"{curve.scores[-1]:5.1f} ({outcome} {current.version})"
            )
    finally:
        rt.close()
    return curve
