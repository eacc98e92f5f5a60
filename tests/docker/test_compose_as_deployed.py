"""The compose stack as deployed, without a container engine (issues 27 and 30): docker/compose.yaml is read, each pwm
service's command runs as a real subprocess with that service's environment (the compose file's own variables
interpolated), mapped onto a real PostgreSQL database, the session's real SeaweedFS bucket, and a data folder of
its own per service, and each service's health check runs as the container would run it. A fresh stack must answer
at once with the shipped base model on both API replicas, the bootstrap service must queue the simulated drives,
and the worker's check must pass while it runs and fail once it stops. (The proxy in front of the replicas is
nginx, not run here: tests/docker/test_container_files.py checks that its configuration routes to both. All the
folders are on one machine here, so this does not show that nothing crosses between them; the multi-host tests
do.)"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

from sqlalchemy import create_engine, text

from service.base_models import WORLD_MODEL, default_base_dir, read_manifest
from storage.seaweedfs import SeaweedServer
from tests.api.conftest import free_port
from tests.docker.compose_file import interpolate
from tests.docker.compose_file import services as _services

BIN = Path(sys.executable).parent
COMPOSE_PORT = "8000"
COMPOSE_S3 = ("s3://pwm/data", "http://s3:8333")  # the bucket and endpoint the pwm services are given
API_KEY = "compose-test-key"
API_REPLICAS = ("api-a", "api-b")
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


class Host:
    """Where the containers' paths and addresses land on this machine: each service its own data folder (its
    container's /var/lib/pwm), each API replica its own free port, the s3 service the session's SeaweedFS."""

    def __init__(self, database_url: str, root: Path, s3: SeaweedServer, s3_url: str, api_key: str) -> None:
        self.database_url, self.root, self.s3_url, self.endpoint_url = database_url, root, s3_url, s3.endpoint_url
        self.ports = {name: str(free_port()) for name in API_REPLICAS}
        # What the deploying user exports (compose interpolates from it): the key, and the bucket's identity.
        self.user_env = {
            "PWM_API_KEY": api_key,
            "PWM_STORAGE__ACCESS_KEY_ID": s3.access_key_id,
            "PWM_STORAGE__SECRET_ACCESS_KEY": s3.secret_access_key,
        }

    def data_dir(self, name: str) -> Path:
        return self.root / name

    def argv(self, name: str, command: list[str]) -> list[str]:
        """A container's command line here: ``pwm`` from this environment, an API replica's port its own."""
        mapped = [str(BIN / "pwm") if part == "pwm" else part for part in command]
        port = self.ports.get(name, COMPOSE_PORT)
        return [port if part == COMPOSE_PORT else part.replace(f":{COMPOSE_PORT}/", f":{port}/") for part in mapped]

    def env(self, name: str) -> dict[str, str]:
        base = {k: v for k, v in os.environ.items() if not k.startswith("PWM_")}  # none of the suite's own
        env = {k: interpolate(str(v), self.user_env) for k, v in _services()[name].get("environment", {}).items()}
        assert env.pop("PWM_DATABASE_URL").startswith("postgresql+psycopg://")
        assert env.pop("PWM_DATA_DIR") == "/var/lib/pwm"
        assert (env.pop("PWM_STORAGE__URL"), env.pop("PWM_STORAGE__ENDPOINT_URL")) == COMPOSE_S3
        env.update(
            PWM_DATABASE_URL=self.database_url,
            PWM_DATA_DIR=str(self.data_dir(name)),
            PWM_STORAGE__URL=self.s3_url,
            PWM_STORAGE__ENDPOINT_URL=self.endpoint_url,
        )
        return {**base, **env, **FAST, "PATH": f"{BIN}{os.pathsep}{base.get('PATH', '')}"}

    def start(self, name: str, log_dir: Path) -> subprocess.Popen[bytes]:
        out = (log_dir / f"{name}.log").open("wb")
        command = self.argv(name, _services()[name]["command"])
        return subprocess.Popen(command, env=self.env(name), stdout=out, stderr=out)

    def healthcheck(self, name: str) -> subprocess.CompletedProcess[str]:
        """The service's compose health check, run once as Docker runs it in that container."""
        check = _services()[name]["healthcheck"]
        assert check["test"][0] == "CMD", check
        timeout = _seconds(check["timeout"])
        argv = self.argv(name, check["test"][1:])
        return subprocess.run(argv, env=self.env(name), capture_output=True, text=True, timeout=timeout * 3)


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


