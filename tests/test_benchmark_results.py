"""The benchmarks' JSON results and the measurements document made from them: a run's figures are written with
their provenance (date, commit, cores and CPU model, the command), the generator turns them into one row each with
the baseline's ratio, and docs/measurements.md is what the committed results make."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

from benchmarks import measurements
from benchmarks._results import RESULTS_DIR, RunRecord, cpu_model, record, take_figures, write_run

README = Path(__file__).resolve().parents[1] / "README.md"


def test_a_run_writes_its_figures_with_their_provenance(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sys, "argv", ["/repo/benchmarks/__main__.py", "sim", "--quick", "--json-out", "out"])
    take_figures()
    record("simulator scans/s", 12.345678, "scans/s", baseline="KISS-ICP on the same scans", baseline_value=24.0)
    record("end error", 0.8, "% of path", baseline="acceptance limit", baseline_value=1.5, note="15 s drive")
    path = write_run(tmp_path, "sim", True, take_figures())
    assert path == tmp_path / "sim.json"
    run = RunRecord.from_json(path.read_text())
    assert run.benchmark == "sim" and run.quick
    assert run.command == "python -m benchmarks sim --quick --json-out out"
    assert run.machine.cores == os.cpu_count() and run.machine.cpu_model == cpu_model() != ""
    assert run.commit != "unknown" and len(run.commit.removesuffix("-dirty")) >= 7
    assert [(f.name, f.value, f.baseline_value) for f in run.figures] == [
        ("simulator scans/s", 12.3457, 24.0),
        ("end error", 0.8, 1.5),
    ]
    assert take_figures() == [] and write_run(tmp_path, "empty", True, []) is None


def test_the_generator_writes_one_row_per_figure_with_the_ratio_and_the_provenance(tmp_path: Path) -> None:
    record("replay insert (sqlite)", 250.0, "samples/s", baseline="in-memory numpy ring", baseline_value=1000.0)
    write_run(tmp_path, "replay", True, take_figures())
    (tmp_path / measurements.NOT_RE_MEASURED).write_text("## Not re-measured\n\n- a figure without a commit\n")
    text = measurements.render(tmp_path)
    [row] = [line for line in text.splitlines() if line.startswith("| replay insert")]
    run = RunRecord.from_json((tmp_path / "replay.json").read_text())
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1:4] == ["250 samples/s", "in-memory numpy ring: 1,000 samples/s", "0.25"]
    assert cells[4:] == [
        run.date,
        f"`{run.commit}`",
        f"{run.machine.cores} cores, {run.machine.cpu_model}",
        f"`{run.command}`",
    ]
    assert text.rstrip().endswith("- a figure without a commit")
    out = tmp_path / "measurements.md"
    assert measurements.main(["--results", str(tmp_path), "--out", str(out), "--check"]) == 1
    assert measurements.main(["--results", str(tmp_path), "--out", str(out)]) == 0
    assert measurements.main(["--results", str(tmp_path), "--out", str(out), "--check"]) == 0


def test_docs_measurements_is_what_the_committed_results_make() -> None:
    for path in RESULTS_DIR.glob("*.json"):
        data = json.loads(path.read_text())
        assert data["commit"] and data["command"] and data["machine"]["cores"] > 0, path.name
    assert measurements.main(["--check"]) == 0, "run python -m benchmarks.measurements"


def test_the_readme_links_the_measurements_instead_of_quoting_them() -> None:
    text = README.read_text()
    assert "docs/measurements.md" in text
    for quoted in ("Measured on", "5 min 47 s", "1.5 steps/s", "mean-of-8 (", "77.9"):
        assert quoted not in text, quoted
