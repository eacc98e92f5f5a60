"""There is no Docker engine on the development machines, so the container files are checked for what can go
wrong without one: every command they run is a real `pwm` command line, every environment variable they set is
a real setting, the health checks hit real routes, and the compose start order is readiness-gated."""

from __future__ import annotations

import re
import shlex
from pathlib import Path
from typing import Any

import pytest
import yaml

from cli import build_parser
from service.settings import load_settings

DOCKER = Path(__file__).resolve().parents[2] / "docker"


def _compose() -> dict[str, Any]:
    return dict(yaml.safe_load((DOCKER / "compose.yaml").read_text()))


def _dockerfile() -> str:
    return (DOCKER / "Dockerfile").read_text()


def _json_instruction(name: str) -> list[str]:
    match = re.search(rf"^{name}\s+(\[.*\])\s*$", _dockerfile(), re.MULTILINE)
    assert match, f"no exec-form {name} in the Dockerfile"
    return list(yaml.safe_load(match.group(1)))


def _parses(argv: list[str]) -> None:
    assert argv[0] == "pwm", argv
    build_parser().parse_args(argv[1:])  # argparse exits (SystemExit 2) on anything it does not know


def test_the_image_command_and_health_check_are_real() -> None:
    _parses(_json_instruction("CMD"))
    text = _dockerfile()
    assert "torch==2.13.0" in text and "download.pytorch.org/whl/cpu" in text
    assert re.search(r"^USER\s+10001\s*$", text, re.MULTILINE), "runs as the unprivileged uid"
    health = re.search(r"HEALTHCHECK .*\n\s*CMD (\[.*\])", text)
    assert health and "http://127.0.0.1:8000/healthz" in yaml.safe_load(health.group(1))


def test_every_compose_command_is_a_pwm_command_line() -> None:
    services = _compose()["services"]
    commands = {name: svc["command"] for name, svc in services.items() if name != "db"}
    assert set(commands) == {"migrate", "bootstrap", "api", "worker"}
    for argv in commands.values():
        _parses(argv if isinstance(argv, list) else shlex.split(argv))


def test_compose_environment_names_real_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    services = _compose()["services"]
    for name in ("migrate", "api", "worker"):
        env = {k: str(v) for k, v in services[name]["environment"].items()}
        for key, value in env.items():
            monkeypatch.setenv(key, value)
        settings = load_settings()  # extra="forbid": an unknown PWM_ section or key would fail here
        assert settings.resolved_database_url == env["PWM_DATABASE_URL"]
        assert str(settings.data_dir) == env["PWM_DATA_DIR"]
        for key in env:
            monkeypatch.delenv(key)


def test_compose_start_order_is_gated_on_readiness() -> None:
    services = _compose()["services"]
    assert services["db"]["healthcheck"]["test"][0] in ("CMD", "CMD-SHELL")
    assert services["migrate"]["depends_on"]["db"]["condition"] == "service_healthy"
    for name in ("api", "worker"):
        assert services[name]["depends_on"]["migrate"]["condition"] == "service_completed_successfully"
    assert services["worker"]["depends_on"]["api"]["condition"] == "service_healthy"
    assert "http://127.0.0.1:8000/healthz" in services["api"]["healthcheck"]["test"]
    # API and worker share blobs, uploads and checkpoints; PostgreSQL keeps its data on a volume.
    assert services["api"]["volumes"] == services["worker"]["volumes"]
    assert any(v.endswith(":/var/lib/postgresql/data") for v in services["db"]["volumes"])
