"""POST /v1/sample end to end through uvicorn: JSON, binary and PNG round trips, readiness, bad input."""

from __future__ import annotations

import base64
import io
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from numpy.lib import format as npy_format
from PIL import Image

from api.npy import decode_npy, encode_b64_npy, encode_npy
from api.routes.sample import max_state_elements
from perception.geometry import SampleGeometry
from perception.grid import N_CHANNELS
from tests.api.conftest import GRID, Checkpoint, LiveServer, make_settings, partial_road, register_model, wait_for


def _decode(b64: str) -> np.ndarray:
    return decode_npy(base64.b64decode(b64), 10**8, 4)


def test_readiness_is_false_before_a_model_exists_and_true_after(
    live_server: Callable[..., LiveServer], data_dir: Path, tiny_models: tuple[Checkpoint, Checkpoint]
) -> None:
    settings = make_settings(data_dir)
    server = live_server(settings)
    with server.client() as client:
        assert client.get("/healthz").json() == {"status": "ok"}
        not_ready = client.get("/readyz")
        assert not_ready.status_code == 503
        assert not_ready.headers["content-type"].startswith("application/problem+json")
        assert any("no world model" in r for r in not_ready.json()["reasons"])
        refused = client.post("/v1/sample", json={"state": encode_b64_npy(partial_road()), "n": 2})
        assert refused.status_code == 503 and refused.json()["type"] == "urn:pwm:problem:no-model"
        register_model(settings, tiny_models[0])  # first registered: promoted, picked up by the watcher
        wait_for(lambda: client.get("/readyz").status_code == 200)
        assert client.get("/readyz").json() == {"status": "ready", "model_version": tiny_models[0].version}


def test_json_round_trip_gives_n_float16_worlds_in_range(
    ready_server: LiveServer, tiny_models: tuple[Checkpoint, Checkpoint]
) -> None:
    with ready_server.client() as client:
        body = {"state": encode_b64_npy(partial_road()), "n": 5, "seed": 11, "temperature": 0.8}
        answer = client.post("/v1/sample", json=body)
        assert answer.status_code == 200, answer.text
        data = answer.json()
        assert data["model_version"] == tiny_models[0].version
        assert data["shape"] == [5, 2, GRID, GRID] and data["seed"] == 11 and data["elapsed_ms"] > 0
        samples = _decode(data["samples"])
        assert samples.dtype == np.float16 and samples.shape == (5, 2, GRID, GRID)
        assert np.isfinite(samples).all() and samples.min() >= 0 and samples.max() <= 1
        again = _decode(client.post("/v1/sample", json=body).json()["samples"])
        np.testing.assert_allclose(again, samples, atol=1e-3)  # same seed, same worlds


def test_named_channels_with_nan_for_unseen_match_the_stacked_form(ready_server: LiveServer) -> None:
    state = partial_road()
    road = np.where(state[2] >= 0.5, state[0], np.nan).astype(np.float32)
    with ready_server.client() as client:
        named = client.post(
            "/v1/sample",
            json={"state": {"road": encode_b64_npy(road), "intensity": encode_b64_npy(state[1])}, "n": 2, "seed": 3},
        )
        stacked = client.post("/v1/sample", json={"state": encode_b64_npy(state), "n": 2, "seed": 3})
    assert named.status_code == 200 and stacked.status_code == 200, named.text
    np.testing.assert_allclose(_decode(named.json()["samples"]), _decode(stacked.json()["samples"]), atol=1e-3)


