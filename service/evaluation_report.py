"""What ``pwm evaluate --log`` prints: the scored drive, its label source and warning, the model's Table 3, the
baselines on the same states, the observed agreement, a verdict, and the side-by-side score against the learned
labeller where the drive has labels of its own. Formatting only: the figures come from ``service.evaluation``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from service.evaluation import LabelledScore, LogEvaluation
from worldmodel.metrics import BASELINES, EvalTable

LABEL_SOURCES = {
    "labels": "semantic labels from the log",
    "learned": "the promoted learned road labeller (the log has no labels)",
    "geometric": "geometric road classifier (the log has no labels)",
}


def describe_label_source(source: str) -> str:
    """``learned:<version>`` and the other sources in words, the version kept."""
    kind, _, version = source.partition(":")
    words = LABEL_SOURCES.get(kind, kind)
    return f"{words}, version {version}" if version else words


def _cell(value: float | None) -> str:
    return f"{value:>8.2f}" if value is not None else f"{'-':>8}"


def _table(data: dict[str, Any]) -> EvalTable:
    """An ``EvalTable`` back from its ``as_dict()`` form (what the result stores)."""
    return EvalTable(tuple(data["ns"]), data["rows"], data["n_states"], dict(data.get("states_counted", {})))


def render(result: LogEvaluation) -> str:
    """The text ``pwm evaluate --log`` prints: what was scored, the model's table, the baselines, one verdict."""
    lines = [
        f"{Path(result.log).name}: {result.states} of its {result.samples_in_log} states scored "
        f"({result.frames_read} frames, {result.path_length_m:.0f} m of path)",
        f"geometry: {result.grid_size} cells over {result.extent_m:g} m, past {result.past_m:g} m / future "
        f"{result.future_m:g} m (from the {result.geometry_source}); "
        f"label source: {result.label_source} ({describe_label_source(result.label_source)})",
    ]
    if result.label_warning:
        lines.append(f"warning: {result.label_warning}")
    if result.ingest_status != "ok":
        lines.append(f"warning: the log was read only in part ({result.ingest_error})")
    title = f"road IoU (%) of {result.version} ({result.preset}) against {result.label_source}"
    lines += [_table(result.table).as_text(title), ""]
    lines += baseline_lines(result.baselines)
    lines.append(agreement_line(result.observed_agreement, result.n_samples, result.states))
    lines.append(verdict(result.table, result.baselines))
    if result.against_learned is not None:
        lines += ["", *side_by_side(result, result.against_learned)]
    return "\n".join(lines)


def baseline_lines(baselines: dict[str, dict[str, Any]]) -> list[str]:
    """The baselines' overall and unobserved IoU, one line each under a header."""
    width = max(len(label) for label, _ in BASELINES.values()) + 2
    lines = [
        "baselines on the same states (one prediction per state: the same for every N)",
        f"{'':<{width}}{'all':>10}{'unob.':>10}",
    ]
    for name, (label, _) in BASELINES.items():
        rows = baselines[name]["rows"]
        lines.append(f"{label:<{width}}{_cell(rows['mean_all'][0]):>10}{_cell(rows['mean_unobserved'][0]):>10}")
    return lines


def agreement_line(agreement: float | None, n_samples: int, states: int) -> str:
    """One line: how far the samples keep the road they were given on the cells observed in the past."""
    if agreement is None:
        return "observed cells: none in these states' past, no agreement to measure"
    return (
        f"observed cells: the samples agree with the given road on {agreement:.2f} % of the cells "
        f"observed in the past (mean over {n_samples} samples and {states} states)"
    )


def _unobserved(table: dict[str, Any]) -> tuple[int, float | None, float | None]:
    n = max(table["ns"])
    col = table["ns"].index(n)
    return n, table["rows"]["mean_unobserved"][col], table["rows"]["best_unobserved"][col]


def verdict(table: dict[str, Any], baselines: dict[str, dict[str, Any]]) -> str:
    """One line: the model's mean and best of N on unobserved cells against the nearest-observed-cell baseline."""
    n, mean, best = _unobserved(table)
    nearest = baselines["nearest_observed"]["rows"]["mean_unobserved"][0]
    if mean is None or nearest is None:
        return "unobserved cells: no road to score in the future-observed part of these states"
    word = "above" if mean > nearest else "not above"
    return (
        f"unobserved cells: mean of {n} {mean:.2f}, best of {n} {_cell(best).strip()}; nearest observed cell "
        f"{nearest:.2f}: the model's mean is {word} it"
    )


def side_by_side(result: LogEvaluation, other: LabelledScore) -> list[str]:
    """The drive scored against its own labels and against the learned labeller's road, in two columns."""
    width = 34
    rows: list[tuple[str, float | None, float | None]] = []
    for key, label in (("mean_unobserved", "mean of N, unob."), ("best_unobserved", "best of N, unob.")):
        rows.append((label, _unobserved_value(result.table, key), _unobserved_value(other.table, key)))
    nearest = "nearest observed cell, unob."
    rows.append((nearest, _baseline(result.baselines), _baseline(other.baselines)))
    rows.append(("observed agreement (%)", result.observed_agreement, other.observed_agreement))
    lines = [
        "the same drive against its own labels and against the learned labeller's road (what a drive without "
        "labels would be scored against):",
        f"{'':<{width}}{result.label_source:>16}  {other.label_source}",
    ]
    lines += [f"{label:<{width}}{_cell(a):>16}  {_cell(b).strip()}" for label, a, b in rows]
    if other.label_warning:
        lines.append(f"warning (right column): {other.label_warning}")
    return lines


def _unobserved_value(table: dict[str, Any], key: str) -> float | None:
    col = table["ns"].index(max(table["ns"]))
    value = table["rows"][key][col]
    return float(value) if value is not None else None


def _baseline(baselines: dict[str, dict[str, Any]]) -> float | None:
    value = baselines["nearest_observed"]["rows"]["mean_unobserved"][0]
    return float(value) if value is not None else None
