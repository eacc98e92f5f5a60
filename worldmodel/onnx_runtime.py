"""Sampling through ONNX Runtime: the sampling graph exported once per model, run by a compiled session.

Two graphs, both with a dynamic batch axis: the encoder (S partial states to the activations the decoder reads)
and the decoder with its noise as inputs (the encoder activations, which state each sample reads, one latent
noise tensor per decoder block, the temperature, and the mixture head's uniforms). Noise is still drawn by
``worldmodel.noise.draw_noise`` exactly as the PyTorch path draws it, so a seed gives the same worlds on either
backend up to float rounding (``PARITY_ATOL``).

The export is cached in the checkpoint folder, under ``onnx/<model version>-torch<v>-ort<v>/``, written as one
atomic folder: a server that loads the model again (a restart, a rollback) reads it instead of exporting. A
folder that cannot be written (a read-only volume) only costs the cache: the graphs are exported in memory.

    >>> model = OnnxWorldModel.from_model(WorldModel.load(path))      # doctest: +SKIP
    >>> model.sample(state, n=32, seed=7)                              # same API as WorldModel
"""

from __future__ import annotations

import copy
import logging
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from durable.atomic import atomic_folder
from worldmodel.blocks import match_width
from worldmodel.errors import WorldModelError
from worldmodel.hvae import HierarchicalVAE
from worldmodel.model import WorldModel
from worldmodel.noise import SampleNoise, draw_noise
from worldmodel.state import partial_input

log = logging.getLogger(__name__)

OPSET = 17
CACHE_DIR = "onnx"
ENCODER_FILE = "encoder.onnx"
DECODER_FILE = "decoder.onnx"

# Exported samples agree with PyTorch's for the same noise within PARITY_ATOL (absolute, in [0, 1]) on all but
# at most PARITY_OUTLIER_FRACTION of the values. The outliers allow for discontinuous draws: the mixture head picks
# a component by comparing a cumulative sum with a uniform, and a rounding difference at that edge picks another.
PARITY_ATOL = 1e-4
PARITY_OUTLIER_FRACTION = 1e-3


class ExportError(WorldModelError, RuntimeError):
    """The sampling graph could not be exported or compiled (an unsupported operation, a runtime missing)."""


class ParityError(WorldModelError, RuntimeError):
    """The exported graph's samples differ from PyTorch's for the same noise beyond the stated tolerance."""


def runtime_version() -> str:
    import onnxruntime

    return str(onnxruntime.__version__)


def decoder_resolutions(network: HierarchicalVAE) -> list[int]:
    """The encoder resolutions the decoder reads, in the order the graphs pass them."""
    return sorted({block.resolution for block in network.decoder._typed_blocks})


class _EncoderGraph(nn.Module):
    """``Encoder.forward`` with its resolutions fixed at build time: traced, a tensor's shape is a tensor, so the
    original's ``{h.shape[-1]: h}`` bookkeeping cannot key a dict."""

    def __init__(self, network: HierarchicalVAE) -> None:
        super().__init__()
        self.encoder = network.partial_encoder
        self.grid = network.config.grid_size
        self.top = network.config.network_grid
        self.outputs = decoder_resolutions(network)
        self.resolutions: list[int] = []
        with torch.no_grad():
            h = self.encoder.embed(torch.zeros(1, 3, self.grid, self.grid))
            for block in self.encoder.blocks:
                h = block(h)
                self.resolutions.append(int(h.shape[-1]))
                h = match_width(h, self.encoder.widths[self.resolutions[-1]])

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        h = self.encoder.embed(x)
        acts = {self.top: h}
        for block, res in zip(self.encoder.blocks, self.resolutions, strict=True):
            h = match_width(block(h), self.encoder.widths[res])
            acts[res] = h
        return tuple(acts[r] for r in self.outputs)


