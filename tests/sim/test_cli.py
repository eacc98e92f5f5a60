"""``pwm simulate``: one summary line or one JSON object; bad input gives one line and exit code 2."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cli import main

FAST = ["--duration", "0.5", "--size", "300", "--columns", "360", "--beams", "16", "--moving-cars", "2"]


def test_simulate_prints_a_json_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "drive.mcap"
    code = main(
        ["--data-dir", str(tmp_path), "simulate", "--out", str(out), "--seed", "4", "--world", "rural", "--json", *FAST]
    )
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 5 and summary["path_length_m"] > 1.0
    assert summary["points_per_frame"] > 1000 and summary["seconds"] > 0
    assert out.stat().st_size == summary["bytes"]
    assert not list(tmp_path.glob(".*.partial"))


def test_simulate_prints_one_line_without_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["--data-dir", str(tmp_path), "simulate", "--out", str(tmp_path / "a.mcap"), *FAST])
    lines = capsys.readouterr().out.strip().splitlines()
    assert code == 0 and len(lines) == 1 and "5 scans" in lines[0]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--beams", "2"], "beams"),
        (["--hz", "0"], "hz"),
        (["--duration", "-3"], "duration"),
        (["--world", "moon"], "invalid choice"),
        (["--seed", "x"], "invalid int"),
        (["--columns", "10"], "columns"),
    ],
)
def test_invalid_arguments_give_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    out = tmp_path / "x.mcap"
    try:
        code = main(["--data-dir", str(tmp_path), "simulate", "--out", str(out), *args])
    except SystemExit as exc:  # argparse's own usage errors
        code = int(exc.code or 0)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and message in err[0]
    assert not out.exists()


@pytest.mark.parametrize("where", ["missing_dir", "is_a_file_parent", "is_a_dir"])
def test_unwritable_output_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str], where: str) -> None:
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    out = {
        "missing_dir": tmp_path / "nope" / "a.mcap",
        "is_a_file_parent": blocker / "a.mcap",
        "is_a_dir": tmp_path,
    }[where]
    code = main(["--data-dir", str(tmp_path), "simulate", "--out", str(out), *FAST])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and str(out.parent if where != "is_a_dir" else out) in err[0]
