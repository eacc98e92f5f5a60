"""The compose stack as deployed, without a container engine (issue 27): docker/compose.yaml is read, each service's
command runs as a real subprocess with that service's environment (the compose file's own variables interpolated)
mapped onto a real PostgreSQL database and a shared data folder, and each service's health check runs as the
container would run it. A fresh stack must answer at once with the shipped base model, the bootstrap service must
queue the simulated drives, and the worker's check must pass while it runs and fail once it stops."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest
import yaml
from sqlalchemy import create_engine, text

from service.base_models import WORLD_MODEL, default_base_dir, read_manifest

REPO = Path(__file__).resolve().parents[2]
COMPOSE = REPO / "docker" / "compose.yaml"
BIN = Path(sys.executable).parent
COMPOSE_PORT = "8000"
API_KEY = "compose-test-key"
# The test's own choices on top of the compose environment, so the stack starts in seconds on two cores: one short
# bootstrap drive instead of three, no training rounds (the health checks are under test, not the loop), and the
# PyTorch backend, which serves the base model without first exporting it to ONNX (tested in tests/worldmodel).
FAST = {
    "PWM_SCHEDULER__BOOTSTRAP_LOGS": "1",
    "PWM_SCHEDULER__BOOTSTRAP_DURATION_S": "1",
    "PWM_SCHEDULER__ENABLED": "false",
    "PWM_INFERENCE__BACKEND": "pytorch",
    "OMP_NUM_THREADS": "1",
}
_VARIABLE = re.compile(r"\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:\?|:-)(?P<arg>[^}]*))?\}")


class MissingVariableError(Exception):
    """A ``${NAME:?message}`` whose variable is unset or empty: compose refuses the whole file."""


def interpolate(value: str, env: Mapping[str, str]) -> str:
    """Compose's variable interpolation for the forms the file uses: ``${NAME}``, ``${NAME:-default}`` and
    ``${NAME:?message}``."""

    def one(match: re.Match[str]) -> str:
        name, op, arg = match.group("name"), match.group("op"), match.group("arg")
        got = env.get(name, "")
        if op == ":?" and not got:
            raise MissingVariableError(f"{name}: {arg}")
        return got or (arg if op == ":-" else "")

    return _VARIABLE.sub(one, value)


def _services() -> dict[str, Any]:
    return dict(yaml.safe_load(COMPOSE.read_text())["services"])


def _free_port() -> str:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return str(sock.getsockname()[1])


class Host:
    """Where the containers' paths and addresses land on this machine."""

    def __init__(self, database_url: str, data_dir: Path, user_env: Mapping[str, str]) -> None:
        self.database_url, self.data_dir, self.port = database_url, data_dir, _free_port()
        self.user_env = dict(user_env)  # what the deploying user exports (compose interpolates from it)

    def argv(self, command: list[str]) -> list[str]:
        """A container's command line here: ``pwm`` from this environment, the API's port a free one."""
        mapped = [str(BIN / "pwm") if part == "pwm" else part for part in command]
        return [
            self.port if part == COMPOSE_PORT else part.replace(f":{COMPOSE_PORT}/", f":{self.port}/")
            for part in mapped
        ]

    def env(self, service: dict[str, Any]) -> dict[str, str]:
        base = {k: v for k, v in os.environ.items() if not k.startswith("PWM_")}  # none of the suite's own
        env = {k: interpolate(str(v), self.user_env) for k, v in service.get("environment", {}).items()}
        assert env.pop("PWM_DATABASE_URL").startswith("postgresql+psycopg://")
        assert env.pop("PWM_DATA_DIR") == "/var/lib/pwm"
        env.update(PWM_DATABASE_URL=self.database_url, PWM_DATA_DIR=str(self.data_dir))
        return {**base, **env, **FAST, "PATH": f"{BIN}{os.pathsep}{base.get('PATH', '')}"}

    def start(self, name: str, log_dir: Path) -> subprocess.Popen[bytes]:
        service = _services()[name]
        out = (log_dir / f"{name}.log").open("wb")
        return subprocess.Popen(self.argv(service["command"]), env=self.env(service), stdout=out, stderr=out)

    def healthcheck(self, name: str) -> subprocess.CompletedProcess[str]:
        """The service's compose health check, run once as Docker runs it in that container."""
        service = _services()[name]
        test = service["healthcheck"]["test"]
        assert test[0] == "CMD", test
        timeout = _seconds(service["healthcheck"]["timeout"])
        return subprocess.run(
            self.argv(test[1:]), env=self.env(service), capture_output=True, text=True, timeout=timeout * 3
        )


def _seconds(value: object) -> float:
    return float(str(value).rstrip("s"))


