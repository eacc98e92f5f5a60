"""Held-out evaluation on a drive log: how a world model does on a drive it never saw, beside trivial baselines.

``evaluate_log`` ingests the log into a throw-away replay buffer (a SQLite file and blob folder in a temporary
directory, deleted afterwards: the training buffer is never touched) with the model's geometry and the road labels
training logs get (the log's own, else the promoted learned road labeller or the geometric classifier), then
scores up to ``max_states`` evenly spaced states in the paper's Table 3 layout, and the "past only" and "nearest
observed cell" baselines on the very same states, and the observed agreement (do the samples keep the road they were
shown?). The two halves are separate (``held_out_states`` ingests, ``score_held_out`` scores) so a learning curve
ingests a held-out drive once and scores each new model on the same states (``benchmarks/bench_learning.py``).
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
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
    from worldmodel.metrics import EvalTable
    from worldmodel.model import WorldModel

EVAL_CHUNK = 16  # states loaded from the temporary buffer at a time

Phase = Literal["ingest", "evaluate"]
GeometrySource = Literal["checkpoint", "settings"]
# (phase, done, total or None): frames read while ingesting, states scored while evaluating.
PhaseProgress = Callable[[Phase, int, int | None], None]

LABEL_SOURCES = {
    "labels": "semantic labels from the log",
    "learned": "the promoted learned road labeller (the log has no labels)",
    "geometric": "geometric road classifier (the log has no labels)",
}


class LogTooShortError(ServiceError, ValueError):
    """A drive log that yields no world state (too little path for the past and future windows, or too sparse)."""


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
    labels: str  # IngestReport.labels: a key of LABEL_SOURCES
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
    text: str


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
    on_progress: PhaseProgress | None = None,
) -> Iterator[HeldOutStates]:
    """Ingest ``log_path`` with the geometry of the model in ``model_dir`` into a temporary buffer (deleted on exit;
    the training buffer is never touched) and pick up to ``max_states`` evenly spaced states of it.

    ``road_labeller`` labels the road of a log without labels of its own (:func:`training_road_labeller`; None:
    the geometric classifier); a labelled log keeps its labels.

    Raises :class:`LogTooShortError` when the log yields no state.
    """
    from service.continual import validation_ids
    from service.ingestion import ingest_into_buffer
    from service.runtime import open_scratch_buffer

    log_path = Path(log_path)
    if not log_path.is_file():
        raise FileNotFoundError(f"no such log file: {log_path}")
    config, geometry_source = log_ingest_config(settings, model_dir, grid_size)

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
    from service.continual import score_buffer_states
    from worldmodel.errors import GeometryMismatchError
    from worldmodel.metrics import sample_counts_up_to

    model_dir = model_dir or model.path or Path(".")
    wanted, _ = log_ingest_config(held.settings, model.path or model_dir, model.grid_size)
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
    )
    baselines = score_baselines(held.buffer, held.ids, ns)
    config, report = held.config, held.report
    result = LogEvaluation(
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
        frames_read=report.frames_read,
        path_length_m=round(float(report.path_length_m), 2),
        ingest_status=report.status,
        ingest_error=report.error,
        samples_in_log=len(held.all_ids),
        states=len(held.ids),
        n_samples=n,
        seed=seed,
        table=table.as_dict(),
        observed_agreement=tally.percent(),
        baselines={name: t.as_dict() for name, t in baselines.items()},
        text="",
    )
    result.text = render(result, table.as_text(f"road IoU (%) of {result.version} ({result.preset})"))
    return result


def _geometry(config: IngestConfig) -> tuple[int, float, float, float]:
    return config.grid.size, float(config.grid.extent_m), float(config.past_m), float(config.future_m)


def _describe(config: IngestConfig) -> str:
    size, extent, past, future = _geometry(config)
    return f"{size} cells over {extent:g} m, past {past:g} m / future {future:g} m"


def evaluate_log(
    settings: Settings,
    log_path: str | Path,
    version_or_path: str | Path | None = None,
    n_samples: int = 32,
    *,
    registry: ModelRegistry,
    max_states: int = 64,
    seed: int = 0,
    topic: str | None = None,
    on_progress: PhaseProgress | None = None,
) -> LogEvaluation:
    """Table 3 of a world model on ``log_path`` beside the two baselines, scored on identical states.

    ``version_or_path``: a checkpoint folder, a registered version or None (the promoted model). State i is sampled
    with seed ``seed + i``. Raises :class:`LogTooShortError` when the log yields no state.
    """
    from worldmodel.model import WorldModel

    if not Path(log_path).is_file():
        raise FileNotFoundError(f"no such log file: {log_path}")
    # The model first: a bad version fails before a long ingestion, and its grid decides the states' size.
    model_dir, version = resolve_checkpoint(registry, WORLD_MODEL, version_or_path)
    model = WorldModel.load(model_dir, device=settings.worldmodel.device)
    with held_out_states(
        settings,
        log_path,
        model.path or model_dir,
        model.grid_size,
        max_states=max_states,
        topic=topic,
        road_labeller=training_road_labeller(settings, registry),
        on_progress=on_progress,
    ) as held:
        return score_held_out(
            model, held, n_samples, version=version, model_dir=model_dir, seed=seed, on_progress=on_progress
        )


def score_baselines(buffer: ReplayBuffer, ids: list[int], ns: tuple[int, ...]) -> dict[str, EvalTable]:
    """``worldmodel.metrics.BASELINES`` scored on the buffer states ``ids``, one prediction per state (so mean and
    best are the same for every N)."""
    from worldmodel.metrics import BASELINES, Table3Accumulator

    accumulators = {name: Table3Accumulator(ns) for name in BASELINES}
    for start in range(0, len(ids), EVAL_CHUNK):
        batch = buffer.get(ids[start : start + EVAL_CHUNK])
        for past, full in zip(batch.x_past, batch.x_full, strict=True):
            past, full = np.asarray(past, np.float32), np.asarray(full, np.float32)
            for name, (_, complete) in BASELINES.items():
                accumulators[name].add(complete(past)[None], past, full, deterministic=True)
    return {name: acc.table() for name, acc in accumulators.items()}


def _cell(value: float | None) -> str:
    return f"{value:>8.2f}" if value is not None else f"{'-':>8}"


def render(result: LogEvaluation, model_table: str) -> str:
    """The text ``pwm evaluate --log`` prints: what was scored, the model's table, the baselines, one verdict."""
    from worldmodel.metrics import BASELINES

    lines = [
        f"{Path(result.log).name}: {result.states} of its {result.samples_in_log} states scored "
        f"({result.frames_read} frames, {result.path_length_m:.0f} m of path)",
        f"geometry: {result.grid_size} cells over {result.extent_m:g} m, past {result.past_m:g} m / future "
        f"{result.future_m:g} m (from the {result.geometry_source}); "
        f"road labels: {LABEL_SOURCES.get(result.labels, result.labels)}",
    ]
    if result.ingest_status != "ok":
        lines.append(f"warning: the log was read only in part ({result.ingest_error})")
    lines += [model_table, "", "baselines on the same states (one prediction per state: the same for every N)"]
    width = max(len(label) for label, _ in BASELINES.values()) + 2
    lines.append(f"{'':<{width}}{'all':>10}{'unob.':>10}")
    for name, (label, _) in BASELINES.items():
        rows = result.baselines[name]["rows"]
        lines.append(f"{label:<{width}}{_cell(rows['mean_all'][0]):>10}{_cell(rows['mean_unobserved'][0]):>10}")
    lines.append(agreement_line(result))
    lines.append(verdict(result))
    return "\n".join(lines)


def agreement_line(result: LogEvaluation) -> str:
    """One line: how far the samples keep the road they were given on the cells observed in the past."""
    if result.observed_agreement is None:
        return "observed cells: none in these states' past, no agreement to measure"
    return (
        f"observed cells: the samples agree with the given road on {result.observed_agreement:.2f} % of the cells "
        f"observed in the past (mean over {result.n_samples} samples and {result.states} states)"
    )


def verdict(result: LogEvaluation) -> str:
    """One line: the model's mean and best of N on unobserved cells against the better baseline there."""
    n = max(result.table["ns"])
    col = result.table["ns"].index(n)
    mean = result.table["rows"]["mean_unobserved"][col]
    best = result.table["rows"]["best_unobserved"][col]
    nearest = result.baselines["nearest_observed"]["rows"]["mean_unobserved"][0]
    if mean is None or nearest is None:
        return "unobserved cells: no road to score in the future-observed part of these states"
    word = "above" if mean > nearest else "not above"
    return (
        f"unobserved cells: mean of {n} {mean:.2f}, best of {n} {_cell(best).strip()}; nearest observed cell "
        f"{nearest:.2f}: the model's mean is {word} it"
    )