class _DecoderGraph(nn.Module):
    """``decode_samples`` as one group: the blocks' sampling path, then the head's sample. The group split and the
    slicing by sample index of ``Decoder.forward_sample`` would be traced as constants of the example batch."""

    def __init__(self, network: HierarchicalVAE) -> None:
        super().__init__()
        self.network = network
        self.resolutions = decoder_resolutions(network)
        self.n_blocks = len(network.latent_shapes())

    def forward(self, index: torch.Tensor, temperature: torch.Tensor, *rest: torch.Tensor) -> torch.Tensor:
        n_res = len(self.resolutions)
        acts = dict(zip(self.resolutions, rest[:n_res], strict=True))
        eps = rest[n_res : n_res + self.n_blocks]
        uniforms = rest[n_res + self.n_blocks] if len(rest) > n_res + self.n_blocks else None
        decoder = self.network.decoder
        states = decoder._start()
        for block, e in zip(decoder._typed_blocks, eps, strict=True):
            block.forward_sample(states, acts[block.resolution], index, e, temperature)
        head = self.network.head
        return head.sample(head(states[decoder.grid_size]), uniforms)


def _names(network: HierarchicalVAE) -> tuple[list[str], list[str]]:
    acts = [f"acts_{r}" for r in decoder_resolutions(network)]
    eps = [f"eps_{i}" for i in range(len(network.latent_shapes()))]
    return acts, eps


def export_graphs(network: HierarchicalVAE) -> tuple[bytes, bytes]:
    """The (encoder, decoder) ONNX graphs of a network, as bytes.

    The TorchScript-based exporter (``dynamo=False``) is used: it needs nothing beyond torch, and traces this
    code's shape-dependent Python as it runs. The example batch holds two states and three samples, so the
    per-sample gather of a merged request is what gets traced (one state then gathers row 0, equally right).
    """
    if next(network.parameters()).device.type != "cpu":  # exported from a CPU copy; the served one stays put
        network = copy.deepcopy(network).cpu()
    grid = network.config.grid_size
    act_names, eps_names = _names(network)
    encoder = _EncoderGraph(network)
    decoder = _DecoderGraph(network)
    x = torch.zeros(2, 3, grid, grid)
    uniform_shape = (network.n_uniforms, grid, grid) if network.n_uniforms else None
    noise = draw_noise([1, 2, 3], network.latent_shapes(), torch.device("cpu"), uniform_shape)
    index = torch.tensor([0, 1, 1], dtype=torch.int64)
    temperature = torch.ones(3, 1, 1, 1)
    extra = [noise.uniforms] if noise.uniforms is not None else []
    uni_names = ["uniforms"] if noise.uniforms is not None else []
    states_axis = {0: "states"}
    samples_axis = {0: "samples"}
    try:
        with tempfile.TemporaryDirectory(prefix="pwm-onnx-") as tmp, torch.no_grad(), warnings.catch_warnings():
            encoder_out, decoder_out = Path(tmp) / ENCODER_FILE, Path(tmp) / DECODER_FILE
            # The tracer warns about every Python branch on a shape; those branches are the ones described above.
            warnings.simplefilter("ignore")
            acts = encoder(x)
            torch.onnx.export(
                encoder,
                (x,),
                encoder_out,
                dynamo=False,
                input_names=["x"],
                output_names=act_names,
                dynamic_axes={"x": states_axis, **dict.fromkeys(act_names, states_axis)},
                opset_version=OPSET,
            )
            torch.onnx.export(
                decoder,
                (index, temperature, *acts, *noise.latents, *extra),
                decoder_out,
                dynamo=False,
                input_names=["index", "temperature", *act_names, *eps_names, *uni_names],
                output_names=["samples"],
                dynamic_axes={
                    "index": samples_axis,
                    "temperature": samples_axis,
                    **dict.fromkeys(act_names, states_axis),
                    **dict.fromkeys([*eps_names, *uni_names, "samples"], samples_axis),
                },
                opset_version=OPSET,
            )
            return encoder_out.read_bytes(), decoder_out.read_bytes()
    except Exception as exc:  # the exporter raises several types (unsupported operator, symbolic errors)
        first_line = str(exc).splitlines()[0] if str(exc) else ""
        raise ExportError(f"ONNX export failed: {type(exc).__name__}: {first_line}") from exc


