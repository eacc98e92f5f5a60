"""The inference backend through the real server: `inference.backend=onnxruntime` serves samples from the exported
graph, and a model whose export fails serves through PyTorch with the warning in GET /v1/models."""

from __future__ import annotations

import io
from collections.abc import Callable
from pathlib import Path

import numpy as np

from api.npy import encode_npy
from replay.db import make_engine, session_factory
from service.registry import ModelRegistry, ModelVersion
from service.serving import SamplingService, ServableModel, ServingConfig
from service.settings import load_settings
from tests.api.conftest import Checkpoint, LiveServer, partial_road, register_model
from tests.worldmodel.test_onnx_backend import unexportable_model
from worldmodel.inference import InferenceConfig, with_backend
from worldmodel.model import WorldModel
from worldmodel.onnx_runtime import cache_folder


def _settings(data_dir: Path, backend: str) -> object:
    return load_settings(
        data_dir=data_dir,
        api={"model_poll_s": 0.2, "max_samples_per_request": 16},
        perception={"grid_size": 64},
        inference={"backend": backend},
    )


def test_the_onnxruntime_setting_serves_the_exported_graph(
    live_server: Callable[..., LiveServer], data_dir: Path, tiny_models: tuple[Checkpoint, Checkpoint]
) -> None:
    settings = _settings(data_dir, "onnxruntime")
    register_model(settings, tiny_models[0], promote=True)  # type: ignore[arg-type]
    server = live_server(settings)
    body = encode_npy(partial_road())
    headers = {"Content-Type": "application/x-npy", "Accept": "application/x-npy"}
    with server.client() as client:
        served = client.get("/v1/models/current").json()["served"]
        assert served["backend"] == "onnxruntime" and served["backend_warning"] is None
        answer = client.post("/v1/sample", params={"n": 3, "seed": 4}, content=body, headers=headers)
        assert answer.status_code == 200
        samples = np.load(io.BytesIO(answer.content), allow_pickle=False)
    reference = WorldModel.load(tiny_models[0].path, device="cpu").sample(partial_road(), 3, seed=4)
    assert samples.shape == reference.shape
    # Road probability for the same noise; the wire carries float16 (half a unit in the last place: 2.4e-4 at 0.5).
    assert np.abs(samples[:, 0].astype(np.float32) - reference[:, 0]).max() < 5e-4
    assert (cache_folder(tiny_models[0].path, tiny_models[0].version) / "decoder.onnx").is_file()


def test_a_model_whose_export_fails_serves_through_pytorch_and_says_so(
    live_server: Callable[..., LiveServer], data_dir: Path, tiny_models: tuple[Checkpoint, Checkpoint]
) -> None:
    settings = _settings(data_dir, "onnxruntime")
    register_model(settings, tiny_models[0], promote=True)  # type: ignore[arg-type]

    def load(version: ModelVersion) -> ServableModel:
        # The registered model with a head the exporter cannot take, then the configured backend.
        model = unexportable_model()
        model.version = version.version
        return with_backend(model, InferenceConfig(backend="onnxruntime", device="cpu", num_threads=1))

    engine = make_engine(settings.resolved_database_url)  # type: ignore[attr-defined]
    try:
        service = SamplingService(ModelRegistry(session_factory(engine)), load, ServingConfig(max_samples=16))
        server = live_server(settings, service)
        body = encode_npy(partial_road())
        with server.client() as client:
            served = client.get("/v1/models/current").json()["served"]
            assert served["version"] == tiny_models[0].version and served["backend"] == "pytorch"
            assert "through PyTorch" in served["backend_warning"] and served["last_error"] is None
            items = client.get("/v1/models").json()["items"]
            [item] = [m for m in items if m["version"] == tiny_models[0].version]
            assert "special_erfcx" in item["backend_warning"]
            answer = client.post(
                "/v1/sample",
                params={"n": 2, "seed": 1},
                content=body,
                headers={"Content-Type": "application/x-npy", "Accept": "application/x-npy"},
            )
            assert answer.status_code == 200  # never an outage
    finally:
        engine.dispose()
