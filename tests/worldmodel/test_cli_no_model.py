"""The commands that look the promoted world model up, run in a data folder whose database does not exist yet:
the answer is the one-line "no promoted world model" (exit code 2), not a missing-table traceback."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cli import main


def _fresh(data_dir: Path) -> Path:
    folder = data_dir / "fresh"  # not even created: the command makes it and its database
    assert not folder.exists()
    return folder


def _one_line_no_model(err: str) -> None:
    assert "Traceback" not in err and "sqlite3" not in err and "no such table" not in err
    errors = [line for line in err.strip().splitlines() if "error:" in line]
    assert len(errors) == 1 and "no promoted world model" in errors[0]


def test_sample_in_a_fresh_data_folder_says_no_model_yet(data_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    state = data_dir / "state.npy"
    np.save(state, np.zeros((3, 64, 64), np.float32))
    argv = ["--data-dir", str(_fresh(data_dir)), "sample", "--input", str(state), "--out", str(data_dir / "o.npy")]
    assert main(argv) == 2
    _one_line_no_model(capsys.readouterr().err)
    assert not (data_dir / "o.npy").exists()


@pytest.mark.parametrize("with_log", [False, True], ids=["buffer", "log"])
def test_evaluate_in_a_fresh_data_folder_says_no_model_yet(
    data_dir: Path, capsys: pytest.CaptureFixture[str], with_log: bool
) -> None:
    log = data_dir / "drive.mcap"
    log.write_bytes(b"the model is looked up before the log is read")
    extra = ["--log", str(log)] if with_log else []
    assert main(["--data-dir", str(_fresh(data_dir)), "evaluate", *extra]) == 2
    _one_line_no_model(capsys.readouterr().err)
