"""Which inference backend samples a loaded world model, and the fall-back that keeps a model serving.

``pytorch`` samples with the network itself. ``onnxruntime`` exports the sampling graph and runs it in ONNX
Runtime (``worldmodel.onnx_runtime``), after checking that it samples what PyTorch samples for the same noise. A
model whose export, compilation or check fails still samples, through PyTorch: the reason is logged as a warning
and kept in ``backend_warning``, which serving reports. A backend is never a reason for an outage.

    >>> model = load_sampler(path, InferenceConfig(backend="onnxruntime", num_threads=1))   # doctest: +SKIP
    >>> model.backend, model.backend_warning                                                 # doctest: +SKIP
    ('onnxruntime', None)
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:  # torch loads only when a model is loaded: the settings import this module for its defaults
    from worldmodel.model import WorldModel

log = logging.getLogger(__name__)

Backend = Literal["pytorch", "onnxruntime"]
BACKENDS: tuple[Backend, ...] = ("pytorch", "onnxruntime")


@dataclass(frozen=True)
class InferenceConfig:
    """How a served model samples. ``num_threads`` and ``spin`` size the runtime's own thread pool (torch's
    threads are set by the caller, as before)."""

    backend: Backend = "onnxruntime"  # it sampled faster than PyTorch (docs/inference-backend.md)
    device: str = "auto"
    num_threads: int | None = None
    spin: bool = False


def with_backend(model: WorldModel, config: InferenceConfig) -> WorldModel:
    """``model`` sampling through ``config.backend``; the PyTorch model itself, with ``backend_warning`` set,
    when that backend cannot take it."""
    if config.backend == "pytorch":
        return model
    try:
        from worldmodel.onnx_runtime import OnnxWorldModel

        return OnnxWorldModel.from_model(model, num_threads=config.num_threads, spin=config.spin)
    except Exception as exc:  # any failure (export, a runtime missing, the parity check) keeps PyTorch serving
        return _fall_back(model, config.backend, f"{type(exc).__name__}: {exc}")


def _fall_back(model: WorldModel, backend: Backend, reason: str) -> WorldModel:
    model.backend_warning = f"serving {model.version} through PyTorch: the {backend} backend failed ({reason})"
    log.warning("%s", model.backend_warning)
    return model


def load_sampler(checkpoint_dir: Path | str, config: InferenceConfig) -> WorldModel:
    """Load a checkpoint (``WorldModel.load``) and put it on ``config``'s backend."""
    from worldmodel.model import WorldModel

    return with_backend(WorldModel.load(checkpoint_dir, device=config.device), config)
