"""The ONNX Runtime sampling backend: parity with PyTorch for the same noise, the tolerance gate, the fall-back
to PyTorch when export fails, the export cache and the setting that selects the backend.

Parity runs here for the CPU-sized presets at their native size (``tiny`` with both likelihoods, ``bev64-cpu``).
``bev128`` and ``bev256-paper`` take about half a minute each to export, too slow for this file:
``benchmarks/bench_worldmodel.py`` checks their parity (``parity`` rows) at native size.
"""

from __future__ import annotations

import asyncio
import json
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from perception.grid import N_CHANNELS
from service.model_loading import backend_loader, get_inference_config
from service.registry import WORLD_MODEL, ModelRegistry
from service.serving import SamplingService, ServingConfig
from service.settings import load_settings
from tests.worldmodel.roads import road_dataset
from worldmodel.hvae import HierarchicalVAE
from worldmodel.inference import InferenceConfig, load_sampler, with_backend
from worldmodel.likelihood import BernoulliLogisticHead
from worldmodel.model import WorldModel
from worldmodel.onnx_runtime import (
    CACHE_DIR,
    PARITY_ATOL,
    PARITY_OUTLIER_FRACTION,
    OnnxWorldModel,
    ParityError,
    cache_folder,
    export_graphs,
    parity_difference,
)
from worldmodel.presets import PRESETS, ModelConfig
from worldmodel.state import partial_input

ONNX = InferenceConfig(backend="onnxruntime", device="cpu", num_threads=1)


def _config(name: str) -> ModelConfig:
    if name == "tiny-dmol":
        return PRESETS["tiny"].model_copy(update={"likelihood": "dmol", "n_mixtures": 3})
    return PRESETS[name]


def _untrained(config: ModelConfig, seed: int = 0) -> WorldModel:
    """Fresh weights, jittered so that the layers initialised at zero (the priors' last convolutions) take part
    too, as they do in a trained model."""
    torch.manual_seed(seed)
    network = HierarchicalVAE(config)
    with torch.no_grad():
        for p in network.parameters():
            p.add_(0.02 * torch.randn_like(p))
    return WorldModel(network, f"{config.name}-test", torch.device("cpu"))


def _states(grid: int) -> np.ndarray:
    past, _, _ = road_dataset(2, seed=5, size=grid)
    return past


@pytest.mark.parametrize("name", ["tiny", "tiny-dmol", "bev64-cpu", "bev64-s2d"])
def test_exported_samples_match_pytorch_for_the_same_seeds(name: str) -> None:
    reference = _untrained(_config(name))
    onnx_model = OnnxWorldModel.from_model(reference, num_threads=1)
    grid = reference.grid_size
    states = _states(grid)
    chunk = reference.config.sample_chunk
    # A merged request of two states, one sample, and more samples than a chunk: every batch shape the graph meets.
    owner = np.array([0] * (chunk + 3) + [1], dtype=np.int64)
    seeds = list(range(100, 100 + len(owner)))
    temps = np.linspace(0.3, 1.5, len(owner)).astype(np.float32)
    partial = partial_input(states)
    expected = reference.decode_raw(partial, owner, seeds, temps)
    actual = onnx_model.decode_raw(partial, owner, seeds, temps)
    outliers, largest = parity_difference(expected, actual)
    assert outliers <= PARITY_OUTLIER_FRACTION, (outliers, largest)
    if reference.config.likelihood == "bernoulli-logistic":  # no discontinuous draws: every value within tolerance
        assert largest <= PARITY_ATOL
    # The public API too: the same worlds for the same seed (road probability is not thresholded).
    ours = onnx_model.sample_many(list(states), [3, 1], seeds=[7, 8], keep_observed=[False, True])
    theirs = reference.sample_many(list(states), [3, 1], seeds=[7, 8], keep_observed=[False, True])
    for a, b in zip(ours, theirs, strict=True):
        assert a.shape == b.shape
        assert parity_difference(b[:, 0], a[:, 0])[0] <= PARITY_OUTLIER_FRACTION
    assert onnx_model.backend == "onnxruntime" and onnx_model.backend_warning is None


@pytest.fixture(scope="module")
def tiny_onnx() -> OnnxWorldModel:
    return OnnxWorldModel.from_model(_untrained(_config("tiny")), num_threads=1)


def test_a_seed_reproduces_and_different_seeds_differ_on_the_runtime(tiny_onnx: OnnxWorldModel) -> None:
    onnx_model = tiny_onnx
    state = _states(64)[0]
    a = onnx_model.sample(state, 4, seed=11)
    b = onnx_model.sample(state, 4, seed=11)
    c = onnx_model.sample(state, 4, seed=12)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_the_tolerance_gate_accepts_rounding_and_refuses_another_model(tiny_onnx: OnnxWorldModel) -> None:
    values = np.random.default_rng(0).uniform(0, 1, (4, 2, 16, 16)).astype(np.float32)
    assert parity_difference(values, values + 0.5 * PARITY_ATOL)[0] == 0.0
    off = values.copy()
    off.flat[0] += 0.5  # one discontinuous draw among 2048 values: within the outlier allowance
    assert 0 < parity_difference(values, off)[0] <= PARITY_OUTLIER_FRACTION
    assert parity_difference(values, values + 2 * PARITY_ATOL)[0] == 1.0
    assert tiny_onnx.check_parity()[0] == 0.0
    # Graphs of other weights than the reference's: a real mismatch, refused.
    reference = tiny_onnx.reference()
    other = _untrained(_config("tiny"), seed=1)
    mismatched = OnnxWorldModel(reference, *export_graphs(other.network), num_threads=1)
    with pytest.raises(ParityError, match="differ from PyTorch"):
        mismatched.check_parity()


