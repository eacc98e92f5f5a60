"""Stage-1 checkpoints: safetensors weights + JSON config and state in one folder per version, written atomically.

Layout of ``<root>/<version>/``: ``config.json``, ``structure.safetensors``, ``texture.safetensors`` (the
generator), ``discriminator.safetensors``, ``optimizer.safetensors`` + ``state.json`` (steps, parent, losses,
optimizer hyper-parameters), and ``generator-raw.safetensors`` when the generator is averaged (texture.safetensors
then holds the average, which serves; the raw weights are training state).
``<root>/LATEST`` names the newest version. No pickles anywhere.

The version is a stable hash of the config and of the weights that decide x_star (structure and generator),
so identical weights give the identical version, and any change of them gives a new one.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors
from torch import Tensor

from worldmodel.errors import CheckpointError
from worldmodel.pseudo_gt.config import Stage1Config

VERSION_CHARS = 16
LATEST = "LATEST"
WEIGHT_FILES = ("structure", "texture", "discriminator")
RAW_GENERATOR = "generator-raw.safetensors"
# Config fields added after checkpoints were written: (section, field), each hashed only when it is not 0.
LATE_FIELDS = (("texture", "noise_channels"),)


@dataclass
class Stage1Checkpoint:
    """The contents of one checkpoint folder (weights as CPU tensors)."""

    config: Stage1Config
    structure: dict[str, Tensor]
    texture: dict[str, Tensor]
    discriminator: dict[str, Tensor] = field(default_factory=dict)
    optimizers: dict[str, dict[str, Any]] = field(default_factory=dict)  # torch optimizer state dicts
    generator_raw: dict[str, Tensor] = field(default_factory=dict)  # the trained weights behind an EMA texture
    state: dict[str, Any] = field(default_factory=dict)  # steps, parent, losses...


def stage1_version(config: Stage1Config, structure: dict[str, Tensor], texture: dict[str, Tensor]) -> str:
    """sha256 over the model config and every structure/generator tensor (name, dtype, shape, bytes)."""
    digest = hashlib.sha256()
    model_cfg = {"structure": config.to_json()["structure"], "texture": config.to_json()["texture"]}
    # Fields added after checkpoints were already written hash only when they differ from their default, so
    # those checkpoints keep their version (and still load).
    for part, name in LATE_FIELDS:
        if not model_cfg[part].get(name):
            model_cfg[part].pop(name, None)
    digest.update(json.dumps(model_cfg, sort_keys=True).encode())
    for prefix, tensors in (("structure", structure), ("texture", texture)):
        for name in sorted(tensors):
            t = tensors[name].detach().cpu().contiguous()
            digest.update(f"{prefix}.{name}|{t.dtype}|{tuple(t.shape)}|".encode())
            digest.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()[:VERSION_CHARS]


def _cpu(tensors: dict[str, Tensor]) -> dict[str, Tensor]:
    return {k: v.detach().cpu().contiguous().clone() for k, v in tensors.items()}


def _flatten_optimizers(optimizers: dict[str, dict[str, Any]]) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """Optimizer state dicts to named tensors + JSON (param groups and non-tensor state values)."""
    tensors: dict[str, Tensor] = {}
    meta: dict[str, Any] = {}
    for name, sd in optimizers.items():
        scalars: dict[str, dict[str, Any]] = {}
        for idx, values in sd.get("state", {}).items():
            for key, value in values.items():
                if isinstance(value, Tensor):
                    tensors[f"{name}.{idx}.{key}"] = value.detach().cpu().contiguous().clone()
                else:
                    scalars.setdefault(str(idx), {})[key] = value
        meta[name] = {"param_groups": sd.get("param_groups", []), "scalars": scalars}
    return tensors, meta


def _unflatten_optimizers(tensors: dict[str, Tensor], meta: dict[str, Any]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for name, info in meta.items():
        state: dict[int, dict[str, Any]] = {}
        for key, value in tensors.items():
            opt, idx, field_name = key.split(".", 2)
            if opt == name:
                state.setdefault(int(idx), {})[field_name] = value
        for idx, scalars in info.get("scalars", {}).items():
            state.setdefault(int(idx), {}).update(scalars)
        out[name] = {"state": state, "param_groups": info["param_groups"]}
    return out


def _write_bytes(path: Path, data: bytes) -> None:
    with open(path, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_latest(root: Path, version: str) -> None:
    """Point ``LATEST`` at ``version`` (temp file, fsync, rename)."""
    tmp = root / f".{LATEST}.{uuid.uuid4().hex}"
    _write_bytes(tmp, (version + "\n").encode())
    os.replace(tmp, root / LATEST)
    _fsync_dir(root)


def save_checkpoint(root: Path, ckpt: Stage1Checkpoint, mark_latest: bool = True) -> tuple[str, Path]:
    """Write ``ckpt`` under ``root/<version>`` atomically and return (version, folder).

    The folder is assembled under a temporary name and renamed into place, so a reader never sees half a
    checkpoint. Saving weights that already exist under their version is a no-op.
    """
    version = stage1_version(ckpt.config, ckpt.structure, ckpt.texture)
    root.mkdir(parents=True, exist_ok=True)
    final = root / version
    if not final.exists():
        tmp = root / f".tmp-{version}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        try:
            opt_tensors, opt_meta = _flatten_optimizers(ckpt.optimizers)
            state = {**ckpt.state, "version": version, "optimizers": opt_meta}
            _write_bytes(tmp / "config.json", json.dumps(ckpt.config.to_json(), indent=2, sort_keys=True).encode())
            _write_bytes(tmp / "structure.safetensors", save_tensors(_cpu(ckpt.structure)))
            _write_bytes(tmp / "texture.safetensors", save_tensors(_cpu(ckpt.texture)))
            _write_bytes(tmp / "discriminator.safetensors", save_tensors(_cpu(ckpt.discriminator)))
            _write_bytes(tmp / "optimizer.safetensors", save_tensors(opt_tensors))
            if ckpt.generator_raw:
                _write_bytes(tmp / RAW_GENERATOR, save_tensors(_cpu(ckpt.generator_raw)))
            _write_bytes(tmp / "state.json", json.dumps(state, indent=2, sort_keys=True, default=str).encode())
            _fsync_dir(tmp)
            os.replace(tmp, final)
            _fsync_dir(root)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    if mark_latest:
        write_latest(root, version)
    return version, final


def latest_checkpoint(root: Path) -> Path | None:
    """The folder ``LATEST`` names, or None when there is no checkpoint yet."""
    pointer = root / LATEST
    if not pointer.is_file():
        return None
    version = pointer.read_text().strip()
    folder = root / version
    if not version or not folder.is_dir():
        raise CheckpointError(f"{pointer} names {version!r}, which is not a checkpoint folder")
    return folder


def _read_tensors(path: Path) -> dict[str, Tensor]:
    try:
        return load_tensors(path.read_bytes())
    except FileNotFoundError as exc:
        raise CheckpointError(f"checkpoint file missing: {path}") from exc
    except Exception as exc:  # safetensors raises its own error types for torn or foreign files
        raise CheckpointError(f"checkpoint file {path} is corrupt: {exc}") from exc


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise CheckpointError(f"checkpoint file missing: {path}") from exc
    except (ValueError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"checkpoint file {path} is not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise CheckpointError(f"checkpoint file {path} must hold a JSON object")
    return data


def load_checkpoint(folder: Path, training_state: bool = False) -> Stage1Checkpoint:
    """Read a checkpoint folder; check that its weights still hash to the version it claims.

    With ``training_state`` the discriminator and optimizer states are read too (for resuming).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise CheckpointError(f"no stage-1 checkpoint at {folder}")
    config = Stage1Config.from_json(_read_json(folder / "config.json"))
    state = _read_json(folder / "state.json")
    structure = _read_tensors(folder / "structure.safetensors")
    texture = _read_tensors(folder / "texture.safetensors")
    version = stage1_version(config, structure, texture)
    if state.get("version") != version:
        raise CheckpointError(f"checkpoint {folder} claims version {state.get('version')!r}, weights hash to {version}")
    ckpt = Stage1Checkpoint(config, structure, texture, state=state)
    if training_state:
        ckpt.discriminator = _read_tensors(folder / "discriminator.safetensors")
        if (folder / RAW_GENERATOR).exists():
            ckpt.generator_raw = _read_tensors(folder / RAW_GENERATOR)
        ckpt.optimizers = _unflatten_optimizers(
            _read_tensors(folder / "optimizer.safetensors"), state.get("optimizers", {})
        )
    return ckpt
