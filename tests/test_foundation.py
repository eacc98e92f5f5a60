"""The foundation: settings precedence, the grid convention, the CLI's one-line errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cli import main
from perception.grid import Channel, GridSpec, empty_state
from replay.db import make_engine, redact_url
from replay.errors import DatabaseUnavailableError
from service.settings import load_settings


def test_point_ten_metres_ahead_lands_32_cells_above_centre() -> None:
    grid = GridSpec(256, 80.0)
    rows, cols, inside = grid.cells(np.array([[10.0, 0.0], [0.0, 10.0], [0.0, 0.0]]))
    assert inside.all()
    assert (rows[0], cols[0]) == (96, 128)
    assert (rows[1], cols[1]) == (128, 96)  # left of the ego is left in the picture
    assert (rows[2], cols[2]) == (128, 128)
    assert grid.cell_m == pytest.approx(0.3125)


def test_points_outside_the_square_are_flagged() -> None:
    rows, cols, inside = GridSpec(64, 80.0).cells(np.array([[40.1, 0.0], [-39.9, 39.9]]))
    assert inside.tolist() == [False, True]


def test_cell_centres_round_trip_to_their_own_cells() -> None:
    grid = GridSpec(64, 80.0)
    centres = grid.cell_centres().reshape(-1, 2)
    rows, cols, inside = grid.cells(centres)
    assert inside.all()
    expected_rows, expected_cols = np.divmod(np.arange(64 * 64), 64)
    assert np.array_equal(rows, expected_rows) and np.array_equal(cols, expected_cols)


def test_empty_state_is_unseen_everywhere() -> None:
    state = empty_state(GridSpec(64))
    assert np.all(state[Channel.ROAD] == 0.5) and np.all(state[Channel.OBSERVED] == 0)


def test_grid_refuses_unsupported_sizes() -> None:
    with pytest.raises(ValueError, match="grid size"):
        GridSpec(100)


def test_env_overrides_yaml_and_yaml_overrides_defaults(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    config = tmp_path / "pwm.yaml"
    config.write_text("data_dir: /from/yaml\nperception:\n  grid_size: 256\n  stride_m: 3.0\n")
    monkeypatch.setenv("PWM_PERCEPTION__STRIDE_M", "2.5")
    settings = load_settings(config)
    assert settings.data_dir == Path("/from/yaml")
    assert settings.perception.grid_size == 256
    assert settings.perception.stride_m == 2.5
    assert settings.resolved_database_url == "sqlite:////from/yaml/pwm.db"


def test_database_url_from_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PWM_DATABASE_URL", "postgresql+psycopg://u:secret@h/db")
    assert load_settings().resolved_database_url == "postgresql+psycopg://u:secret@h/db"


def test_unreachable_database_names_url_without_password() -> None:
    url = "postgresql+psycopg://someone:hunter2@127.0.0.1:1/nowhere"
    with pytest.raises(DatabaseUnavailableError) as info:
        make_engine(url)
    assert "hunter2" not in str(info.value)
    assert "someone:***@127.0.0.1:1/nowhere" in str(info.value)
    assert redact_url(url) == "postgresql+psycopg://someone:***@127.0.0.1:1/nowhere"


def test_cli_unknown_command_is_one_line_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["no-such-command"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "invalid choice" in err


def test_cli_bad_setting_is_one_line_exit_2(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("PWM_PERCEPTION__GRID_SIZE", "100")
    assert main(["version"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "perception.grid_size" in err


@pytest.mark.parametrize(
    ("variable", "value"),
    [
        ("PWM_PSEUDO_GT__STRUCTURE_RESTARTS", "0"),
        ("PWM_PSEUDO_GT__TEXTURE_EMA", "1.0"),
        ("PWM_PSEUDO_GT__TEXTURE_EMA", "-0.1"),
        ("PWM_PSEUDO_GT__TEXTURE_SELECT_EVERY", "-5"),
    ],
)
def test_stage1_guard_settings_refuse_values_out_of_range(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], variable: str, value: str
) -> None:
    monkeypatch.setenv(variable, value)
    assert main(["version"]) == 2
    err = capsys.readouterr().err.strip()
    name = variable.removeprefix("PWM_PSEUDO_GT__").lower()
    assert len(err.splitlines()) == 1 and f"pseudo_gt.{name}" in err


def test_stage1_guard_settings_accept_their_edges(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PWM_PSEUDO_GT__STRUCTURE_RESTARTS", "1")
    monkeypatch.setenv("PWM_PSEUDO_GT__TEXTURE_EMA", "0.999")
    monkeypatch.setenv("PWM_PSEUDO_GT__TEXTURE_SELECT_EVERY", "0")
    pseudo_gt = load_settings().pseudo_gt
    assert (pseudo_gt.structure_restarts, pseudo_gt.texture_ema, pseudo_gt.texture_select_every) == (1, 0.999, 0)
