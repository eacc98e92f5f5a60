"""The benchmarks' JSON results: each figure a benchmark reports, beside its baseline from the same run, with where
it was measured (date, commit, machine, the exact command).

A benchmark calls :func:`record` for each headline figure as it prints it; ``python -m benchmarks NAME --json-out
DIR`` (or ``PWM_BENCH_JSON_OUT=DIR``) writes them to ``DIR/NAME.json`` when the benchmark ends. The figures are
kept in the process until then, so a benchmark that records nothing writes nothing. ``benchmarks.measurements``
turns the files into ``docs/measurements.md``. Provenance is part of each file because a figure from this kind of
box means little without it: the same benchmark gives different figures on a quiet and a shared machine.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import platform
import shlex
import subprocess
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
RESULTS_DIR = REPO / "benchmarks" / "results"
SCHEMA = 1


@dataclass(frozen=True)
class Figure:
    """One measured figure and the baseline it is read against (measured in the same run, or a fixed target)."""

    name: str
    value: float
    unit: str
    baseline_name: str
    baseline_value: float | None
    baseline_unit: str
    note: str = ""


@dataclass(frozen=True)
class Machine:
    cores: int
    cpu_model: str
    python: str

    @classmethod
    def here(cls) -> Machine:
        return cls(os.cpu_count() or 0, cpu_model(), platform.python_version())


@dataclass
class RunRecord:
    """What one benchmark run writes: its figures and their provenance."""

    benchmark: str
    quick: bool
    date: str
    commit: str
    command: str
    machine: Machine
    figures: list[Figure] = field(default_factory=list)
    schema: int = SCHEMA

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1, sort_keys=True) + "\n"

    @classmethod
    def from_json(cls, text: str) -> RunRecord:
        data: dict[str, Any] = json.loads(text)
        if data.get("schema") != SCHEMA:
            raise ValueError(f"benchmark result schema {data.get('schema')!r}, expected {SCHEMA}")
        machine = Machine(**data.pop("machine"))
        figures = [Figure(**f) for f in data.pop("figures")]
        return cls(machine=machine, figures=figures, **data)


_figures: list[Figure] = []


def record(
    name: str,
    value: float,
    unit: str,
    *,
    baseline: str,
    baseline_value: float | None,
    baseline_unit: str | None = None,
    note: str = "",
) -> None:
    """Keep one figure of the running benchmark (written by :func:`write_run`)."""
    _figures.append(
        Figure(name, round(float(value), 4), unit, baseline, _rounded(baseline_value), baseline_unit or unit, note)
    )


def _rounded(value: float | None) -> float | None:
    return None if value is None else round(float(value), 4)


def current_figures() -> list[Figure]:
    """The figures recorded since the last :func:`take_figures`, left in place (a benchmark rendering its own
    document from what it recorded)."""
    return list(_figures)


def take_figures() -> list[Figure]:
    """The figures recorded since the last call, cleared (one benchmark's worth)."""
    taken = list(_figures)
    _figures.clear()
    return taken


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (Linux), else what the platform module says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def git_commit() -> str:
    """The short commit the benchmark ran at, with ``-dirty`` when tracked files had changes."""
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO, capture_output=True, text=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return f"{commit}-dirty" if dirty else commit


def command_line() -> str:
    """The command as it was typed (``python -m benchmarks ...``), for the table's "command" column."""
    args = sys.argv[1:]
    main = sys.argv[0]
    module = "benchmarks" if main.endswith("__main__.py") else Path(main).stem
    return shlex.join(["python", "-m", module if module == "benchmarks" else f"benchmarks.{module}", *args])


def run_record(benchmark: str, quick: bool, figures: list[Figure]) -> RunRecord:
    """``figures`` with where they were measured: this commit, machine and command, today."""
    return RunRecord(
        benchmark=benchmark,
        quick=quick,
        date=dt.datetime.now(dt.UTC).strftime("%Y-%m-%d"),
        commit=git_commit(),
        command=command_line(),
        machine=Machine.here(),
        figures=figures,
    )


def write_run(out_dir: Path, benchmark: str, quick: bool, figures: list[Figure]) -> Path | None:
    """``out_dir/<benchmark>.json`` with ``figures`` and where they were measured (None: nothing recorded)."""
    if not figures:
        return None
    run = run_record(benchmark, quick, figures)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{benchmark}.json"
    path.write_text(run.to_json())
    return path
