"""Issue 27: `pwm serve` and `pwm run` refuse a non-loopback bind without an API key (one line, exit code 2) and
accept it with a key, `--allow-open` or the setting api.allow_open; and a misspelt setting stops the start-up of
`pwm run`, `pwm serve` and `pwm worker` with one line naming the closest valid key."""

from __future__ import annotations

from pathlib import Path

import pytest

from cli import build_parser, main
from cli.serving_flags import with_serving_flags
from service.http_server import OpenBindError, check_bind, is_loopback
from service.settings import load_settings


@pytest.mark.parametrize(
    ("host", "loopback"),
    [
        ("127.0.0.1", True),
        ("127.8.0.1", True),
        ("::1", True),
        ("[::1]", True),
        ("localhost", True),
        ("0.0.0.0", False),
        ("::", False),
        ("192.168.1.4", False),
        ("robot.local", False),
    ],
)
def test_loopback_is_judged_by_address(host: str, loopback: bool) -> None:
    assert is_loopback(host) is loopback


@pytest.mark.parametrize("command", ["serve", "run"])
def test_an_open_bind_without_a_key_is_one_line_and_exit_2(
    command: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.delenv("PWM_API_KEY", raising=False)
    assert main(["--data-dir", str(tmp_path / "var"), command, "--host", "0.0.0.0", "--port", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.startswith(f"pwm {command}: error: refusing to serve on 0.0.0.0 without an API key")
    assert "PWM_API_KEY" in err and "--allow-open" in err
    assert not (tmp_path / "var").exists()  # refused before opening anything


@pytest.mark.parametrize("command", ["serve", "run"])
@pytest.mark.parametrize(
    ("flags", "env"),
    [
        (["--api-key", "s3cret"], {}),
        (["--allow-open"], {}),
        ([], {"PWM_API_KEY": "s3cret"}),
        ([], {"PWM_API__ALLOW_OPEN": "true"}),
    ],
)
def test_a_key_or_an_explicit_allow_open_lets_it_bind(
    command: str, flags: list[str], env: dict[str, str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("PWM_API_KEY", raising=False)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    args = build_parser().parse_args([command, "--host", "0.0.0.0", *flags])
    settings = with_serving_flags(args, load_settings(data_dir=tmp_path))
    assert settings.api.host == "0.0.0.0"
    check_bind(settings)  # no OpenBindError


def test_the_loopback_default_needs_no_key(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("PWM_API_KEY", raising=False)
    settings = with_serving_flags(build_parser().parse_args(["serve"]), load_settings(data_dir=tmp_path))
    check_bind(settings)
    with pytest.raises(OpenBindError):
        check_bind(settings, host="0.0.0.0")  # pwm run's explicit host is judged, not the setting's


@pytest.mark.parametrize("command", ["run", "serve", "worker"])
@pytest.mark.parametrize("source", ["yaml", "env"])
def test_a_misspelt_setting_stops_start_up_naming_the_closest(
    command: str,
    source: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    argv = ["--data-dir", str(tmp_path / "var")]
    if source == "yaml":
        config = tmp_path / "pwm.yaml"
        config.write_text("worldmodel:\n  stpes: 100\n")
        argv += ["--config", str(config)]
        wanted = f"unknown setting worldmodel.stpes in {config}; did you mean worldmodel.steps?"
    else:
        monkeypatch.setenv("PWM_WORLDMODEL__STPES", "100")
        wanted = "unknown setting PWM_WORLDMODEL__STPES in the environment; did you mean PWM_WORLDMODEL__STEPS?"
    assert main([*argv, command]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"pwm: error: {wanted}"
    assert not (tmp_path / "var").exists()  # nothing started
