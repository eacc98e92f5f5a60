"""The served world model: load a checkpoint's EMA weights and sample complete worlds from partial states.

    >>> model = WorldModel.load("var/checkpoints/world-model/bev64-cpu-20240101T000000Z")   # doctest: +SKIP
    >>> worlds = model.sample(state, n=32, seed=7)   # (32, 2, 64, 64): road probability, intensity

Sample j of a call with seed s draws its noise from a generator seeded by (s, j) alone, so chunking and
request merging (:meth:`WorldModel.sample_many`) do not change a result beyond float rounding of batched
convolutions (about 1e-6).
"""

from __future__ import annotations

import logging
import math
import secrets
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from numpy.typing import NDArray

from perception.grid import Channel
from worldmodel.calibration import read_temperature
from worldmodel.checkpoint import LoadedCheckpoint, load_tensors, read_checkpoint, verify_version
from worldmodel.device import resolve_device
from worldmodel.errors import CheckpointError, InvalidRequestError
from worldmodel.hvae import HierarchicalVAE
from worldmodel.noise import SampleNoise, derive_seed, draw_noise
from worldmodel.presets import ModelConfig
from worldmodel.state import observed_mask, partial_input, validate_state

log = logging.getLogger(__name__)

MAX_TEMPERATURE = 10.0

# Decoder state per group of samples on the CPU (see Decoder.forward_sample): sized to stay in the cores' L2
# caches, so a group's activations are reused from cache instead of memory. benchmarks/bench_worldmodel.py
# sweeps it; the figures that chose it are in docs/measurements.md.
CPU_GROUP_BYTES = 4 * 1024 * 1024