def test_binary_round_trip_carries_the_version_in_a_header(
    ready_server: LiveServer, tiny_models: tuple[Checkpoint, Checkpoint]
) -> None:
    with ready_server.client() as client:
        answer = client.post(
            "/v1/sample",
            params={"n": 4, "seed": 5},
            content=encode_npy(partial_road().astype(np.float16)),
            headers={"Content-Type": "application/x-npy", "Accept": "application/x-npy"},
        )
        assert answer.status_code == 200, answer.text
        assert answer.headers["content-type"] == "application/x-npy"
        assert answer.headers["x-model-version"] == tiny_models[0].version
        raw = decode_npy(answer.content, 10**8, 4)
        assert raw.dtype == np.float16 and raw.shape == (4, 2, GRID, GRID)
        samples: np.ndarray = np.asarray(raw, dtype=np.float32)
        assert samples.min() >= 0 and samples.max() <= 1
        as_json = client.post("/v1/sample", json={"state": encode_b64_npy(partial_road()), "n": 4, "seed": 5})
        np.testing.assert_allclose(samples, _decode(as_json.json()["samples"]), atol=1e-3)


def test_png_answer_decodes_as_an_image_of_input_and_samples(ready_server: LiveServer) -> None:
    with ready_server.client() as client:
        answer = client.post(
            "/v1/sample",
            json={"state": encode_b64_npy(partial_road()), "n": 3},
            headers={"Accept": "image/png"},
        )
    assert answer.status_code == 200 and answer.headers["content-type"] == "image/png"
    image = Image.open(io.BytesIO(answer.content))
    image.load()
    assert image.format == "PNG" and image.mode == "RGB"
    assert image.width > 4 * 128 and image.height >= 128  # four tiles of at least 128 pixels: input + 3


def _problem(answer: object, status: int) -> dict[str, object]:
    import httpx

    assert isinstance(answer, httpx.Response)
    assert answer.status_code == status, answer.text
    assert answer.headers["content-type"].startswith("application/problem+json")
    body = answer.json()
    assert body["status"] == status and body["type"].startswith("urn:pwm:problem:") and body["detail"]
    return dict(body)


@pytest.mark.parametrize(
    ("body", "slug"),
    [
        ({"state": "not base64!!", "n": 2}, "invalid-npy"),
        ({"state": base64.b64encode(b"\x93NUMPY garbage").decode(), "n": 2}, "invalid-npy"),
        ({"state": encode_b64_npy(np.zeros((3, 32, 32), np.float32)), "n": 2}, "invalid-state"),
        ({"state": encode_b64_npy(np.zeros((5, GRID, GRID), np.float32)), "n": 2}, "invalid-state"),
        ({"state": encode_b64_npy(np.full((3, GRID, GRID), 2.0, np.float32)), "n": 2}, "invalid-state"),
        ({"state": encode_b64_npy(np.full((3, GRID, GRID), np.nan, np.float32)), "n": 2}, "invalid-state"),
        ({"state": encode_b64_npy(partial_road()), "n": 0}, "validation"),
        ({"state": encode_b64_npy(partial_road()), "n": 17}, "validation"),
        ({"state": encode_b64_npy(partial_road()), "n": 2, "temperature": -1}, "validation"),
        ({"state": encode_b64_npy(partial_road()), "n": 2, "colour": "red"}, "validation"),
        ({"n": 2}, "validation"),
    ],
    ids=[
        "bad-base64",
        "bad-npy",
        "wrong-grid",
        "wrong-channels",
        "road-out-of-range",
        "nan-intensity",
        "n-zero",
        "n-above-cap",
        "negative-temperature",
        "unknown-field",
        "no-state",
    ],
)
def test_bad_sampling_requests_are_4xx_problems_and_the_server_keeps_serving(
    ready_server: LiveServer, body: dict[str, object], slug: str
) -> None:
    with ready_server.client() as client:
        problem = _problem(client.post("/v1/sample", json=body), 422)
        assert problem["type"] == f"urn:pwm:problem:{slug}"
        assert client.post("/v1/sample", json={"state": encode_b64_npy(partial_road()), "n": 1}).status_code == 200


