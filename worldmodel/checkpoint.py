"""Checkpoint folders: safetensors weights plus JSON, written atomically, never pickled.

A training run folder holds one immutable folder per checkpoint (``step-00000300/``) and a ``latest`` file
naming the newest. A checkpoint folder holds ``config.json`` (model and training config), ``model.safetensors``
(raw weights), ``ema.safetensors`` (the EMA weights, which serve), ``optimizer.safetensors`` (AdamW state as
tensors; the rest of the optimizer state as JSON in its metadata) and ``state.json`` (step, version, RNG
states, skipped updates, loss history). Each folder is written under a temporary name, fsynced, then renamed
into place; ``latest`` is replaced the same way, so a crash leaves either the old or the new checkpoint.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from pydantic import ValidationError
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from worldmodel.errors import CheckpointError
from worldmodel.presets import ModelConfig

FORMAT = "pwm-worldmodel/1"
FILES = ("config.json", "model.safetensors", "ema.safetensors", "optimizer.safetensors", "state.json")
_STEP_DIR = re.compile(r"^step-\d{8}$")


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


def _fsync_file(path: Path) -> None:
    with open(path, "rb") as fh:
        os.fsync(fh.fileno())


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_json(path: Path, data: dict[str, Any], compact: bool = False) -> None:
    path.write_text(json.dumps(data, sort_keys=True, indent=None if compact else 2))


def _cpu_tensors(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().to("cpu").contiguous().clone() for k, v in state.items()}


def optimizer_to_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Flatten an optimizer state dict to ``state.<param>.<key>`` tensors plus JSON for everything else."""
    sd = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, Any] = {}
    for pid, entry in sd["state"].items():
        for key, value in entry.items():
            if torch.is_tensor(value):
                tensors[f"state.{pid}.{key}"] = value
            else:
                scalars[f"{pid}.{key}"] = value
    return _cpu_tensors(tensors), {"param_groups": sd["param_groups"], "scalars": scalars}


def optimizer_from_tensors(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    """Inverse of :func:`optimizer_to_tensors`: a state dict for ``optimizer.load_state_dict``."""
    state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        _, pid, key = name.split(".", 2)
        state.setdefault(int(pid), {})[key] = value
    for name, value in meta.get("scalars", {}).items():
        pid, key = name.split(".", 1)
        state.setdefault(int(pid), {})[key] = value
    return {"state": state, "param_groups": meta["param_groups"]}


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
    run_dir.mkdir(parents=True, exist_ok=True)
    name = f"step-{step:08d}"
    final = run_dir / name
    tmp = run_dir / f".tmp-{name}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        meta = {"format": FORMAT}
        save_file(_cpu_tensors(model_state), tmp / "model.safetensors", metadata=meta)
        save_file(_cpu_tensors(ema_state), tmp / "ema.safetensors", metadata=meta)
        opt_tensors, opt_meta = optimizer_to_tensors(optimizer)
        save_file(opt_tensors, tmp / "optimizer.safetensors", metadata={**meta, "optimizer": json.dumps(opt_meta)})
        version = make_version(model_config.name, step, weights_digest(tmp / "ema.safetensors"))
        _write_json(tmp / "config.json", {"format": FORMAT, "model": model_config.model_dump(), "train": train_config})
        _write_json(tmp / "state.json", {**state, "step": step, "version": version, "format": FORMAT}, compact=True)
        for fname in FILES:
            _fsync_file(tmp / fname)
        _fsync_dir(tmp)
        if final.exists():  # the same step written again (a resumed run that stopped on a checkpoint step)
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _replace_text(run_dir / "latest", name + "\n")
    _fsync_dir(run_dir)
    return CheckpointInfo(path=final, version=version, step=step)


def _replace_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}")
    with open(tmp, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def resolve_checkpoint(path: Path) -> Path:
    """A checkpoint folder itself, or a run folder's ``latest`` checkpoint; :class:`CheckpointError` otherwise."""
    path = Path(path)
    if (path / "config.json").is_file():
        return path
    latest = path / "latest"
    if latest.is_file():
        name = latest.read_text().strip()
        if not _STEP_DIR.match(name):  # never follow a path out of the run folder
            raise CheckpointError(f"{latest} names {name!r}, not a checkpoint folder")
        target = path / name
        if (target / "config.json").is_file():
            return target
        raise CheckpointError(f"{latest} names {name}, which is missing or incomplete")
    if not path.exists():
        raise CheckpointError(f"no checkpoint at {path}")
    raise CheckpointError(f"{path} is neither a checkpoint folder (config.json) nor a run folder (latest)")


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The newest checkpoint of a run folder, or None when the run has none yet."""
    if not (Path(run_dir) / "latest").is_file():
        return None
    return resolve_checkpoint(run_dir)


def read_checkpoint(path: Path) -> LoadedCheckpoint:
    """Read and check a checkpoint's JSON parts and that every weight file is present."""
    folder = resolve_checkpoint(path)
    for fname in FILES:
        if not (folder / fname).is_file():
            raise CheckpointError(f"checkpoint {folder} lacks {fname}")
    try:
        config = json.loads((folder / "config.json").read_text())
        state = json.loads((folder / "state.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"checkpoint {folder} has unreadable JSON: {exc}") from None
    if not isinstance(config, dict) or config.get("format") != FORMAT or not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {folder} is not a {FORMAT} checkpoint")
    try:
        model = ModelConfig.model_validate(config.get("model"))
    except ValidationError as exc:
        raise CheckpointError(f"checkpoint {folder} has an invalid model config: {exc.errors()[0]['msg']}") from None
    if not isinstance(state.get("step"), int) or not isinstance(state.get("version"), str):
        raise CheckpointError(f"checkpoint {folder} has no step or version in state.json")
    return LoadedCheckpoint(path=folder, model=model, train=dict(config.get("train") or {}), state=state)


def load_tensors(folder: Path, fname: str, device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    """Load one safetensors file, mapping every failure (torn file, bad header) to :class:`CheckpointError`."""
    path = Path(folder) / fname
    try:
        return load_file(path, device=str(device))
    except (SafetensorError, OSError, RuntimeError, ValueError) as exc:
        raise CheckpointError(f"cannot read {path}: {exc}") from None


def load_optimizer_meta(folder: Path) -> dict[str, Any]:
    from safetensors import safe_open

    path = Path(folder) / "optimizer.safetensors"
    try:
        with safe_open(str(path), "pt") as fh:
            meta = fh.metadata() or {}
        return dict(json.loads(meta["optimizer"]))
    except (SafetensorError, OSError, KeyError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"cannot read optimizer metadata in {path}: {exc}") from None


def verify_version(loaded: LoadedCheckpoint) -> None:
    """The EMA weights on disk are the ones the version names (catches a swapped or corrupted file)."""
    digest = weights_digest(loaded.path / "ema.safetensors")
    if make_version(loaded.model.name, loaded.step, digest) != loaded.version:
        raise CheckpointError(f"checkpoint {loaded.path}: ema.safetensors does not match version {loaded.version}")
