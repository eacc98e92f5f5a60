"""World-model checkpoints: one immutable folder per step of a training run, a ``latest`` file naming the newest.

A checkpoint folder holds ``config.json`` (model and training config), ``model.safetensors`` (raw weights),
``ema.safetensors`` (the EMA weights, which serve), ``optimizer.safetensors`` (AdamW state as tensors; the rest
of the optimizer state as JSON in its metadata) and ``state.json`` (step, version, RNG states, skipped updates,
loss history). How the folder and ``latest`` are written and read back (atomically, pickle-free, damage a
``CheckpointError``) is ``worldmodel.checkpoint_folder``'s; this module decides the files and the version.

Only a resume needs the raw weights and the optimizer state (``TRAINING_ONLY``): sampling and a fine-tune read the
EMA weights, so a published version holds ``SERVED_FILES`` alone, a quarter of a run's checkpoint.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from pydantic import ValidationError

from worldmodel.checkpoint_folder import (
    join_optimizer_state,
    new_checkpoint_folder,
    read_json,
    read_pointer,
    read_tensor_metadata,
    read_tensors,
    require_files,
    split_optimizer_state,
    write_json,
    write_pointer,
    write_tensors,
)
from worldmodel.errors import CheckpointError
from worldmodel.presets import ModelConfig

FORMAT = "pwm-worldmodel/1"
FILES = ("config.json", "model.safetensors", "ema.safetensors", "optimizer.safetensors", "state.json")
TRAINING_ONLY = ("model.safetensors", "optimizer.safetensors")  # what only a resume reads
SERVED_FILES = tuple(name for name in FILES if name not in TRAINING_ONLY)
LATEST = "latest"
_STEP_DIR = re.compile(r"step-\d{8}")


@dataclass(frozen=True)
class CheckpointInfo:
    """A checkpoint that was written: its folder, version string and step."""

    path: Path
    version: str
    step: int


@dataclass
class LoadedCheckpoint:
    """A checkpoint's JSON parts (weights are loaded on demand with :func:`load_tensors`)."""

    path: Path
    model: ModelConfig
    train: dict[str, Any]
    state: dict[str, Any]

    @property
    def version(self) -> str:
        return str(self.state["version"])

    @property
    def step(self) -> int:
        return int(self.state["step"])


def optimizer_to_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """An optimizer's state as ``state.<param>.<key>`` tensors plus JSON (param groups, ``<param>.<key>`` scalars)."""
    sd = optimizer.state_dict()
    tensors, scalars = split_optimizer_state(sd, "state")
    flat = {f"{pid}.{key}": value for pid, values in scalars.items() for key, value in values.items()}
    return tensors, {"param_groups": sd["param_groups"], "scalars": flat}