def cache_folder(checkpoint: Path, version: str) -> Path:
    """Where a checkpoint's exported graphs live: keyed by model version and the exporter's and runtime's
    versions, since a graph exported by one torch or optimised for one runtime need not suit another."""
    return Path(checkpoint) / CACHE_DIR / f"{version}-torch{torch.__version__}-ort{runtime_version()}"


def load_or_export(model: WorldModel) -> tuple[bytes, bytes, bool]:
    """The model's (encoder, decoder) graphs from its cache, else exported (and cached when it has a folder).
    The flag says whether they were exported now."""
    folder = cache_folder(model.path, model.version) if model.path is not None else None
    if folder is not None and (folder / DECODER_FILE).is_file():
        try:
            return (folder / ENCODER_FILE).read_bytes(), (folder / DECODER_FILE).read_bytes(), False
        except OSError as exc:
            log.warning("cannot read cached ONNX graphs in %s (%s); exporting again", folder, exc)
    started = time.perf_counter()
    encoder, decoder = export_graphs(model.network)
    log.info("exported %s's sampling graph to ONNX in %.1f s", model.version, time.perf_counter() - started)
    if folder is not None:
        try:
            # A concurrent loader of the same version may have written it first: the same content, kept.
            with atomic_folder(folder) as tmp:
                (tmp / ENCODER_FILE).write_bytes(encoder)
                (tmp / DECODER_FILE).write_bytes(decoder)
        except OSError as exc:
            log.warning("cannot cache the ONNX graphs in %s (%s); they are exported at every load", folder, exc)
    return encoder, decoder, True


def providers() -> list[str]:
    """CUDA when this onnxruntime build has it, else the CPU."""
    import onnxruntime

    available = onnxruntime.get_available_providers()
    return [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in available]


def make_session(graph: bytes, num_threads: int | None = None, spin: bool = False) -> Any:
    """A session with every graph optimisation on (operator fusions and the CPU's blocked layouts).

    ``num_threads`` sizes its own thread pool (None: the runtime's default, all cores). ``spin`` False makes idle
    threads sleep, as the settings' passive wait does for OpenMP: a spinning pool steals a core from the
    processes beside it."""
    import onnxruntime

    options = onnxruntime.SessionOptions()
    options.graph_optimization_level = onnxruntime.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.execution_mode = onnxruntime.ExecutionMode.ORT_SEQUENTIAL
    options.inter_op_num_threads = 1
    if num_threads is not None:
        options.intra_op_num_threads = num_threads
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
    options.log_severity_level = 3  # errors only: the optimiser's notes are not the service's concern
    try:
        return onnxruntime.InferenceSession(graph, options, providers=providers())
    except Exception as exc:  # onnxruntime's own error types (a kernel not implemented, an invalid graph)
        raise ExportError(f"ONNX Runtime cannot run the graph: {str(exc).splitlines()[0]}") from None