def _get(host: Host, replica: str, path: str) -> tuple[int, dict[str, Any]]:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{host.ports[replica]}{path}", timeout=10) as response:
            return response.status, json.loads(response.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


def _post(host: Host, replica: str, path: str, key: str | None) -> int:
    headers = {"X-API-Key": key} if key else {}
    url = f"http://127.0.0.1:{host.ports[replica]}{path}"
    try:
        with urllib.request.urlopen(urllib.request.Request(url, method="POST", headers=headers), timeout=10) as reply:
            return int(reply.status)
    except urllib.error.HTTPError as exc:
        return int(exc.code)


def test_a_fresh_stack_answers_with_the_base_model_on_both_replicas_and_the_worker_checks_itself(
    pg_url: str, tmp_path: Path, seaweedfs: SeaweedServer, s3_url: str
) -> None:
    services = _services()
    assert {"migrate", "bootstrap", *API_REPLICAS, "worker"} <= set(services)
    assert services["worker"]["healthcheck"]["test"] == ["CMD", "pwm", "worker", "--check"]
    host = Host(pg_url, tmp_path / "hosts", seaweedfs, s3_url, API_KEY)
    logs = tmp_path / "logs"
    logs.mkdir()
    base_version = next(m.version for m in read_manifest(default_base_dir()).models if m.kind == WORLD_MODEL)

    # pwm serve on 0.0.0.0 with the key left out of its environment: refused at once, in one line, exit code 2
    # (run beside the migration, to keep the test short).
    open_env = {k: v for k, v in host.env("api-a").items() if k != "PWM_API_KEY"}
    refused = subprocess.Popen(
        host.argv("api-a", services["api-a"]["command"]),
        env=open_env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    migrate = subprocess.run(
        host.argv("migrate", services["migrate"]["command"]), env=host.env("migrate"), capture_output=True, text=True
    )
    assert migrate.returncode == 0, migrate.stderr
    _, refusal = refused.communicate(timeout=30)
    assert refused.returncode == 2 and refusal.strip().count("\n") == 0, refusal
    assert "refusing to serve on 0.0.0.0 without an API key" in refusal
    procs: dict[str, subprocess.Popen[bytes]] = {}
    try:
        # After migrate: the first replica and the one-shot bootstrap at once; the second replica and the worker
        # once the first is healthy, as compose orders them.
        procs["api-a"] = host.start("api-a", logs)
        procs["bootstrap"] = host.start("bootstrap", logs)
        _wait_healthy(host, "api-a", procs, logs)
        procs["api-b"] = host.start("api-b", logs)
        procs["worker"] = host.start("worker", logs)
        status, ready = _get(host, "api-a", "/readyz")
        assert (status, ready.get("model_version")) == (200, base_version), ready
        assert _post(host, "api-a", f"/v1/models/{base_version}/promote", key=None) == 401
        assert _post(host, "api-a", f"/v1/models/{base_version}/promote", key=API_KEY) == 200

        _wait_healthy(host, "api-b", procs, logs)
        status, ready = _get(host, "api-b", "/readyz")
        assert (status, ready.get("model_version")) == (200, base_version), ready
        assert _post(host, "api-b", f"/v1/models/{base_version}/promote", key=None) == 401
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
        for replica in API_REPLICAS:  # the API's check never read the worker's state
            assert host.healthcheck(replica).returncode == 0, replica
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