class _UnexportableHead(BernoulliLogisticHead):
    """A head with an operation the ONNX exporter does not support (erfcx), values still in [0, 1]."""

    def sample(self, params: torch.Tensor, uniforms: torch.Tensor | None) -> torch.Tensor:
        road = torch.special.erfcx(params[:, 0].abs())
        return torch.stack([road, road * 0.5], dim=1)


def unexportable_model() -> WorldModel:
    model = _untrained(_config("tiny"))
    head = _UnexportableHead(model.network.decoder.out_width)
    head.load_state_dict(model.network.head.state_dict())
    model.network.head = head
    return model


def test_a_model_whose_export_fails_samples_through_pytorch_with_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    model = unexportable_model()
    with caplog.at_level(logging.WARNING, logger="worldmodel.inference"):
        served = with_backend(model, ONNX)
    assert served is model and served.backend == "pytorch"
    assert served.backend_warning is not None and "special_erfcx" in served.backend_warning
    assert any(r.levelno == logging.WARNING and "through PyTorch" in r.getMessage() for r in caplog.records)
    worlds = served.sample(_states(64)[0], 2, seed=1)
    assert worlds.shape == (2, 2, 64, 64) and np.isfinite(worlds).all()


def _checkpoint(out_dir: Path) -> tuple[Path, str]:
    from worldmodel.sources import ArrayBatchSource
    from worldmodel.train import TrainConfig, train_world_model

    past, full, _ = road_dataset(4, seed=1)
    config = TrainConfig(preset="tiny", steps=1, batch_size=2, warmup_steps=1, device="cpu", checkpoint_every=0)
    result = train_world_model(ArrayBatchSource(past, full, seed=0), config, out_dir)
    assert result.checkpoint is not None and result.version is not None
    return result.checkpoint, result.version


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    return _checkpoint(tmp_path_factory.mktemp("onnx-ckpt") / "run")


def test_the_export_is_cached_next_to_the_checkpoint_and_reused(checkpoint: tuple[Path, str]) -> None:
    path, version = checkpoint
    first = load_sampler(path, ONNX)
    assert isinstance(first, OnnxWorldModel)
    assert first.path is not None and first.exported is True
    folder = cache_folder(first.path, version)
    assert folder.parent == first.path / CACHE_DIR
    files = sorted(folder.iterdir())
    assert [f.name for f in files] == ["decoder.onnx", "encoder.onnx"]
    stamps = [f.stat().st_mtime_ns for f in files]
    second = load_sampler(path, ONNX)
    assert isinstance(second, OnnxWorldModel) and second.exported is False
    assert [f.stat().st_mtime_ns for f in sorted(folder.iterdir())] == stamps
    state = _states(64)[0]
    assert np.array_equal(first.sample(state, 3, seed=2), second.sample(state, 3, seed=2))
    # The checkpoint itself is untouched: its version still verifies.
    assert WorldModel.load(path, verify=True).version == version


def test_the_setting_selects_the_backend(
    checkpoint: tuple[Path, str], data_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path, version = checkpoint
    from replay.db import make_engine, session_factory
    from replay.migrate import upgrade

    default = load_settings(data_dir=data_dir)
    assert default.inference.backend == "onnxruntime"  # the default: it sampled faster
    monkeypatch.setenv("PWM_INFERENCE__BACKEND", "pytorch")
    plain = load_settings(data_dir=data_dir)
    assert get_inference_config(plain).backend == "pytorch"
    monkeypatch.setenv("PWM_INFERENCE__BACKEND", "onnxruntime")
    chosen = load_settings(data_dir=data_dir)
    assert get_inference_config(chosen).backend == "onnxruntime"

    engine = make_engine(chosen.resolved_database_url)
    upgrade(engine)
    registry = ModelRegistry(session_factory(engine))
    registry.register(WORLD_MODEL, version, path, "tiny")
    registry.promote(version)

    async def serve(loader_settings: object) -> tuple[str | None, tuple[int, ...]]:
        config = get_inference_config(loader_settings, num_threads=1)  # type: ignore[arg-type]
        service = SamplingService(registry, backend_loader(config), ServingConfig(max_samples=16))
        await service.start(watch=False)
        try:
            state = np.zeros((N_CHANNELS, 64, 64), dtype=np.float32)
            state[0] = 0.5
            result = await service.sample(state, 2, seed=3)
            return service.status().backend, result.samples.shape
        finally:
            await service.stop()

    try:
        assert asyncio.run(serve(chosen)) == ("onnxruntime", (2, 2, 64, 64))
        assert asyncio.run(serve(plain)) == ("pytorch", (2, 2, 64, 64))
    finally:
        engine.dispose()


def test_pwm_sample_uses_the_configured_backend(
    checkpoint: tuple[Path, str], data_dir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from cli import main

    path, version = checkpoint
    np.save(data_dir / "state.npy", _states(64)[0])
    worlds: dict[str, np.ndarray] = {}
    for backend in ("pytorch", "onnxruntime"):
        monkeypatch.setenv("PWM_INFERENCE__BACKEND", backend)
        out = data_dir / f"{backend}.npy"
        args = ["--data-dir", str(data_dir), "sample", "--input", str(data_dir / "state.npy"), "-n", "3"]
        assert main([*args, "--out", str(out), "--model", str(path), "--seed", "5", "--json"]) == 0
        summary = json.loads(capsys.readouterr().out)
        assert summary["version"] == version
        assert summary["backend"] == backend and summary["backend_warning"] is None
        worlds[backend] = np.load(out)
    assert parity_difference(worlds["pytorch"][:, 0], worlds["onnxruntime"][:, 0])[0] <= PARITY_OUTLIER_FRACTION
