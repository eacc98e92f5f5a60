"""There is no Docker engine on the development machines, so the container files are checked for what can go
wrong without one: every command they run is a real `pwm` command line, every environment variable they set is
a real setting, the health checks hit real routes, the compose start order is readiness-gated, the pwm containers
share no volume, and the proxy routes to both API replicas."""

from __future__ import annotations

import re
import shlex
import tomllib
from pathlib import Path
from typing import Any

import pytest
import yaml

from cli import build_parser
from tests.docker.compose_file import COMPOSE, MissingVariableError, interpolate
from tests.docker.deployed_settings import settings_from_env

DOCKER = Path(__file__).resolve().parents[2] / "docker"
API_REPLICAS = ("api-a", "api-b")
PWM_SERVICES = ("migrate", "bootstrap", *API_REPLICAS, "worker")
USER_ENV = {"PWM_API_KEY": "k", "PWM_STORAGE__SECRET_ACCESS_KEY": "s"}  # what the deploying user exports


def _compose() -> dict[str, Any]:
    return dict(yaml.safe_load(COMPOSE.read_text()))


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


def test_the_image_holds_every_package_pwm_installs() -> None:
    """`pip install .` in the image installs the packages of pyproject.toml's packages.find that were copied in: a
    package left out of the COPY lines is missing from the image, and `pwm` fails on its first import of it."""
    find = tomllib.loads((DOCKER.parent / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]
    packages = {pattern.rstrip("*") for pattern in find["include"]}
    copied = dict(re.findall(r"^COPY\s+(\S+)\s+\./(\S+)\s*$", _dockerfile(), re.MULTILINE))
    assert {name for name, dest in copied.items() if name == dest} == packages


def test_every_compose_command_is_a_pwm_command_line() -> None:
    services = _compose()["services"]
    commands = {name: svc["command"] for name, svc in services.items() if svc["image"] == "pwm:cpu"}
    assert set(commands) == {"migrate", "bootstrap", "api-a", "api-b", "worker"}
    for argv in commands.values():
        _parses(argv if isinstance(argv, list) else shlex.split(argv))


def test_compose_environment_names_real_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    services = _compose()["services"]
    for name in PWM_SERVICES:
        env = {k: interpolate(str(v), USER_ENV) for k, v in services[name]["environment"].items()}
        settings = settings_from_env(env, monkeypatch)  # strict names: an unknown PWM_ variable fails here
        assert settings.resolved_database_url == env["PWM_DATABASE_URL"]
        assert str(settings.data_dir) == env["PWM_DATA_DIR"]
        # Every pwm container reads the bucket the s3 service serves, with the identity it was started with.
        s3 = services["s3"]
        s3_env = {k: interpolate(str(v), USER_ENV) for k, v in s3["environment"].items()}
        assert settings.storage.url == f"s3://{_flag(s3['command'], '-bucket')}/data"
        assert settings.storage.endpoint_url == f"http://s3:{_flag(s3['command'], '-s3.port')}"
        assert settings.storage.access_key_id == s3_env["AWS_ACCESS_KEY_ID"]
        assert settings.storage.secret_access_key.get_secret_value() == s3_env["AWS_SECRET_ACCESS_KEY"]


def test_compose_start_order_is_gated_on_readiness() -> None:
    services = _compose()["services"]
    for name in ("db", "s3"):
        assert services[name]["healthcheck"]["test"][0] in ("CMD", "CMD-SHELL")
    assert services["migrate"]["depends_on"]["db"]["condition"] == "service_healthy"
    for name in ("api-a", "bootstrap"):
        assert services[name]["depends_on"]["migrate"]["condition"] == "service_completed_successfully"
        assert services[name]["depends_on"]["s3"]["condition"] == "service_healthy"
    # One replica registers the base models on an empty registry; the other and the worker start after it.
    for name in ("api-b", "worker"):
        assert services[name]["depends_on"] == {"api-a": {"condition": "service_healthy"}}
    assert services["proxy"]["depends_on"] == {name: {"condition": "service_healthy"} for name in API_REPLICAS}
    for name in API_REPLICAS:
        assert "http://127.0.0.1:8000/healthz" in services[name]["healthcheck"]["test"]


def test_pwm_containers_share_no_volume() -> None:
    """Nothing but PostgreSQL and the bucket is shared: each pwm container's /var/lib/pwm is the image's own
    anonymous volume, and only the database and the object store keep named volumes."""
    compose = _compose()
    services = compose["services"]
    for name in PWM_SERVICES:
        assert "volumes" not in services[name], name
    assert 'VOLUME ["/var/lib/pwm"]' in _dockerfile()
    assert set(compose["volumes"]) == {"pgdata", "s3data"}
    assert services["db"]["volumes"] == ["pgdata:/var/lib/postgresql/data"]
    assert services["s3"]["volumes"] == [f"s3data:{_flag(services['s3']['command'], '-dir')}"]


def test_two_api_replicas_behind_a_proxy_that_routes_to_both() -> None:
    services = _compose()["services"]
    replicas = {name: services[name] for name in API_REPLICAS}
    assert replicas["api-a"]["command"] == replicas["api-b"]["command"]
    assert replicas["api-a"]["environment"] == replicas["api-b"]["environment"]
    assert all("ports" not in svc for svc in replicas.values())  # reached through the proxy only
    proxy = services["proxy"]
    assert proxy["ports"] == ["8000:8000"]
    (mount,) = proxy["volumes"]
    source, target, mode = mount.split(":")
    assert (target, mode) == ("/etc/nginx/conf.d/default.conf", "ro")
    conf = (DOCKER / source).read_text()
    upstreams = dict(re.findall(r"upstream\s+(\w+)\s*\{([^}]*)\}", conf))
    ((name, body),) = upstreams.items()
    servers = re.findall(r"^\s*server\s+([\w.-]+:\d+)", body, re.MULTILINE)
    port = replicas["api-a"]["command"][replicas["api-a"]["command"].index("--port") + 1]
    assert servers == [f"{replica}:{port}" for replica in API_REPLICAS]
    assert re.search(rf"proxy_pass\s+http://{name};", conf)
    assert re.search(r"^\s*listen\s+8000;", conf, re.MULTILINE)
    # The API answers oversized uploads itself (413, a problem document); nginx must not cut them at 1 MiB first.
    assert re.search(r"client_max_body_size\s+0;", conf) and re.search(r"proxy_request_buffering\s+off;", conf)


def test_compose_refuses_to_start_without_the_secrets() -> None:
    compose = COMPOSE.read_text()
    for name in ("PWM_API_KEY", "PWM_STORAGE__SECRET_ACCESS_KEY"):
        with pytest.raises(MissingVariableError, match=name):
            interpolate(compose, {k: v for k, v in USER_ENV.items() if k != name})
    interpolate(compose, USER_ENV)  # with both, nothing else is required
    for name in API_REPLICAS:
        command = _compose()["services"][name]["command"]
        assert command[command.index("--host") + 1] == "0.0.0.0"  # the reason the API needs its key


def _flag(command: list[str], flag: str) -> str:
    """The value of ``-flag=value`` in a command line."""
    (value,) = [part.split("=", 1)[1] for part in command if part.startswith(f"{flag}=")]
    return value