def test_bad_media_types_and_bodies(ready_server: LiveServer) -> None:
    with ready_server.client() as client:
        _problem(client.post("/v1/sample", content=b"n=2", headers={"Content-Type": "text/plain"}), 415)
        _problem(client.post("/v1/sample", content=b"{not json", headers={"Content-Type": "application/json"}), 422)
        huge = b"\x93NUMPY\x01\x00v\x00{'descr': '<f4', 'fortran_order': False, 'shape': (3, 100000, 100000), }"
        bomb = _problem(
            client.post("/v1/sample", content=huge.ljust(128, b" "), headers={"Content-Type": "application/x-npy"}),
            422,
        )
        assert "elements" in str(bomb["detail"])
        pickled = io.BytesIO()
        npy_format.write_array(pickled, np.array([{"a": 1}], dtype=object), allow_pickle=True)
        refused = _problem(
            client.post("/v1/sample", content=pickled.getvalue(), headers={"Content-Type": "application/x-npy"}),
            422,
        )
        assert "must hold numbers" in str(refused["detail"])
        _problem(
            client.post(
                "/v1/sample",
                json={"state": encode_b64_npy(partial_road()), "n": 1},
                headers={"Accept": "text/csv"},
            ),
            406,
        )


def test_keep_observed_copies_the_seen_cells_into_every_sample(ready_server: LiveServer) -> None:
    state = partial_road()
    seen = state[2] >= 0.5
    with ready_server.client() as client:
        answer = client.post(
            "/v1/sample", json={"state": encode_b64_npy(state), "n": 3, "seed": 2, "keep_observed": True}
        )
    assert answer.status_code == 200, answer.text
    samples = _decode(answer.json()["samples"]).astype(np.float32)
    for world in samples:
        np.testing.assert_allclose(world[0][seen], state[0][seen], atol=1e-3)


def test_npy_headers_are_parsed_one_at_a_time(monkeypatch: pytest.MonkeyPatch) -> None:
    # CPython 3.11's AST builder is not safe for two threads at once (a 500 seen in CI under concurrent
    # POST /v1/sample): numpy's header parser must never run in two request threads together.
    import threading
    import time

    real = npy_format.read_array_header_1_0
    active = 0
    most = 0
    guard = threading.Lock()

    def slow_header(*args, **kwargs):  # type: ignore[no-untyped-def]
        nonlocal active, most
        with guard:
            active += 1
            most = max(most, active)
        time.sleep(0.005)  # long enough for the other threads to arrive
        try:
            return real(*args, **kwargs)
        finally:
            with guard:
                active -= 1

    monkeypatch.setattr(npy_format, "read_array_header_1_0", slow_header)
    data = encode_npy(partial_road())
    results: list[tuple[int, ...]] = []
    threads = [
        threading.Thread(target=lambda: results.extend(decode_npy(data, 10**6).shape for _ in range(5)))
        for _ in range(4)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results == [partial_road().shape] * 20
    assert most == 1


def test_the_state_size_limit_follows_the_configured_geometry(ready_server: LiveServer) -> None:
    # The limit is the configured grid's full (6, H, W) state, so a larger grid is refused while decoding, before
    # its arrays are allocated, not only later by the model's shape check.
    assert max_state_elements(SampleGeometry(grid_size=256)) == N_CHANNELS * 256 * 256
    limit = max_state_elements(SampleGeometry(grid_size=GRID))
    assert limit == N_CHANNELS * GRID * GRID
    big = np.zeros((N_CHANNELS, 2 * GRID, 2 * GRID), np.float32)
    with ready_server.client() as client:
        refused = _problem(
            client.post("/v1/sample", content=encode_npy(big), headers={"Content-Type": "application/x-npy"}), 422
        )
        assert refused["type"] == "urn:pwm:problem:invalid-npy"
        assert f"at most {limit} are accepted" in str(refused["detail"])
        fits = np.zeros((N_CHANNELS, GRID, GRID), np.float32)
        fits[0] = 0.5
        answer = client.post("/v1/sample?n=1", content=encode_npy(fits), headers={"Content-Type": "application/x-npy"})
        assert answer.status_code == 200, answer.text
