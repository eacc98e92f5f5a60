"""The base models pwm ships: registered on an empty registry, so an installation answers from its first minute.

The package folder ``worldmodel/base/`` holds ``manifest.json`` (every file's sha256, how the models were trained,
their held-out scores), ``MODEL_CARD.md`` and one folder per kind: the world model's EMA weights in fp16 with its
``config.json`` and ``state.json``, the road labeller's and stage 1's checkpoint folders as training wrote them.
``pretrain export`` (:func:`export_base_models`) writes it from a pretraining run.

On start (``pwm run``, ``pwm worker``), :func:`register_base_models` gives every kind that has no version yet its
base version: the files are checked against the manifest, materialised as an ordinary checkpoint under the data
folder (the world model's fp16 weights widened to fp32, with a fresh optimizer state, so fine-tuning treats it
as any parent), registered with ``metrics["base"]`` and promoted. A missing or corrupt file is one log line and
that kind trains from scratch as before. A kind that has any version is never given the base again.
"""

from __future__ import annotations

import datetime as dt
import logging
import shutil
from pathlib import Path
from typing import Any

from pydantic import BaseModel, Field

from service.errors import ConflictError
from service.ingestion import file_sha256
from service.registry import ModelRegistry
from service.registry import is_base as is_base  # where api.routes.models finds it
from service.settings import Settings

log = logging.getLogger(__name__)

FORMAT = "pwm-base/1"
MANIFEST = "manifest.json"
MODEL_CARD = "MODEL_CARD.md"
WORLD_MODEL, ROAD_LABELLER, PSEUDO_GT = "world-model", "road-labeller", "pseudo-gt"
# What each kind ships, relative to its folder. Stage 1's optimizer state is left out: a fine-tune from the base
# starts fresh optimisers, as every fine-tune does; its discriminator ships, as the texture GAN's fine-tune goes on
# from it.
SHIPPED_FILES = {
    WORLD_MODEL: ("config.json", "state.json", "ema.safetensors"),
    ROAD_LABELLER: ("config.json", "state.json", "weights.safetensors"),
    PSEUDO_GT: (
        "config.json",
        "state.json",
        "structure.safetensors",
        "texture.safetensors",
        "discriminator.safetensors",
    ),
}
# Registration order: the labeller and stage 1 before the world model, so a round never sees the world model
# without the models that made its training data.
KIND_ORDER = (ROAD_LABELLER, PSEUDO_GT, WORLD_MODEL)


def default_base_dir() -> Path:
    import worldmodel

    return Path(worldmodel.__file__).parent / "base"


class ShippedFile(BaseModel):
    path: str = Field(description="relative to the base folder")
    sha256: str
    bytes: int = Field(ge=0)


class BaseModelEntry(BaseModel):
    kind: str
    version: str = Field(description="the registered version; for the world model, that of the fp32 checkpoint")
    preset: str
    files: list[ShippedFile]
    metrics: dict[str, Any] = Field(default_factory=dict, description="held-out scores and training figures")


class BaseManifest(BaseModel):
    format: str = FORMAT
    created_at: str
    command: str
    git_commit: str | None
    torch_version: str
    plan: dict[str, Any]
    wall_s: dict[str, float]
    models: list[BaseModelEntry]

    def entry(self, kind: str) -> BaseModelEntry | None:
        return next((m for m in self.models if m.kind == kind), None)


class BaseModelError(Exception):
    """A shipped base model that cannot be used (missing, corrupt, or of another format)."""


def read_manifest(base_dir: Path) -> BaseManifest:
    path = base_dir / MANIFEST
    if not path.is_file():
        raise BaseModelError(f"no {MANIFEST} in {base_dir}")
    try:
        manifest = BaseManifest.model_validate_json(path.read_bytes())
    except ValueError as exc:
        raise BaseModelError(f"{path} is not a base-model manifest: {str(exc).splitlines()[0]}") from None
    if manifest.format != FORMAT:
        raise BaseModelError(f"{path} is format {manifest.format!r}, this pwm reads {FORMAT!r}")
    return manifest


def verify_files(base_dir: Path, entry: BaseModelEntry) -> None:
    """Every file of ``entry`` is present with the manifest's sha256."""
    for shipped in entry.files:
        path = base_dir / shipped.path
        if not path.is_file():
            raise BaseModelError(f"base {entry.kind} file {shipped.path} is missing")
        if file_sha256(path) != shipped.sha256:
            raise BaseModelError(f"base {entry.kind} file {shipped.path} does not match its sha256 in {MANIFEST}")


def _materialise_world_model(src: Path, dest_root: Path) -> Path:
    """An ordinary fp32 checkpoint folder (``dest_root/step-…``) from the shipped fp16 EMA weights."""
    import torch

    from worldmodel.checkpoint import write_checkpoint
    from worldmodel.checkpoint_folder import read_json, read_tensors
    from worldmodel.hvae import HierarchicalVAE
    from worldmodel.presets import ModelConfig

    config = read_json(src / "config.json")
    state = read_json(src / "state.json")
    model_config = ModelConfig.model_validate(config["model"])
    weights = {k: v.float() for k, v in read_tensors(src / "ema.safetensors").items()}
    network = HierarchicalVAE(model_config)
    network.load_state_dict(weights, strict=True)  # the weights fit the architecture, or this raises
    optimizer = torch.optim.AdamW(network.parameters())
    info = write_checkpoint(
        dest_root,
        step=int(state["step"]),
        model_config=model_config,
        train_config=dict(config.get("train") or {}),
        model_state=weights,
        ema_state=weights,
        optimizer=optimizer,
        state={"base": True, "losses": list(state.get("losses", [])), "parent": None, **_calibration(state)},
    )
    return info.path


