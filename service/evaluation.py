"""Held-out evaluation on a drive log: how a world model does on a drive it never saw, beside trivial baselines.

``evaluate_log`` ingests the log into a throw-away replay buffer (a SQLite file and blob folder in a temporary
directory, deleted afterwards: the training buffer is never touched) with the model's geometry and the road labels
training logs get (the log's own, else the promoted learned road labeller or the geometric classifier), then
scores up to ``max_states`` evenly spaced states in the paper's Table 3 layout, and the "past only" and "nearest
observed cell" baselines on the very same states, and the observed agreement (do the samples keep the road they were
shown?). The two halves are separate (``held_out_states`` ingests, ``score_held_out`` scores) so a learning curve
ingests a held-out drive once and scores each new model on the same states (``benchmarks/bench_learning.py``).

Every result names its label source (``labels``, ``learned:<version>`` or ``geometric``) and carries a warning when
the road it is scored against was made by pwm's own pipeline: a model trained on such labels can agree with them and
still be wrong. A labelled drive with a promoted learned labeller is scored both ways, side by side. The text people
read is made in ``service.evaluation_report``.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import BaseModel

from perception.grid import GridSpec
from perception.ingest import IngestConfig, IngestReport
from service.errors import ServiceError
from service.registry import WORLD_MODEL, ModelRegistry, resolve_checkpoint
from service.settings import Settings

if TYPE_CHECKING:
    from replay.buffer import ReplayBuffer
    from service.training import ScoreRequest
    from worldmodel.metrics import EvalTable
    from worldmodel.model import WorldModel

EVAL_CHUNK = 16  # states loaded from the temporary buffer at a time

Phase = Literal["ingest", "evaluate"]
GeometrySource = Literal["checkpoint", "settings"]
# (phase, done, total or None): frames read while ingesting, states scored while evaluating.
PhaseProgress = Callable[[Phase, int, int | None], None]


class LogTooShortError(ServiceError, ValueError):
    """A drive log that yields no world state (too little path for the past and future windows, or too sparse)."""


def label_source(labels: str, labeller_version: str | None = None) -> str:
    """The label source as reported: ``labels`` (the log's own), ``learned:<version>`` or ``geometric``."""
    if labels == "learned" and labeller_version:
        return f"learned:{labeller_version}"
    return labels


def self_labelled_warning(source: str) -> str | None:
    """The warning a score against road labels pwm made itself carries (None for the log's own labels).

    Why it matters: the world model trains on states labelled the same way, so it can reproduce the labeller's
    mistakes and score well against them; only the drive's own labels say how right it is.
    """
    if source == "labels":
        return None
    made_by = "the learned road labeller" if source.startswith("learned") else "the geometric road classifier"
    return (
        f"scored against road labels pwm's own pipeline made ({source}: {made_by}), not labels of the drive: "
        "a model can agree with them and still be wrong"
    )


def label_sources_warning(sources: dict[str, int]) -> str | None:
    """The warning for a set of scored states (label source -> states), None when all carry the log's labels."""
    own = sorted(s for s in sources if s != "labels")
    if not own:
        return None
    share = sum(sources[s] for s in own) / max(1, sum(sources.values()))
    return f"{100 * share:.0f} % of the states: " + "; ".join(w for s in own if (w := self_labelled_warning(s)))


class LabelledScore(BaseModel):
    """The same model on the same drive against labels from another source: the side-by-side comparison."""

    label_source: str
    label_warning: str | None
    states: int
    table: dict[str, Any]
    observed_agreement: float | None
    baselines: dict[str, dict[str, Any]]


class LogEvaluation(BaseModel):
    """``pwm evaluate --log``'s result. Tables are ``EvalTable.as_dict()`` (road IoU in percent)."""

    log: str
    version: str
    path: str
    preset: str
    grid_size: int
    extent_m: float
    past_m: float
    future_m: float
    geometry_source: GeometrySource
    labels: str  # IngestReport.labels: labels, learned or geometric
    label_source: str  # labels, learned:<labeller version> or geometric
    # Set when the states' road came from pwm's own pipeline (learned or geometric), not from the log.
    label_warning: str | None
    frames_read: int
    path_length_m: float
    ingest_status: str
    ingest_error: str | None
    samples_in_log: int
    states: int
    n_samples: int
    seed: int
    table: dict[str, Any]
    # Percent of the cells observed in x_past where a sample's road (> 0.5) is the given road (> 0.5), averaged over
    # the N samples and the states (None: no state had an observed cell).
    observed_agreement: float | None
    baselines: dict[str, dict[str, Any]]
    # A labelled drive scored a second time against the promoted learned labeller's road (None: the log has no
    # labels of its own, or no labeller is promoted).
    against_learned: LabelledScore | None = None


def log_ingest_config(settings: Settings, model_dir: Path, grid_size: int) -> tuple[IngestConfig, GeometrySource]:
    """The ingestion of a held-out log: the model's geometry, else the settings' perception on the model's grid.

    A checkpoint that records the geometry it was trained on (BEV extent, past and future path) is evaluated on
    states of that geometry; older checkpoints record only their grid size (the preset's), and the settings' extent
    and windows fill in the rest. Labels, ranges and odometry always come from the settings. This is the one place
    the command builds its ingestion config, so a change in how the service derives it changes it here too.
    """
    from service.ingestion import get_ingest_config
    from worldmodel.checkpoint import read_checkpoint
    from worldmodel.recipe import trained_geometry

    recorded = trained_geometry(read_checkpoint(model_dir).train)
    p = settings.perception
    if recorded is not None:
        extent, past, future = recorded.extent_m, recorded.past_m, recorded.future_m
        source: GeometrySource = "checkpoint"
    else:
        extent, past, future, source = p.extent_m, p.past_m, p.future_m, "settings"
    config = get_ingest_config(settings, grid=GridSpec(grid_size, extent), past_m=past, future_m=future)
    return config, source


def training_road_labeller(settings: Settings, registry: ModelRegistry) -> Any | None:
    """What labels an unlabelled training log's road (the promoted learned labeller; None: the geometric one), so a
    held-out log is labelled as the model's training data was."""
    from service.road_labeller import promoted_labeller

    return promoted_labeller(registry, settings)


def too_short_message(log_name: str, report: IngestReport, config: IngestConfig) -> str:
    """Why ``report`` holds no state, in one line naming the settings that decide it."""
    if report.frames_read == 0:
        return f"{log_name} holds no lidar frames: nothing to evaluate on"
    needed = config.past_m + config.future_m
    if report.path_length_m < needed:
        return (
            f"{log_name} is too short to make one state: {report.path_length_m:.1f} m of path in "
            f"{report.frames_read} frames, a state needs {config.past_m:g} m of past and {config.future_m:g} m of "
            f"future path ({needed:g} m; perception.past_m / perception.future_m)"
        )
    return (
        f"{log_name} made no state: {report.samples_dropped_sparse} candidates were observed too sparsely "
        f"(perception.min_observed_fraction) and {sum(report.frames_skipped.values())} frames were skipped"
    )


@dataclass
class HeldOutStates:
    """A drive log ingested into a throw-away buffer, and the states of it a model is scored on.

    Built by :func:`held_out_states`; valid while that context is open. Several models of the same geometry can be
    scored on it one after another (:func:`score_held_out`), so a learning curve compares them on identical states
    without ingesting the drive again per model.
    """

    settings: Settings
    log_path: Path
    config: IngestConfig
    geometry_source: GeometrySource
    report: IngestReport
    buffer: ReplayBuffer
    all_ids: list[int]
    ids: list[int]

    @property
    def label_source(self) -> str:
        return label_source(self.report.labels, self.report.labeller_version)


@contextmanager
def held_out_states(
    settings: Settings,
    log_path: str | Path,
    model_dir: Path,
    grid_size: int,
    *,
    max_states: int = 64,
    topic: str | None = None,
    road_labeller: Any | None = None,
    use_log_labels: bool = True,
    on_progress: PhaseProgress | None = None,
) -> Iterator[HeldOutStates]:
    """Ingest ``log_path`` with the geometry of the model in ``model_dir`` into a temporary buffer (deleted on exit;
    the training buffer is never touched) and pick up to ``max_states`` evenly spaced states of it.

    ``road_labeller`` labels the road of a log without labels of its own (:func:`training_road_labeller`; None:
    the geometric classifier); a labelled log keeps its labels unless ``use_log_labels`` is False.

    Raises :class:`LogTooShortError` when the log yields no state.
    """
    from service.continual import validation_ids
    from service.ingestion import ingest_into_buffer
    from service.runtime import open_scratch_buffer

    log_path = Path(log_path)
    if not log_path.is_file():
        raise FileNotFoundError(f"no such log file: {log_path}")
    config, geometry_source = log_ingest_config(settings, model_dir, grid_size)
    config = replace(config, use_log_labels=use_log_labels)

    def ingest_progress(done: int, total: int | None) -> None:
        if on_progress is not None:
            on_progress("ingest", done, total)

    with tempfile.TemporaryDirectory(prefix="pwm-evaluate-") as tmp:
        # val_fraction 0: every state of the log lands in one split, all of them candidates for scoring.
        with open_scratch_buffer(Path(tmp)) as buffer:
            report = ingest_into_buffer(
                log_path,
                buffer,
                settings,
                topic=topic,
                config=config,
                on_progress=ingest_progress,
                road_labeller=road_labeller,
            )
            all_ids = buffer.ids()
            if not all_ids:
                raise LogTooShortError(too_short_message(log_path.name, report, config))
            ids = validation_ids(all_ids, max_states)
            yield HeldOutStates(settings, log_path, config, geometry_source, report, buffer, all_ids, ids)


class _AgreementTally:
    """Passes ``sample`` through to a model and keeps, per state, how far its samples agree with the observed road
    they were given (``worldmodel.metrics.observed_agreement``): measured on the very samples the table scores."""

    def __init__(self, model: WorldModel) -> None:
        self.model = model
        self.per_state: list[float] = []

    def sample(self, state: Any, n: int, temperature: float = 1.0, seed: int | None = None) -> Any:
        from worldmodel.metrics import observed_agreement

        samples = self.model.sample(state, n, temperature=temperature, seed=seed)
        agreement = observed_agreement(samples, state)
        if agreement is not None:
            self.per_state.append(agreement)
        return samples

    def percent(self) -> float | None:
        return 100.0 * float(np.mean(self.per_state)) if self.per_state else None


@dataclass(frozen=True)
class _Scored:
    """One model's scores on one set of held-out states."""

    table: EvalTable
    agreement: float | None
    baselines: dict[str, EvalTable]
    n: int


def _score(
    model: WorldModel, held: HeldOutStates, n_samples: int, seed: int, on_progress: PhaseProgress | None
) -> _Scored:
    from service.continual import score_buffer_states
    from worldmodel.errors import GeometryMismatchError
    from worldmodel.metrics import sample_counts_up_to

    wanted, _ = log_ingest_config(held.settings, model.path or Path("."), model.grid_size)
    if _geometry(wanted) != _geometry(held.config):
        raise GeometryMismatchError(
            f"{model.version} expects states of {_describe(wanted)}, the held-out states of "
            f"{held.log_path.name} are {_describe(held.config)}: ingest the log again for this model"
        )
    n = min(int(n_samples), model.max_samples)
    ns = sample_counts_up_to(n)

    def eval_progress(done: int, total: int) -> None:
        if on_progress is not None:
            on_progress("evaluate", done, total)

    tally = _AgreementTally(model)
    table = score_buffer_states(
        tally, held.buffer, held.ids, n, ns, seed=seed, on_progress=eval_progress, chunk=EVAL_CHUNK
    ).table
    return _Scored(table, tally.percent(), score_baselines(held.buffer, held.ids, ns).tables, n)


def score_held_out(
    model: WorldModel,
    held: HeldOutStates,
    n_samples: int = 32,
    *,
    version: str | None = None,
    model_dir: Path | None = None,
    seed: int = 0,
    on_progress: PhaseProgress | None = None,
) -> LogEvaluation:
    """Table 3 of ``model`` on the held-out states beside the two baselines, and the observed agreement.

    State i is sampled with seed ``seed + i``. ``version``/``model_dir``: what the result names (default: the
    model's own). Raises :class:`GeometryMismatchError` when the model's geometry is not the states'.
    """
    model_dir = model_dir or model.path or Path(".")
    scored = _score(model, held, n_samples, seed, on_progress)
    config, report = held.config, held.report
    return LogEvaluation(
        log=str(held.log_path),
        version=model.version if version is None else version,
        path=str(model_dir),
        preset=model.preset,
        grid_size=model.grid_size,
        extent_m=config.grid.extent_m,
        past_m=config.past_m,
        future_m=config.future_m,
        geometry_source=held.geometry_source,
        labels=report.labels,
        label_source=held.label_source,
        label_warning=self_labelled_warning(held.label_source),
        frames_read=report.frames_read,
        path_length_m=round(float(report.path_length_m), 2),
        ingest_status=report.status,
        ingest_error=report.error,
        samples_in_log=len(held.all_ids),
        states=len(held.ids),
        n_samples=scored.n,
        seed=seed,
        table=scored.table.as_dict(),
        observed_agreement=scored.agreement,
        baselines={name: t.as_dict() for name, t in scored.baselines.items()},
    )


def score_against(model: WorldModel, held: HeldOutStates, n_samples: int = 32, *, seed: int = 0) -> LabelledScore:
    """The model on ``held`` as the side-by-side entry: the scores and the label source only."""
    scored = _score(model, held, n_samples, seed, None)
    return LabelledScore(
        label_source=held.label_source,
        label_warning=self_labelled_warning(held.label_source),
        states=len(held.ids),
        table=scored.table.as_dict(),
        observed_agreement=scored.agreement,
        baselines={name: t.as_dict() for name, t in scored.baselines.items()},
    )


def _geometry(config: IngestConfig) -> tuple[int, float, float, float]:
    return config.grid.size, float(config.grid.extent_m), float(config.past_m), float(config.future_m)


def _describe(config: IngestConfig) -> str:
    size, extent, past, future = _geometry(config)
    return f"{size} cells over {extent:g} m, past {past:g} m / future {future:g} m"


def evaluate_log(
    settings: Settings,
    log_path: str | Path,
    request: ScoreRequest,
    *,
    registry: ModelRegistry,
    on_progress: PhaseProgress | None = None,
) -> LogEvaluation:
    """Table 3 of a world model on ``log_path`` beside the two baselines, scored on identical states.

    The log is read with the settings' cloud topic. A drive with labels of its own is also scored against the
    promoted learned labeller's road (``against_learned``) when one is promoted. Raises :class:`LogTooShortError`
    when the log yields no state.
    """
    from worldmodel.model import WorldModel

    if not Path(log_path).is_file():
        raise FileNotFoundError(f"no such log file: {log_path}")
    # The model first: a bad version fails before a long ingestion, and its grid decides the states' size.
    model_dir, version = resolve_checkpoint(registry, WORLD_MODEL, request.model)
    model = WorldModel.load(model_dir, device=settings.worldmodel.device)
    labeller = training_road_labeller(settings, registry)
    n_samples, seed = request.n_samples, request.seed
    common: dict[str, Any] = {"max_states": request.max_states, "road_labeller": labeller}
    with held_out_states(
        settings, log_path, model.path or model_dir, model.grid_size, on_progress=on_progress, **common
    ) as held:
        result = score_held_out(
            model, held, n_samples, version=version, model_dir=model_dir, seed=seed, on_progress=on_progress
        )
    if result.labels == "labels" and labeller is not None:
        # The log's own labels are the truth; the same drive labelled as an unlabelled upload would be shows how
        # far a score against the labeller can be trusted on drives without labels.
        with held_out_states(
            settings, log_path, model.path or model_dir, model.grid_size, use_log_labels=False, **common
        ) as relabelled:
            result.against_learned = score_against(model, relabelled, n_samples, seed=seed)
    return result


@dataclass(frozen=True)
class BaselineScores:
    """The baselines' tables on a set of buffer states, and those states' label sources (source -> states)."""

    tables: dict[str, EvalTable]
    label_sources: dict[str, int]


def score_baselines(buffer: ReplayBuffer, ids: list[int], ns: tuple[int, ...]) -> BaselineScores:
    """``worldmodel.metrics.BASELINES`` scored on the buffer states ``ids``, one prediction per state (so mean and
    best are the same for every N), and what labelled those states' road (counted in the same pass)."""
    from worldmodel.metrics import BASELINES, Table3Accumulator

    accumulators = {name: Table3Accumulator(ns) for name in BASELINES}
    sources: dict[str, int] = {}
    for start in range(0, len(ids), EVAL_CHUNK):
        batch = buffer.get(ids[start : start + EVAL_CHUNK], skip_quarantined=True)  # as the models are scored
        for meta in batch.metas:
            source = label_source(str(meta.labels_source), meta.labeller_version)
            sources[source] = sources.get(source, 0) + 1
        for past, full in zip(batch.x_past, batch.x_full, strict=True):
            past, full = np.asarray(past, np.float32), np.asarray(full, np.float32)
            for name, (_, complete) in BASELINES.items():
                accumulators[name].add(complete(past)[None], past, full, deterministic=True)
    return BaselineScores({name: acc.table() for name, acc in accumulators.items()}, sources)
