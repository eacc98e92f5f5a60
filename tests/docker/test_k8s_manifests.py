"""The Kubernetes manifests in deploy/k8s, checked without a cluster: each object against the Kubernetes API
schemas (kubernetes-validate ships them, so this runs offline), then against pwm itself: every command is a real
`pwm` command line, every probe a real route that needs no key, every environment name a real setting (with the
service-link variables a cluster injects), every ConfigMap and Secret a pod reads defined, with the keys it reads."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import kubernetes_validate
import pytest
import yaml

from api.app import create_app
from api.middleware import PROBES
from cli import build_parser
from service.settings import load_settings
from tests.docker.deployed_settings import service_link_env, settings_from_env

REPO = Path(__file__).resolve().parents[2]
K8S = REPO / "deploy" / "k8s"
KUBERNETES_VERSION = "1.30.0"  # the oldest minor release the manifests promise to apply on
SECRET_EXAMPLE = "secret.example.yaml"


def _objects(name: str) -> list[dict[str, Any]]:
    return [doc for doc in yaml.safe_load_all((K8S / name).read_text()) if doc is not None]


def _kustomization() -> dict[str, Any]:
    return dict(yaml.safe_load((K8S / "kustomization.yaml").read_text()))


def _applied() -> list[dict[str, Any]]:
    """What `kubectl apply -k deploy/k8s` creates (the Secret comes from the user, as secret.example.yaml)."""
    return [obj for name in _kustomization()["resources"] for obj in _objects(name)]


def _all() -> list[dict[str, Any]]:
    return _applied() + _objects(SECRET_EXAMPLE)


def _named(kind: str, name: str) -> dict[str, Any]:
    found = [o for o in _all() if o["kind"] == kind and o["metadata"]["name"] == name]
    assert len(found) == 1, f"{kind}/{name}: {len(found)} found"
    return found[0]


def _pod_specs() -> dict[str, dict[str, Any]]:
    """Every pod template of the applied objects, by workload name."""
    return {
        o["metadata"]["name"]: o["spec"]["template"]["spec"] for o in _applied() if o["kind"] in ("Deployment", "Job")
    }


def _container(workload: str) -> dict[str, Any]:
    (container,) = _pod_specs()[workload]["containers"]
    return dict(container)


def _pod_env(container: dict[str, Any]) -> dict[str, str]:
    """The environment the container gets from its envFrom sources and env entries."""
    env: dict[str, str] = {}
    for source in container.get("envFrom", []):
        if "configMapRef" in source:
            env.update(_named("ConfigMap", source["configMapRef"]["name"])["data"])
        else:
            env.update(_named("Secret", source["secretRef"]["name"])["stringData"])
    env.update({e["name"]: e["value"] for e in container.get("env", [])})
    return env


def test_every_manifest_is_listed_and_valid_against_the_kubernetes_schemas() -> None:
    listed = set(_kustomization()["resources"])
    assert listed | {SECRET_EXAMPLE, "kustomization.yaml"} == {p.name for p in K8S.glob("*.yaml")}
    assert SECRET_EXAMPLE not in listed  # never applied with its placeholder key
    objects = _all()
    assert {o["kind"] for o in objects} >= {"Deployment", "Service", "Job", "Secret", "ConfigMap"}
    for obj in objects:
        kubernetes_validate.validate(obj, KUBERNETES_VERSION, strict=True)  # raises on any unknown or bad field


def test_a_schema_error_is_caught() -> None:
    """The validator really checks (a test of the test): a misspelt probe field is refused."""
    api = next(o for o in _applied() if o["kind"] == "Deployment" and o["metadata"]["name"] == "pwm-api")
    container = api["spec"]["template"]["spec"]["containers"][0]
    container["readinessProbe"]["httpGet"]["paht"] = container["readinessProbe"]["httpGet"].pop("path")
    with pytest.raises(kubernetes_validate.ValidationError, match="paht"):
        kubernetes_validate.validate(api, KUBERNETES_VERSION, strict=True)


def test_commands_are_pwm_command_lines_of_the_image() -> None:
    dockerfile = (REPO / "docker" / "Dockerfile").read_text()
    assert re.search(r'^CMD \["pwm", "serve"', dockerfile, re.MULTILINE)  # the image's `pwm` is on its PATH
    kustomized = {i["name"]: i["newTag"] for i in _kustomization()["images"]}
    compose = yaml.safe_load((REPO / "docker" / "compose.yaml").read_text())
    assert f"pwm:{kustomized['pwm']}" == compose["services"]["migrate"]["image"]  # the image compose builds
    commands = {}
    for workload, spec in _pod_specs().items():
        (container,) = spec["containers"]
        assert container["image"] == "pwm", workload
        commands[workload] = container["command"]
        build_parser().parse_args(container["command"][1:])  # argparse exits on anything it does not know
        assert spec["securityContext"]["runAsUser"] == 10001  # the Dockerfile's USER
    assert commands == {
        "pwm-db-upgrade": ["pwm", "db", "upgrade"],
        "pwm-api": ["pwm", "serve", "--host", "0.0.0.0", "--port", "8000"],
        "pwm-worker": ["pwm", "worker"],
    }


def test_api_runs_two_replicas_with_probes_on_real_open_routes(tmp_path: Path) -> None:
    api = _named("Deployment", "pwm-api")
    assert api["spec"]["replicas"] == 2
    container = _container("pwm-api")
    assert container["ports"] == [{"name": "http", "containerPort": 8000}]
    assert container["command"][container["command"].index("--port") + 1] == "8000"
    paths = create_app(load_settings(data_dir=tmp_path)).openapi()["paths"]
    routes = {path for path, methods in paths.items() if "get" in methods}
    probes = {name: container[name]["httpGet"] for name in ("startupProbe", "livenessProbe", "readinessProbe")}
    assert {p["path"] for p in probes.values()} == {"/healthz", "/readyz"}
    assert probes["readinessProbe"]["path"] == "/readyz" and probes["livenessProbe"]["path"] == "/healthz"
    for probe in probes.values():
        assert probe["path"] in routes and probe["path"] in PROBES  # served, and open without the key
        assert probe["port"] == "http"
    for workload in _pod_specs():
        assert set(_container(workload)["resources"]["requests"]) == {"cpu", "memory"}, workload
    service = _named("Service", "pwm")
    assert service["spec"]["selector"] == api["spec"]["selector"]["matchLabels"]
    assert service["spec"]["ports"][0]["targetPort"] == "http"


def test_worker_checks_itself_and_keeps_nothing_on_its_disk() -> None:
    container = _container("pwm-worker")
    for probe in ("startupProbe", "livenessProbe"):
        assert container[probe]["exec"]["command"] == ["pwm", "worker", "--check"]
    for workload, spec in _pod_specs().items():
        volumes = {v["name"]: v for v in spec.get("volumes", [])}
        for mount in _container(workload).get("volumeMounts", []):
            assert "emptyDir" in volumes[mount["name"]], f"{workload}: {mount['name']} is not the pod's own"


def test_pod_environments_are_real_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    secret = _named("Secret", "pwm-secrets")["stringData"]
    config = _named("ConfigMap", "pwm-config")["data"]
    assert not set(secret) & set(config)
    # The secrets are only in the Secret: the key, the database URL (its password), the bucket's credentials.
    assert set(secret) == {
        "PWM_API_KEY",
        "PWM_DATABASE_URL",
        "PWM_STORAGE__ACCESS_KEY_ID",
        "PWM_STORAGE__SECRET_ACCESS_KEY",
    }
    links: dict[str, str] = {}
    for service in (o for o in _applied() if o["kind"] == "Service"):
        links |= service_link_env(service["metadata"]["name"], service["spec"]["ports"][0]["port"])
    for workload in _pod_specs():
        env = _pod_env(_container(workload))
        assert set(env) == set(secret) | set(config), workload  # every pod reads both, all of each
        settings = settings_from_env({**env, **links}, monkeypatch)
        assert settings.resolved_database_url == secret["PWM_DATABASE_URL"]
        assert str(settings.data_dir) == config["PWM_DATA_DIR"]
        assert settings.api.api_key == secret["PWM_API_KEY"]
        assert settings.api.host == "0.0.0.0"
        storage = settings.storage
        assert (storage.url, storage.endpoint_url, storage.region) == (
            config["PWM_STORAGE__URL"],
            config["PWM_STORAGE__ENDPOINT_URL"],
            config["PWM_STORAGE__REGION"],
        )
        assert storage.access_key_id == secret["PWM_STORAGE__ACCESS_KEY_ID"]
        assert storage.secret_access_key.get_secret_value() == secret["PWM_STORAGE__SECRET_ACCESS_KEY"]