def optimizer_from_tensors(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    """Inverse of :func:`optimizer_to_tensors`: a state dict for ``optimizer.load_state_dict``."""
    scalars: dict[int, dict[str, Any]] = {}
    for name, value in meta.get("scalars", {}).items():
        pid, key = name.split(".", 1)
        scalars.setdefault(int(pid), {})[key] = value
    return join_optimizer_state(tensors, "state", scalars, meta["param_groups"])


def weights_digest(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def make_version(name: str, step: int, digest: str) -> str:
    """``<preset>-<step>-<12 hex of the EMA weights' sha256>``: stable for a folder, unique across runs."""
    return f"{name}-{step}-{digest[:12]}"


def write_checkpoint(
    run_dir: Path,
    *,
    step: int,
    model_config: ModelConfig,
    train_config: dict[str, Any],
    model_state: dict[str, torch.Tensor],
    ema_state: dict[str, torch.Tensor],
    optimizer: torch.optim.Optimizer,
    state: dict[str, Any],
) -> CheckpointInfo:
    """Write ``run_dir/step-XXXXXXXX`` atomically and point ``run_dir/latest`` at it."""
    name = f"step-{step:08d}"
    final = run_dir / name
    # The same step may be written again (a resumed run that stopped on a checkpoint step): replace it.
    with new_checkpoint_folder(final, replace=True) as tmp:
        meta = {"format": FORMAT}
        write_tensors(tmp / "model.safetensors", model_state, metadata=meta)
        write_tensors(tmp / "ema.safetensors", ema_state, metadata=meta)
        opt_tensors, opt_meta = optimizer_to_tensors(optimizer)
        write_tensors(tmp / "optimizer.safetensors", opt_tensors, metadata={**meta, "optimizer": json.dumps(opt_meta)})
        version = make_version(model_config.name, step, weights_digest(tmp / "ema.safetensors"))
        write_json(tmp / "config.json", {"format": FORMAT, "model": model_config.model_dump(), "train": train_config})
        write_json(tmp / "state.json", {**state, "step": step, "version": version, "format": FORMAT}, compact=True)
    write_pointer(run_dir / LATEST, name)
    return CheckpointInfo(path=final, version=version, step=step)


def resolve_checkpoint(path: Path) -> Path:
    """A checkpoint folder itself, or a run folder's ``latest`` checkpoint; :class:`CheckpointError` otherwise."""
    path = Path(path)
    if (path / "config.json").is_file():
        return path
    target = read_pointer(path / LATEST, _STEP_DIR)
    if target is not None:
        if (target / "config.json").is_file():
            return target
        raise CheckpointError(f"{path / LATEST} names {target.name}, which is incomplete")
    if not path.exists():
        raise CheckpointError(f"no checkpoint at {path}")
    raise CheckpointError(f"{path} is neither a checkpoint folder (config.json) nor a run folder (latest)")


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The newest checkpoint of a run folder, or None when the run has none yet."""
    if not (Path(run_dir) / LATEST).is_file():
        return None
    return resolve_checkpoint(run_dir)


def read_checkpoint(path: Path, *, resumable: bool = False) -> LoadedCheckpoint:
    """Read and check a checkpoint's JSON parts and that its weight files are present: the EMA weights (what
    serves and seeds a fine-tune), and with ``resumable`` the raw weights and optimizer state a resume needs too."""
    folder = resolve_checkpoint(path)
    require_files(folder, FILES if resumable else SERVED_FILES)
    config = read_json(folder / "config.json")
    state = read_json(folder / "state.json")
    if config.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {folder} is not a {FORMAT} checkpoint")
    try:
        model = ModelConfig.model_validate(config.get("model"))
    except ValidationError as exc:
        raise CheckpointError(f"checkpoint {folder} has an invalid model config: {exc.errors()[0]['msg']}") from None
    if not isinstance(state.get("step"), int) or not isinstance(state.get("version"), str):
        raise CheckpointError(f"checkpoint {folder} has no step or version in state.json")
    return LoadedCheckpoint(path=folder, model=model, train=dict(config.get("train") or {}), state=state)


def load_tensors(folder: Path, fname: str, device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    """One weights file of a checkpoint folder, on ``device``."""
    return read_tensors(Path(folder) / fname, device)


def load_optimizer_meta(folder: Path) -> dict[str, Any]:
    """The optimizer's JSON part, kept in ``optimizer.safetensors``' metadata."""
    path = Path(folder) / "optimizer.safetensors"
    try:
        return dict(json.loads(read_tensor_metadata(path)["optimizer"]))
    except (KeyError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"cannot read optimizer metadata in {path}: {exc}") from None


def verify_version(loaded: LoadedCheckpoint) -> None:
    """The EMA weights on disk are the ones the version names (catches a swapped or corrupted file)."""
    digest = weights_digest(loaded.path / "ema.safetensors")
    if make_version(loaded.model.name, loaded.step, digest) != loaded.version:
        raise CheckpointError(f"checkpoint {loaded.path}: ema.safetensors does not match version {loaded.version}")
