"""Settings that are each valid but together would stop the service doing its job are refused at start-up."""

from __future__ import annotations

from pathlib import Path

import pytest

from cli import main
from service.settings import SettingConflictError, load_settings


def test_no_validation_split_is_refused_while_rounds_would_be_promoted(tmp_path: Path) -> None:
    with pytest.raises(SettingConflictError, match=r"replay\.val_fraction 0 .* never promoted without a validation"):
        load_settings(data_dir=tmp_path, replay={"val_fraction": 0.0})
    assert load_settings(data_dir=tmp_path, replay={"val_fraction": 0.05}).replay.val_fraction == 0.05


def test_no_validation_split_is_allowed_with_the_policy_off(tmp_path: Path) -> None:
    settings = load_settings(data_dir=tmp_path, replay={"val_fraction": 0.0}, scheduler={"enabled": False})
    assert (settings.replay.val_fraction, settings.scheduler.enabled) == (0.0, False)


def test_the_cli_says_why_in_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("PWM_REPLAY__VAL_FRACTION", "0")
    assert main(["--data-dir", str(tmp_path), "inspect", str(tmp_path / "absent.mcap")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("pwm: error: replay.val_fraction 0 holds no log out for validation") and "\n" not in err
