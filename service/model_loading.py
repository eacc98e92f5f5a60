"""Loading a world-model version for serving: what serving needs of a model, the loaders (PyTorch, or the
configured inference backend), and the smoke test a version passes before it is served.

``service.serving`` batches requests over what these load; ``pwm sample`` and ``pwm predict`` load through
:func:`get_inference_config` the same way the server does.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from perception.grid import N_CHANNELS, UNSEEN_ROAD, Channel
from service.registry import ModelVersion

if TYPE_CHECKING:
    from service.settings import Settings
    from worldmodel.inference import InferenceConfig


class ServableModel(Protocol):
    """What serving needs of ``worldmodel.model.WorldModel``."""

    @property
    def grid_size(self) -> int: ...

    def sample(
        self,
        state: NDArray[np.float32],
        n: int,
        temperature: float = 1.0,
        seed: int | None = None,
        keep_observed: bool = False,
    ) -> NDArray[np.float32]: ...


ModelLoader = Callable[[ModelVersion], ServableModel]


def load_world_model(version: ModelVersion) -> ServableModel:
    """Load a registered world-model checkpoint folder (the default loader)."""
    from worldmodel.model import WorldModel  # torch and the networks load only when a model is needed

    model: ServableModel = WorldModel.load(version.path, device="auto")
    return model


def get_inference_config(settings: Settings, num_threads: int | None = None) -> InferenceConfig:
    """The inference backend the settings choose; ``num_threads`` sizes its thread pool (the caller's budget)."""
    from worldmodel.inference import InferenceConfig

    return InferenceConfig(
        backend=settings.inference.backend,
        device=settings.worldmodel.device,
        num_threads=num_threads,
        spin=not settings.threads.passive_wait,
    )


def backend_loader(config: InferenceConfig) -> ModelLoader:
    """A loader that puts each loaded version on ``config``'s backend (falling back to PyTorch, never failing
    for the backend's sake: ``worldmodel.inference``)."""

    def load(version: ModelVersion) -> ServableModel:
        from worldmodel.inference import load_sampler

        model: ServableModel = load_sampler(version.path, config)
        return model

    return load


@dataclass
class LoadedModel:
    """The served model and its registry entry; replaced whole on a swap, never mutated."""

    model: ServableModel
    version: ModelVersion
    loaded_at: float


def load_and_check(loader: ModelLoader, version: ModelVersion) -> ServableModel:
    """``version`` loaded by ``loader`` and smoke-tested: one sample of an empty state has the right shape and is
    finite and in [0, 1]; ``ValueError`` otherwise (the server then keeps the model it has)."""
    model = loader(version)
    size = int(model.grid_size)
    # Nothing observed: road at its unseen value, every other channel zero.
    empty = np.zeros((N_CHANNELS, size, size), dtype=np.float32)
    empty[Channel.ROAD] = UNSEEN_ROAD
    out = np.asarray(model.sample(empty, 1, temperature=1.0, seed=0))
    if out.shape != (1, 2, size, size):
        raise ValueError(f"smoke test: sample shape {out.shape}, expected (1, 2, {size}, {size})")
    if not np.isfinite(out).all() or out.min() < 0 or out.max() > 1:
        raise ValueError("smoke test: samples are not finite values in [0, 1]")
    return model
