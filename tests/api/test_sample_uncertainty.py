"""POST /v1/sample's optional uncertainty outputs through uvicorn: per-cell std, entropy of the samples' mean and
the mean road probability after the served model's fitted temperature; absent unless asked for."""

from __future__ import annotations

import base64
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

from api.npy import decode_npy, encode_b64_npy, encode_npy
from tests.api.conftest import GRID, Checkpoint, LiveServer, make_settings, partial_road, register_model
from worldmodel.uncertainty import calibrated_probability, cell_uncertainty

UNCERTAINTY_FIELDS = {"std", "entropy", "road_probability", "road_temperature"}


def _grid(b64: str) -> np.ndarray:
    return np.asarray(decode_npy(base64.b64decode(b64), 10**8, 4), dtype=np.float32)


def _calibrated_copy(checkpoint: Checkpoint, folder: Path, temperature: float) -> Checkpoint:
    """The same weights (so the same version) with a fitted temperature recorded in state.json."""
    shutil.copytree(checkpoint.path, folder)
    state_path = folder / "state.json"
    state = json.loads(state_path.read_text())
    state["calibration"] = {"temperature": temperature, "fitted_on": ["a test"]}
    state_path.write_text(json.dumps(state))
    return Checkpoint(folder, checkpoint.version)


def test_the_default_answer_has_no_uncertainty_fields(ready_server: LiveServer) -> None:
    with ready_server.client() as client:
        answer = client.post("/v1/sample", json={"state": encode_b64_npy(partial_road()), "n": 2, "seed": 1})
    assert answer.status_code == 200, answer.text
    assert not UNCERTAINTY_FIELDS & set(answer.json())


def test_equal_samples_have_zero_uncertainty_and_differing_ones_positive(ready_server: LiveServer) -> None:
    state = partial_road()
    seen = state[2] >= 0.5
    body = {"state": encode_b64_npy(state), "n": 4, "seed": 3, "keep_observed": True, "uncertainty": True}
    with ready_server.client() as client:
        answer = client.post("/v1/sample", json=body)
        single = client.post("/v1/sample", json={**body, "n": 1})
    assert answer.status_code == 200 and single.status_code == 200, answer.text
    data = answer.json()
    std, entropy, probability = (_grid(data[k]) for k in ("std", "entropy", "road_probability"))
    assert std.shape == entropy.shape == probability.shape == (GRID, GRID)
    # The observed cells are copied into every sample, 0 or 1 each: the samples agree and are sure there.
    assert np.all(std[seen] == 0.0) and np.all(entropy[seen] == 0.0)
    # Unseen cells: the four samples differ somewhere, and the entropy of their mean is positive there.
    assert std[~seen].max() > 0.01 and entropy[~seen].max() > 0.01 and entropy[~seen].min() >= 0.0
    assert data["road_temperature"] == 1.0  # the tiny model records no fitted temperature
    samples = _grid(data["samples"]).reshape(4, 2, GRID, GRID)
    expected = cell_uncertainty(samples[:, 0])
    np.testing.assert_allclose(entropy, expected.entropy, atol=2e-3)
    np.testing.assert_allclose(probability, expected.mean, atol=2e-3)
    assert np.all(_grid(single.json()["std"]) == 0.0)  # one sample agrees with itself everywhere


def test_the_fitted_temperature_comes_from_the_model_folder(
    live_server: Callable[..., LiveServer], data_dir: Path, tiny_models: tuple[Checkpoint, Checkpoint]
) -> None:
    settings = make_settings(data_dir)
    register_model(settings, _calibrated_copy(tiny_models[0], data_dir / "calibrated", 2.5))
    with live_server(settings).client() as client:
        answer = client.post(
            "/v1/sample",
            params={"n": 3, "seed": 4, "uncertainty": "true"},
            content=encode_npy(partial_road().astype(np.float16)),
            headers={"Content-Type": "application/x-npy"},
        )
    assert answer.status_code == 200, answer.text
    data = answer.json()
    assert data["road_temperature"] == 2.5
    samples = _grid(data["samples"]).reshape(3, 2, GRID, GRID)
    expected = calibrated_probability(samples[:, 0].mean(axis=0), 2.5)
    np.testing.assert_allclose(_grid(data["road_probability"]), expected, atol=2e-3)


def test_bad_uncertainty_options_are_4xx(ready_server: LiveServer) -> None:
    state = encode_b64_npy(partial_road())
    with ready_server.client() as client:
        for value in ("yes", 1, None):
            answer = client.post("/v1/sample", json={"state": state, "n": 1, "uncertainty": value})
            assert answer.status_code == 422, (value, answer.text)
        npy = encode_npy(partial_road().astype(np.float16))
        query = client.post(
            "/v1/sample",
            params={"n": 1, "uncertainty": "maybe"},
            content=npy,
            headers={"Content-Type": "application/x-npy"},
        )
        assert query.status_code == 422
        as_npy = client.post(
            "/v1/sample",
            params={"n": 1, "uncertainty": "true"},
            content=npy,
            headers={"Content-Type": "application/x-npy", "Accept": "application/x-npy"},
        )
        assert as_npy.status_code == 406 and as_npy.headers["content-type"].startswith("application/problem+json")
        assert client.post("/v1/sample", json={"state": state, "n": 1}).status_code == 200


def test_openapi_describes_the_option_and_the_fields(ready_server: LiveServer) -> None:
    with ready_server.client() as client:
        schema = client.get("/openapi.json").json()
    request = schema["components"]["schemas"]["SampleRequest"]["properties"]["uncertainty"]
    response = schema["components"]["schemas"]["SampleResponse"]["properties"]
    assert request["description"] and all(response[f]["description"] for f in UNCERTAINTY_FIELDS)
    params = {p["name"]: p for p in schema["paths"]["/v1/sample"]["post"]["parameters"]}
    assert params["uncertainty"]["description"]