def _wait_healthy(host: Host, name: str, procs: dict[str, subprocess.Popen[bytes]], logs: Path) -> None:
    """Run the service's check until it passes, for as long as Docker would before calling it unhealthy (its start
    period, then its retries); checked back to back here, so a healthy service passes within seconds."""
    check = _services()[name]["healthcheck"]
    timeout = _seconds(check["start_period"]) + check["retries"] * _seconds(check["interval"])
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert procs[name].poll() is None, f"{name} exited with {procs[name].returncode}: {_tail(logs, name)}"
        if host.healthcheck(name).returncode == 0:
            return
        time.sleep(0.5)
    raise AssertionError(f"{name} not healthy after {timeout:.0f} s: {_tail(logs, name)}")


def _tail(logs: Path, name: str) -> str:
    return (logs / f"{name}.log").read_text(errors="replace")[-2000:]


def _get(host: Host, path: str) -> tuple[int, dict[str, Any]]:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{host.port}{path}", timeout=10) as response:
            return response.status, json.loads(response.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


def _post(host: Host, path: str, key: str | None) -> int:
    headers = {"X-API-Key": key} if key else {}
    request = urllib.request.Request(f"http://127.0.0.1:{host.port}{path}", method="POST", headers=headers)
    try:
        with urllib.request.urlopen(request, timeout=10) as response:
            return int(response.status)
    except urllib.error.HTTPError as exc:
        return int(exc.code)


def test_compose_refuses_to_start_without_an_api_key() -> None:
    api = _services()["api"]
    with pytest.raises(MissingVariableError, match="PWM_API_KEY"):
        {k: interpolate(str(v), {}) for k, v in api["environment"].items()}
    assert interpolate(str(api["environment"]["PWM_API_KEY"]), {"PWM_API_KEY": "k"}) == "k"
    assert api["command"][api["command"].index("--host") + 1] == "0.0.0.0"  # the reason it needs one


def test_a_fresh_stack_answers_with_the_base_model_and_the_worker_checks_itself(pg_url: str, tmp_path: Path) -> None:
    services = _services()
    assert {"migrate", "bootstrap", "api", "worker"} <= set(services)
    assert services["worker"]["healthcheck"]["test"] == ["CMD", "pwm", "worker", "--check"]
    host = Host(pg_url, tmp_path / "var", {"PWM_API_KEY": API_KEY})
    logs = tmp_path / "logs"
    logs.mkdir()
    base_version = next(m.version for m in read_manifest(default_base_dir()).models if m.kind == WORLD_MODEL)

    # pwm serve on 0.0.0.0 with the key left out of its environment: refused at once, in one line, exit code 2
    # (run beside the migration, to keep the test short).
    open_env = {k: v for k, v in host.env(services["api"]).items() if k != "PWM_API_KEY"}
    refused = subprocess.Popen(
        host.argv(services["api"]["command"]), env=open_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    migrate = subprocess.run(
        host.argv(services["migrate"]["command"]), env=host.env(services["migrate"]), capture_output=True, text=True
    )
    assert migrate.returncode == 0, migrate.stderr
    _, refusal = refused.communicate(timeout=30)
    assert refused.returncode == 2 and refusal.strip().count("\n") == 0, refusal
    assert "refusing to serve on 0.0.0.0 without an API key" in refusal
    procs: dict[str, subprocess.Popen[bytes]] = {}
    try:
        # After migrate: the API and the one-shot bootstrap at once; the worker once the API is healthy.
        procs["api"] = host.start("api", logs)
        procs["bootstrap"] = host.start("bootstrap", logs)
        _wait_healthy(host, "api", procs, logs)
        status, ready = _get(host, "/readyz")
        assert (status, ready.get("model_version")) == (200, base_version), ready
        assert _post(host, f"/v1/models/{base_version}/promote", key=None) == 401
        assert _post(host, f"/v1/models/{base_version}/promote", key=API_KEY) == 200

        procs["worker"] = host.start("worker", logs)
        _wait_healthy(host, "worker", procs, logs)

        assert procs["bootstrap"].wait(timeout=90) == 0, _tail(logs, "bootstrap")
        engine = create_engine(pg_url)
        try:
            with engine.connect() as conn:
                queued = conn.execute(text("SELECT count(*) FROM jobs WHERE kind = 'ingest'")).scalar_one()
        finally:
            engine.dispose()
        assert queued == 1  # the bootstrap drive, for the worker

        procs["worker"].send_signal(signal.SIGTERM)
        assert procs["worker"].wait(timeout=30) == 0, _tail(logs, "worker")
        stopped = host.healthcheck("worker")
        assert stopped.returncode == 1 and stopped.stderr.strip().startswith("no worker heartbeat at ")
        assert host.healthcheck("api").returncode == 0  # the API's check never read the worker's state
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in procs.values():
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