def _calibration(state: dict[str, Any]) -> dict[str, Any]:
    """The shipped state's fitted road temperature, carried into the materialised checkpoint (none: nothing)."""
    from worldmodel.calibration import CALIBRATION_KEY

    calibration = state.get(CALIBRATION_KEY)
    return {CALIBRATION_KEY: calibration} if isinstance(calibration, dict) else {}


def store_base_calibration(base_dir: Path, calibration: dict[str, Any]) -> None:
    """Write ``calibration`` (the fitted road temperature and how it was fitted) into the shipped world model's
    ``state.json`` and that file's sha256 and size into the manifest. The weights are not touched, so the version
    stays; installations that materialised the base before keep their folder (temperature 1.0)."""
    import json

    from worldmodel.calibration import CALIBRATION_KEY

    manifest = read_manifest(base_dir)
    entry = manifest.entry(WORLD_MODEL)
    if entry is None:
        raise BaseModelError(f"no base {WORLD_MODEL} in {base_dir / MANIFEST}")
    path = base_dir / WORLD_MODEL / "state.json"
    state = json.loads(path.read_text())
    state[CALIBRATION_KEY] = calibration
    path.write_text(json.dumps(state, indent=2))  # as pretraining exported it, so the diff is the new key
    relative = f"{WORLD_MODEL}/state.json"
    entry.files = [
        ShippedFile(path=relative, sha256=file_sha256(path), bytes=path.stat().st_size) if f.path == relative else f
        for f in entry.files
    ]
    (base_dir / MANIFEST).write_text(manifest.model_dump_json(indent=1) + "\n")


def _materialise_copy(src: Path, dest: Path, files: tuple[str, ...]) -> Path:
    from durable.atomic import atomic_folder

    if dest.exists():
        return dest
    with atomic_folder(dest) as tmp:
        for name in files:
            shutil.copyfile(src / name, tmp / name)
    return dest


def materialise(base_dir: Path, entry: BaseModelEntry, settings: Settings) -> Path:
    """The checkpoint folder a base entry is registered with, under the data folder's checkpoints."""
    src = base_dir / entry.kind
    root = settings.checkpoint_dir / entry.kind
    if entry.kind == WORLD_MODEL:
        return _materialise_world_model(src, root / "base" / entry.version)
    return _materialise_copy(src, root / entry.version, SHIPPED_FILES[entry.kind])


def materialise_shipped(settings: Settings, kind: str, version: str) -> Path | None:
    """A shipped base version's folder made on this host from the package (a host without a shared disk that did
    not register the base itself); None when the package ships another version of ``kind`` or none."""
    base_dir = settings.base_models.path or default_base_dir()
    try:
        entry = read_manifest(base_dir).entry(kind)
        if entry is None or entry.version != version:
            return None
        verify_files(base_dir, entry)
    except BaseModelError as exc:
        log.error("base %s %s cannot be materialised here: %s", kind, version, exc)
        return None
    return materialise(base_dir, entry, settings)


def _check_version(entry: BaseModelEntry, folder: Path) -> None:
    """The materialised checkpoint is the version the manifest names (loading it re-checks its weights)."""
    if entry.kind == WORLD_MODEL:
        from worldmodel.checkpoint import read_checkpoint, verify_version

        loaded = read_checkpoint(folder)
        verify_version(loaded)
        got = loaded.version
    elif entry.kind == ROAD_LABELLER:
        from worldmodel.road_labeller.checkpoint import load_labeller_checkpoint

        got = str(load_labeller_checkpoint(folder).state["version"])
    else:
        from worldmodel.pseudo_gt.checkpoint import load_checkpoint

        got = str(load_checkpoint(folder).state["version"])
    if got != entry.version:
        raise BaseModelError(f"base {entry.kind} materialised as {got}, the manifest names {entry.version}")


def register_base_models(
    settings: Settings, registry: ModelRegistry, base_dir: Path | None = None
) -> dict[str, str | None]:
    """Give every kind without any registered version its shipped base version (promoted).

    Returns ``{kind: version registered, or None}``. Never raises for a bad base: that kind is logged once and
    left to train from scratch.
    """
    registered: dict[str, str | None] = dict.fromkeys(KIND_ORDER)
    if not settings.base_models.enabled:
        return registered
    base_dir = base_dir or settings.base_models.path or default_base_dir()
    try:
        manifest = read_manifest(base_dir)
    except BaseModelError as exc:
        log.warning("no base models (%s): models train from scratch", exc)
        return registered
    for kind in KIND_ORDER:
        entry = manifest.entry(kind)
        if entry is None or registry.list(kind):
            continue
        try:
            verify_files(base_dir, entry)
            folder = materialise(base_dir, entry, settings)
            _check_version(entry, folder)
        except Exception as exc:  # any damage to a shipped file: fall back to training, never fail the start
            log.error("base %s not used: %s; it trains from scratch", kind, exc)
            continue
        metrics = {"base": {"shipped": True, **entry.metrics}}
        try:
            registry.register(kind, entry.version, folder, entry.preset, metrics=metrics, auto_promote=False)
            registry.promote(entry.version, kind)
        except ConflictError:  # another process of this installation registered it first
            continue
        registered[kind] = entry.version
        log.info("registered the shipped base %s %s (promoted)", kind, entry.version)
    return registered


def now_iso() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