class WorldModel:
    """A loaded HVAE (EMA weights) in inference mode on one device."""

    # Which inference backend samples, and why it is not the one asked for (see worldmodel.inference).
    backend: str = "pytorch"
    backend_warning: str | None = None

    def __init__(
        self,
        network: HierarchicalVAE,
        version: str,
        device: torch.device,
        path: Path | None = None,
        group_bytes: int | None | Literal["auto"] = "auto",
        road_temperature: float = 1.0,
    ):
        """``group_bytes`` bounds the decoder state of one group of samples (None: one group per chunk). "auto" is
        ``CPU_GROUP_BYTES`` on the CPU, where cache-sized groups are faster, and None on an accelerator, which
        wants the widest batch. ``road_temperature``: the temperature fitted for the samples' mean road
        probability (``worldmodel.calibration``; 1.0: none fitted); sampling does not use it."""
        # Frozen: serving never needs gradients (and autograd hooks, e.g. FLOP counters, then stay out of the way).
        self.network = network.to(device).eval().requires_grad_(False)
        # NHWC weights let oneDNN pick faster convolution kernels on the CPU (docs/measurements.md). Values agree
        # up to float rounding.
        if device.type == "cpu":
            self.network.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # untyped overload
        self.version = version
        self.device = device
        self.path = path
        if group_bytes == "auto":
            group_bytes = CPU_GROUP_BYTES if device.type == "cpu" else None
        self.group_bytes = group_bytes
        self.road_temperature = float(road_temperature)
        self.chunk = network.config.sample_chunk  # samples decoded per step (a backend may decode fewer)
        self._latent_shapes = network.latent_shapes()

    @classmethod
    def load(cls, checkpoint_dir: Path | str, device: str = "auto", verify: bool = True) -> WorldModel:
        """Load a checkpoint folder (or a run folder's latest checkpoint). ``verify`` re-hashes the weights."""
        loaded: LoadedCheckpoint = read_checkpoint(Path(checkpoint_dir))
        if verify:
            verify_version(loaded)
        torch_device = resolve_device(device)
        network = HierarchicalVAE(loaded.model)
        weights = load_tensors(loaded.path, "ema.safetensors")
        try:
            network.load_state_dict(weights, strict=True)
        except RuntimeError as exc:
            raise CheckpointError(f"{loaded.path}: weights do not fit config: {str(exc).splitlines()[0]}") from None
        log.info("loaded world model %s from %s on %s", loaded.version, loaded.path, torch_device)
        temperature = read_temperature(loaded.state)
        return cls(network, loaded.version, torch_device, loaded.path, road_temperature=temperature)

    @property
    def uniform_shape(self) -> tuple[int, int, int] | None:
        """Shape of one sample's uniform noise (the mixture head's draws); None when the head needs none."""
        n_uniforms = self.network.n_uniforms
        return (n_uniforms, self.grid_size, self.grid_size) if n_uniforms else None

    def decode_raw(
        self,
        partial: NDArray[np.float32],
        owner: NDArray[np.int64],
        sample_seeds: Sequence[int],
        sample_temps: NDArray[np.float32],
    ) -> NDArray[np.float32]:
        """(n, 2, H, W) samples, before the storage convention: sample j conditioned on ``partial[owner[j]]``
        ((S, 3, H, W) in [-1, 1]), its noise drawn from ``sample_seeds[j]``, ``chunk`` samples at a time. An
        inference backend replaces the encoder and the decoder of a chunk (``_encode``, ``_decode``:
        ``worldmodel.onnx_runtime``); the noise is drawn here for every backend, on the model's device (a CUDA
        generator's stream is not the CPU's), so each backend decodes the same noise."""
        out = np.empty((len(owner), 2, self.grid_size, self.grid_size), dtype=np.float32)
        chunk = self.chunk
        with torch.inference_mode():
            acts = self._encode(partial)
            for start in range(0, len(owner), chunk):
                stop = min(start + chunk, len(owner))
                noise = draw_noise(sample_seeds[start:stop], self._latent_shapes, self.device, self.uniform_shape)
                out[start:stop] = self._decode(acts, owner[start:stop], noise, sample_temps[start:stop])
        return out

    def _encode(self, partial: NDArray[np.float32]) -> Any:
        """The encoder's activations of the partial states (whatever ``_decode`` takes)."""
        return self.network.encode_partial(torch.from_numpy(partial).to(self.device))

    def _decode(
        self, acts: Any, owner: NDArray[np.int64], noise: SampleNoise, temps: NDArray[np.float32]
    ) -> NDArray[np.float32]:
        """One chunk's samples (len(owner), 2, H, W)."""
        index = torch.from_numpy(owner).to(self.device)
        temp = torch.from_numpy(temps).to(self.device).view(-1, 1, 1, 1)
        decoded = self.network.decode_samples(acts, index, noise, temp, self.group_bytes)
        return np.asarray(decoded.float().cpu().numpy(), dtype=np.float32)

    @property
    def config(self) -> ModelConfig:
        return self.network.config

    @property
    def preset(self) -> str:
        return self.config.name

    @property
    def grid_size(self) -> int:
        return self.config.grid_size

    @property
    def max_samples(self) -> int:
        return self.config.max_samples

    def _check_request(self, n: object, temperature: object, seed: object) -> tuple[int, float, int]:
        if isinstance(n, bool) or not isinstance(n, int | np.integer):
            raise InvalidRequestError(f"n must be an integer, got {type(n).__name__}")
        if n <= 0 or n > self.max_samples:
            raise InvalidRequestError(f"n must be between 1 and {self.max_samples}, got {n}")
        if isinstance(temperature, bool) or not isinstance(temperature, int | float | np.floating | np.integer):
            raise InvalidRequestError(f"temperature must be a number, got {type(temperature).__name__}")
        t = float(temperature)
        if not math.isfinite(t) or t <= 0 or t > MAX_TEMPERATURE:
            raise InvalidRequestError(f"temperature must lie in (0, {MAX_TEMPERATURE}], got {temperature}")
        if seed is None:
            s = secrets.randbits(63)
        elif isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise InvalidRequestError(f"seed must be a non-negative integer, got {seed!r}")
        else:
            s = int(seed)
        return int(n), t, s

    def sample(
        self,
        state: NDArray[np.floating],
        n: int,
        temperature: float = 1.0,
        seed: int | None = None,
        keep_observed: bool = False,
    ) -> NDArray[np.float32]:
        """``n`` complete worlds (n, 2, H, W) float32 in [0, 1] (road probability, intensity) for one state.

        ``state`` is (6, H, W) (perception layout) or (3, H, W) (road, intensity, observed) in [0, 1].
        ``keep_observed`` copies the observed cells' road and intensity into every sample.
        """
        return self.sample_many([state], [n], [temperature], [seed], keep_observed=keep_observed)[0]

    def sample_many(
        self,
        states: Sequence[NDArray[np.floating]],
        ns: Sequence[int],
        temperatures: Sequence[float] | None = None,
        seeds: Sequence[int | None] | None = None,
        keep_observed: bool | Sequence[bool] = False,
    ) -> list[NDArray[np.float32]]:
        """Several requests merged: each state is encoded once, all samples decoded in shared chunks.

        Returns one (n_i, 2, H, W) array per request, equal (up to float rounding) to separate
        :meth:`sample` calls with the same seeds.
        """
        count = len(states)
        if count == 0:
            raise InvalidRequestError("no states given")
        temps = list(temperatures) if temperatures is not None else [1.0] * count
        seed_list = list(seeds) if seeds is not None else [None] * count
        keeps = [keep_observed] * count if isinstance(keep_observed, bool) else list(keep_observed)
        if not (len(ns) == len(temps) == len(seed_list) == len(keeps) == count):
            raise InvalidRequestError("states, ns, temperatures, seeds and keep_observed differ in length")
        checked = [validate_state(s, self.grid_size, what=f"state {i}") for i, s in enumerate(states)]
        requests = [self._check_request(n, t, s) for n, t, s in zip(ns, temps, seed_list, strict=True)]

        stacked = np.stack([s[: Channel.OBSERVED + 1] for s in checked])
        owner = np.concatenate([np.full(n, i, dtype=np.int64) for i, (n, _, _) in enumerate(requests)])
        sample_seeds = [derive_seed(s, j) for n, _, s in requests for j in range(n)]
        sample_temps = np.concatenate([np.full(n, t, dtype=np.float32) for n, t, _ in requests])
        out = self.decode_raw(partial_input(stacked), owner, sample_seeds, sample_temps)
        # Storage convention: intensity is 0 off road.
        out[:, 1] *= out[:, 0] >= 0.5
        results: list[NDArray[np.float32]] = []
        start = 0
        for (n, _, _), state, keep in zip(requests, checked, keeps, strict=True):
            worlds = out[start : start + n]
            start += n
            if keep:
                seen = observed_mask(state)
                worlds[:, 0][:, seen] = state[Channel.ROAD][seen]
                worlds[:, 1][:, seen] = state[Channel.INTENSITY][seen]
            results.append(worlds)
        return results
