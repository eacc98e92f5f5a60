"""Stage-1 checkpoints: safetensors weights + JSON config and state in one folder per version, written atomically.

Layout of ``<root>/<version>/``: ``config.json``, ``structure.safetensors``, ``texture.safetensors`` (the
generator), ``discriminator.safetensors``, ``optimizer.safetensors`` + ``state.json`` (steps, parent, losses,
optimizer hyper-parameters), and ``generator-raw.safetensors`` when the generator is averaged (texture.safetensors
then holds the average, which serves; the raw weights are training state).
``<root>/LATEST`` names the newest version. How folders and ``LATEST`` are written and read back (atomically,
pickle-free, damage a ``CheckpointError``) is ``worldmodel.checkpoint_folder``'s.

The version is a stable hash of the config and of the weights that decide x_star (structure and generator),
so identical weights give the identical version, and any change of them gives a new one.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from worldmodel.checkpoint_folder import (
    join_optimizer_state,
    new_checkpoint_folder,
    read_json,
    read_pointer,
    read_tensors,
    split_optimizer_state,
    write_json,
    write_pointer,
    write_tensors,
)
from worldmodel.errors import CheckpointError
from worldmodel.pseudo_gt.config import Stage1Config

VERSION_CHARS = 16
LATEST = "LATEST"
_VERSION = re.compile(f"[0-9a-f]{{{VERSION_CHARS}}}")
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


def _flatten_optimizers(optimizers: dict[str, dict[str, Any]]) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """Optimizer state dicts to ``<name>.<param>.<key>`` tensors + JSON (param groups, non-tensor values)."""
    tensors: dict[str, Tensor] = {}
    meta: dict[str, Any] = {}
    for name, sd in optimizers.items():
        named, scalars = split_optimizer_state(sd, name)
        tensors.update(named)
        meta[name] = {
            "param_groups": sd.get("param_groups", []),
            "scalars": {str(idx): values for idx, values in scalars.items()},
        }
    return tensors, meta


def _unflatten_optimizers(tensors: dict[str, Tensor], meta: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {
        name: join_optimizer_state(
            tensors,
            name,
            {int(idx): values for idx, values in info.get("scalars", {}).items()},
            info["param_groups"],
        )
        for name, info in meta.items()
    }


def write_latest(root: Path, version: str) -> None:
    """Point ``LATEST`` at ``version``."""
    write_pointer(root / LATEST, version)


def save_checkpoint(root: Path, ckpt: Stage1Checkpoint, mark_latest: bool = True) -> tuple[str, Path]:
    """Write ``ckpt`` under ``root/<version>`` atomically and return (version, folder).

    Saving weights that already exist under their version is a no-op.
    """
    version = stage1_version(ckpt.config, ckpt.structure, ckpt.texture)
    final = root / version
    if not final.exists():
        with new_checkpoint_folder(final) as tmp:
            opt_tensors, opt_meta = _flatten_optimizers(ckpt.optimizers)
            write_json(tmp / "config.json", ckpt.config.to_json())
            write_tensors(tmp / "structure.safetensors", ckpt.structure)
            write_tensors(tmp / "texture.safetensors", ckpt.texture)
            write_tensors(tmp / "discriminator.safetensors", ckpt.discriminator)
            write_tensors(tmp / "optimizer.safetensors", opt_tensors)
            if ckpt.generator_raw:
                write_tensors(tmp / RAW_GENERATOR, ckpt.generator_raw)
            write_json(tmp / "state.json", {**ckpt.state, "version": version, "optimizers": opt_meta})
    if mark_latest:
        write_latest(root, version)
    return version, final


def latest_checkpoint(root: Path) -> Path | None:
    """The folder ``LATEST`` names, or None when there is no checkpoint yet."""
    return read_pointer(root / LATEST, _VERSION)


def load_checkpoint(folder: Path, training_state: bool = False, optimizers: bool | None = None) -> Stage1Checkpoint:
    """Read a checkpoint folder; check that its weights still hash to the version it claims.

    With ``training_state`` the discriminator and optimizer states are read too (for resuming); ``optimizers``
    False leaves the optimizer state out (a fine-tune starts fresh optimisers, and the shipped base model has none).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise CheckpointError(f"no stage-1 checkpoint at {folder}")
    config = Stage1Config.from_json(read_json(folder / "config.json"))
    state = read_json(folder / "state.json")
    structure = read_tensors(folder / "structure.safetensors")
    texture = read_tensors(folder / "texture.safetensors")
    version = stage1_version(config, structure, texture)
    if state.get("version") != version:
        raise CheckpointError(f"checkpoint {folder} claims version {state.get('version')!r}, weights hash to {version}")
    ckpt = Stage1Checkpoint(config, structure, texture, state=state)
    if training_state:
        ckpt.discriminator = read_tensors(folder / "discriminator.safetensors")
        if (folder / RAW_GENERATOR).exists():
            ckpt.generator_raw = read_tensors(folder / RAW_GENERATOR)
        if optimizers is None or optimizers:
            ckpt.optimizers = _unflatten_optimizers(
                read_tensors(folder / "optimizer.safetensors"), state.get("optimizers", {})
            )
    return ckpt