def parity_states(grid: int) -> NDArray[np.float32]:
    """Two (3, H, W) partial states in [0, 1] for the parity check: the lower half seen with a road through it,
    and the same turned upside down (the upper half seen)."""
    state = np.zeros((3, grid, grid), dtype=np.float32)
    state[0] = 0.5
    state[0, grid // 2 :] = 0.0
    state[0, grid // 2 :, grid // 2 - grid // 16 : grid // 2 + grid // 16] = 1.0
    state[1, grid // 2 :] = 0.3 * state[0, grid // 2 :]
    state[2, grid // 2 :] = 1.0
    return np.stack([state, state[:, ::-1]])


def parity_difference(expected: NDArray[np.float32], actual: NDArray[np.float32]) -> tuple[float, float]:
    """(fraction of values off by more than PARITY_ATOL, largest difference)."""
    diff = np.abs(expected.astype(np.float64) - actual.astype(np.float64))
    return float((diff > PARITY_ATOL).mean()), float(diff.max(initial=0.0))


def runtime_chunk(network: HierarchicalVAE, sample_chunk: int, group_bytes: int | None) -> int:
    """Samples per decoder run. The graph has no group split (``Decoder.forward_sample``), so the chunk itself is
    bounded the same way: the finest block's state for one run stays within ``group_bytes`` (the CPU's cache
    budget; None: no bound), and the coarse blocks run per chunk."""
    if group_bytes is None:
        return sample_chunk
    finest = network.decoder._typed_blocks[-1]
    size = finest.group_size(group_bytes, torch.finfo(torch.float32).bits // 8)
    return max(1, min(sample_chunk, size if size is not None else sample_chunk))


class OnnxWorldModel(WorldModel):
    """A :class:`WorldModel` whose sampling runs in ONNX Runtime; request checks and noise stay PyTorch's.

    It keeps the network (on the CPU) for :meth:`check_parity` and :meth:`reference`, the PyTorch model a
    failed check falls back to."""

    backend = "onnxruntime"

    def __init__(
        self,
        model: WorldModel,
        encoder: bytes,
        decoder: bytes,
        *,
        num_threads: int | None = None,
        spin: bool = False,
        exported: bool = True,
    ) -> None:
        super().__init__(
            model.network, model.version, model.device, model.path, model.group_bytes, model.road_temperature
        )
        self._reference = model
        self.exported = exported  # False: the graphs came from the cache
        self._encoder = make_session(encoder, num_threads, spin)
        self._decoder = make_session(decoder, num_threads, spin)
        self._act_names, self._eps_names = _names(model.network)
        self.chunk = runtime_chunk(model.network, model.config.sample_chunk, model.group_bytes)

    @classmethod
    def from_model(
        cls, model: WorldModel, *, num_threads: int | None = None, spin: bool = False, check: bool = True
    ) -> OnnxWorldModel:
        """Export (or read from the cache) and compile ``model``'s graphs; with ``check``, :meth:`check_parity`.
        Raises :class:`ExportError` or :class:`ParityError`."""
        encoder, decoder, exported = load_or_export(model)
        onnx_model = cls(model, encoder, decoder, num_threads=num_threads, spin=spin, exported=exported)
        if check:
            onnx_model.check_parity()
        return onnx_model

    def reference(self) -> WorldModel:
        """The PyTorch model this one was exported from."""
        return self._reference

    def _encode(self, partial: NDArray[np.float32]) -> dict[str, NDArray[Any]]:
        acts = self._encoder.run(None, {"x": np.ascontiguousarray(partial, dtype=np.float32)})
        return dict(zip(self._act_names, acts, strict=True))

    def _decode(
        self, acts: dict[str, NDArray[Any]], owner: NDArray[np.int64], noise: SampleNoise, temps: NDArray[np.float32]
    ) -> NDArray[np.float32]:
        feed: dict[str, NDArray[Any]] = {
            "index": owner,
            "temperature": np.ascontiguousarray(temps.reshape(-1, 1, 1, 1)),
            **acts,
            **{name: e.cpu().numpy() for name, e in zip(self._eps_names, noise.latents, strict=True)},
        }
        if noise.uniforms is not None:
            feed["uniforms"] = noise.uniforms.cpu().numpy()
        return np.asarray(self._decoder.run(None, feed)[0], dtype=np.float32)

    def check_parity(self, n: int = 2, seed: int = 0) -> tuple[float, float]:
        """Compare this graph's samples with PyTorch's for the same noise (a partly observed state, ``n``
        samples, two temperatures); :class:`ParityError` beyond the tolerance. Returns the outlier fraction and
        the largest difference. Compared before the storage convention (intensity zeroed off road), whose
        threshold at road 0.5 would turn a rounding difference into a whole intensity value."""
        partial = partial_input(parity_states(self.grid_size))
        owner = np.arange(n, dtype=np.int64) % 2
        seeds = [seed + j for j in range(n)]
        temps = np.where(np.arange(n) % 2 == 0, 1.0, 0.5).astype(np.float32)
        expected = self._reference.decode_raw(partial, owner, seeds, temps)
        actual = self.decode_raw(partial, owner, seeds, temps)
        outliers, largest = parity_difference(expected, actual)
        if not outliers <= PARITY_OUTLIER_FRACTION:  # NaN fails too
            raise ParityError(
                f"exported samples differ from PyTorch's: {outliers:.2%} of values by more than {PARITY_ATOL:g} "
                f"(largest {largest:.3g}; allowed {PARITY_OUTLIER_FRACTION:.2%})"
            )
        return outliers, largest
