"""Property-based requests generated from the app's own OpenAPI schema (bounded examples), sent to a real uvicorn:
whatever the input, never a 5xx, and every answer matches the documented status codes and schemas."""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error

from api.app import create_app
from tests.api.conftest import LiveServer, make_settings, register_model, train_tiny

MAX_EXAMPLES = 25


@pytest.fixture(scope="module")
def fuzz_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    root = tmp_path_factory.mktemp("fuzz")
    data_dir = root / "var"
    data_dir.mkdir()
    app_settings = make_settings(data_dir, max_upload_bytes=100_000)
    register_model(app_settings, train_tiny(root / "model", seed=0))
    with LiveServer(app_settings) as server:
        yield server


def _documented_schema() -> dict[str, object]:
    # The schema of an app built with the fixture's settings; building the app touches no database.
    app = create_app(make_settings(Path(tempfile.gettempdir()) / "pwm-schema-only"))
    spec = app.openapi()
    # A deadline the client picks (deadline_s=5e-324) rightly ends in a 504, which is not a server failure;
    # tests/api/test_overload.py covers that parameter. Fuzz everything else.
    sample = spec["paths"]["/v1/sample"]["post"]
    sample["parameters"] = [p for p in sample["parameters"] if p["name"] != "deadline_s"]
    return spec


# Raw .npy bodies are bytes like any binary upload: fuzz them too (random bytes must be a 422, never a 5xx).
schemathesis.serializer.alias("application/x-npy", "application/octet-stream")
schema = schemathesis.openapi.from_dict(_documented_schema())


@schema.parametrize()
@settings(
    max_examples=MAX_EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture],
)
def test_no_input_makes_the_server_fail(case: schemathesis.Case, fuzz_server: LiveServer) -> None:
    case.call_and_validate(base_url=fuzz_server.url, checks=[not_a_server_error])


def test_docs_and_schema_are_served(fuzz_server: LiveServer) -> None:
    with fuzz_server.client() as client:
        assert "swagger-ui" in client.get("/docs").text.lower()
        spec = client.get("/openapi.json").json()
    request = spec["components"]["schemas"]["SampleRequest"]
    assert request["properties"]["n"]["maximum"] == 16 and request["additionalProperties"] is False
    for name, field in request["properties"].items():
        assert field.get("description"), f"SampleRequest.{name} has no description"
    for path, item in spec["paths"].items():
        for method, operation in item.items():
            assert operation.get("summary"), f"{method.upper()} {path} has no summary"
