"""The API additions the dashboard reads (no browser needed): sorted, filtered pages of logs, totals-only buffer
statistics, the buffer's growth, stored states as .npy, and a version's learning curve; over real HTTP."""

from __future__ import annotations

import io
from collections.abc import Iterator
from pathlib import Path
from typing import Any, get_args

import httpx
import numpy as np
import pytest

from api.routes.logs import LogSort, LogStatusName
from replay.queries import LOG_SORT_KEYS
from replay.records import LOG_STATUSES
from service.runtime import open_runtime
from tests.api.conftest import Checkpoint, LiveServer, register_model
from tests.dashboard.conftest import dashboard_settings
from tests.replay.helpers import make_sample

NAMES = ["c.mcap", "a.mcap", "e.mcap", "b.mcap", "d.mcap"]
SAMPLES = [3, 0, 1, 2, 0]


@pytest.fixture(scope="module")
def filled(tmp_path_factory: pytest.TempPathFactory, tiny_model: Checkpoint) -> Iterator[tuple[httpx.Client, Any]]:
    """A served buffer with five logs (two refused) holding 6 samples, and the tiny model promoted."""
    settings = dashboard_settings(tmp_path_factory.mktemp("routes-var"))
    register_model(settings, tiny_model, promote=True)
    runtime = open_runtime(settings)
    seed = 0
    for k, (name, count) in enumerate(zip(NAMES, SAMPLES, strict=True)):
        log = runtime.buffer.register_log(f"{k:064x}", name, 1000 * (k + 1))
        samples = [make_sample(seed + i, frame=i, log_name=name) for i in range(count)]
        seed += count
        if samples:
            runtime.buffer.add(log.id, samples)
        runtime.buffer.update_log(log.id, status="ok" if count else "refused")
    with LiveServer(settings) as server, server.client() as client:
        yield client, runtime
    runtime.close()


def test_the_api_sort_and_status_names_are_the_buffers() -> None:
    assert set(get_args(LogSort)) == set(LOG_SORT_KEYS)
    assert set(get_args(LogStatusName)) == set(LOG_STATUSES)


def test_logs_are_sorted_filtered_and_paged_by_the_server(filled: tuple[httpx.Client, Any]) -> None:
    client, _ = filled
    by_name = client.get("/v1/logs", params={"sort": "name", "order": "asc"}).json()
    assert [log["original_name"] for log in by_name["items"]] == sorted(NAMES) and by_name["total"] == 5
    by_samples = client.get("/v1/logs", params={"sort": "samples", "order": "desc"}).json()["items"]
    assert [log["samples"] for log in by_samples] == sorted(SAMPLES, reverse=True)
    # Ties (two logs without samples) fall back to the id, so paging never repeats or skips a log.
    pages = [client.get("/v1/logs", params={"sort": "samples", "limit": 2, "offset": o}).json() for o in (0, 2, 4)]
    ids = [log["id"] for page in pages for log in page["items"]]
    assert sorted(ids) == [1, 2, 3, 4, 5] and all(page["total"] == 5 for page in pages)
    refused = client.get("/v1/logs", params={"status": "refused"}).json()
    assert refused["total"] == 2 and {log["status"] for log in refused["items"]} == {"refused"}
    assert client.get("/v1/logs", params={"sort": "sha256"}).status_code == 422


def test_totals_only_statistics_equal_the_full_ones(filled: tuple[httpx.Client, Any]) -> None:
    client, _ = filled
    full = client.get("/v1/replay/stats").json()
    totals = client.get("/v1/replay/stats", params={"per_log": "false"}).json()
    assert len(full["per_log"]) == 5 and totals["per_log"] == []
    for key in ("samples", "logs", "logs_by_status", "bytes", "sample_bytes", "x_star_bytes", "per_split"):
        assert totals[key] == full[key], key
    assert totals["samples"] == sum(SAMPLES)


def test_the_timeline_is_cumulative_and_thinned(filled: tuple[httpx.Client, Any]) -> None:
    client, _ = filled
    points = client.get("/v1/replay/timeline").json()["points"]
    assert [p["logs"] for p in points] == [1, 2, 3, 4, 5]
    assert points[-1]["samples"] == sum(SAMPLES)
    assert [p["samples"] for p in points] == sorted(p["samples"] for p in points)
    thinned = client.get("/v1/replay/timeline", params={"points": 2}).json()["points"]
    assert len(thinned) <= 3 and thinned[-1] == points[-1]


def test_stored_states_come_back_as_the_buffers_arrays(filled: tuple[httpx.Client, Any]) -> None:
    client, runtime = filled
    listing = {split: client.get("/v1/replay/states", params={"split": split}).json() for split in ("train", "val")}
    assert sum(page["total"] for page in listing.values()) == sum(SAMPLES)
    state = next(item for page in listing.values() for item in page["items"])
    stored = runtime.buffer.get([state["id"]])
    for view, expected in (("x_past", stored.x_past[0]), ("x_full", stored.x_full[0])):
        answer = client.get(f"/v1/replay/states/{state['id']}", params={"view": view})
        assert answer.headers["content-type"] == "application/x-npy"
        np.testing.assert_array_equal(np.load(io.BytesIO(answer.content)), expected)
    assert client.get(f"/v1/replay/states/{state['id']}", params={"view": "x_star"}).status_code == 404
    assert client.get("/v1/replay/states/999999").status_code == 404
    # What the Explore page does: the stored x_past posted as it came.
    x_past = client.get(f"/v1/replay/states/{state['id']}").content
    sampled = client.post(
        "/v1/sample",
        params={"n": 2, "seed": 4},
        content=x_past,
        headers={"Content-Type": "application/x-npy", "Accept": "application/x-npy"},
    )
    assert sampled.status_code == 200 and np.load(io.BytesIO(sampled.content)).shape == (2, 2, 64, 64)


def test_a_versions_loss_curve_is_its_checkpoints_history(filled: tuple[httpx.Client, Any], tiny_model: Path) -> None:
    client, _ = filled
    version = client.get("/v1/models/current").json()["promoted"]["version"]
    curve = client.get(f"/v1/models/{version}/losses").json()
    assert curve["version"] == version and curve["total_steps"] == 2  # the tiny model trained two steps
    assert curve["steps"] == [1, 2] and all(np.isfinite(curve["losses"]))
    one = client.get(f"/v1/models/{version}/losses", params={"points": 1}).json()
    assert one["steps"] == [2] and one["losses"][0] == pytest.approx(np.mean(curve["losses"]))
    assert client.get("/v1/models/nope/losses").status_code == 404


def test_the_pages_and_assets_are_served_and_documented_apart(filled: tuple[httpx.Client, Any]) -> None:
    client, _ = filled
    for path in ("/", "/buffer", "/training", "/models", "/explore", "/upload"):
        page = client.get(path)
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assert "https://" not in page.text  # no CDN: every asset is the server's own
    plotly = client.get("/static/dashboard/plotly.min.js")
    assert plotly.status_code == 200 and plotly.headers["content-type"].startswith("text/javascript")
    assert client.get("/static/dashboard/../app.py").status_code == 404
    paths = client.get("/openapi.json").json()["paths"]
    assert "/" not in paths and not any(p.startswith("/static") for p in paths)
    assert {"/v1/replay/states", "/v1/replay/timeline", "/v1/models/{version}/losses"} <= set(paths)
