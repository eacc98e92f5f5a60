"""What every checkpoint folder shares, whichever model it holds.

A checkpoint is one folder of JSON parts and safetensors weights (never pickles), assembled under a temporary
name and renamed into place (``durable.atomic_folder``), so a reader or a crash sees the whole folder or none.
A pointer file in the parent folder names the newest one and is replaced atomically too. Every read turns a
missing, torn or foreign file into ``CheckpointError``, never into wrong weights.

A published folder can also travel through an object store (``upload_folder`` / ``download_folder``): its files
first, then a manifest naming each with its size and sha256, so a reader that finds the manifest finds every file,
and every file it downloads is checked against it before the local copy appears (whole, by the same rename).

The model-specific modules keep only what is theirs: which files a folder holds, how its version is derived
from the weights, and what a loaded config must satisfy (``worldmodel.checkpoint`` for world models,
``worldmodel.pseudo_gt.checkpoint`` for stage 1, ``worldmodel.road_labeller.checkpoint`` for the labeller).
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Mapping
from contextlib import AbstractContextManager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from safetensors import SafetensorError, safe_open

from durable import atomic_folder, write_file_atomically
from storage import ObjectExists, ObjectNotFound, ObjectStore, StorageError
from worldmodel.errors import CheckpointError

if TYPE_CHECKING:
    # torch loads in the functions that move tensors: the model registry (service.model_folders) and every pwm
    # command that only reads the database use this module's folder functions, which need no torch.
    import torch

FOLDER_MANIFEST = "MANIFEST.json"  # written last: its presence in a store means the whole folder is there
FOLDER_FORMAT = "pwm-folder/1"
_SMALL_FILE = 8 * 1024 * 1024  # files up to this size are put whole; larger ones stream in multipart parts
_PART_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")


def new_checkpoint_folder(final: Path, *, replace: bool = False) -> AbstractContextManager[Path]:
    """A temporary folder to write the parts into; it becomes ``final`` whole on a clean exit.

    ``replace`` overwrites an existing ``final`` (the same step written again); without it an existing folder
    wins (its name is a content hash, so it holds the same weights)."""
    return atomic_folder(final, replace=replace)


def cpu_tensors(tensors: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Detached, contiguous CPU copies: what safetensors can write, unaffected by later training steps."""
    return {k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()}


def write_json(path: Path, data: Mapping[str, Any], *, compact: bool = False) -> None:
    """A JSON part, keys sorted so the same content gives the same bytes."""
    path.write_text(json.dumps(data, sort_keys=True, indent=None if compact else 2, default=str))


def read_json(path: Path) -> dict[str, Any]:
    """A JSON part that must hold an object."""
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise CheckpointError(f"checkpoint file missing: {path}") from exc
    except (OSError, ValueError, UnicodeDecodeError) as exc:  # json.JSONDecodeError is a ValueError
        raise CheckpointError(f"checkpoint file {path} has unreadable JSON: {exc}") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"checkpoint file {path} must hold a JSON object")
    return data


def write_tensors(path: Path, tensors: Mapping[str, torch.Tensor], metadata: dict[str, str] | None = None) -> None:
    """A weights part (safetensors; ``metadata`` goes into its header as strings)."""
    from safetensors.torch import save_file

    save_file({k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}, path, metadata=metadata)


def read_tensors(path: Path, device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    """A weights part, every failure (missing, torn, not safetensors) a ``CheckpointError``."""
    from safetensors.torch import load_file

    try:
        return load_file(path, device=str(device))
    except FileNotFoundError as exc:
        raise CheckpointError(f"checkpoint file missing: {path}") from exc
    except (SafetensorError, OSError, RuntimeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint file {path} is corrupt: {exc}") from None


def read_tensor_metadata(path: Path) -> dict[str, str]:
    """The string metadata in a weights part's header."""
    try:
        with safe_open(str(path), "pt") as fh:
            return dict(fh.metadata() or {})
    except FileNotFoundError as exc:
        raise CheckpointError(f"checkpoint file missing: {path}") from exc
    except (SafetensorError, OSError) as exc:
        raise CheckpointError(f"checkpoint file {path} is corrupt: {exc}") from None


def split_optimizer_state(
    state_dict: Mapping[str, Any], prefix: str
) -> tuple[dict[str, torch.Tensor], dict[int, dict[str, Any]]]:
    """An optimizer state dict's per-parameter state as ``<prefix>.<param>.<key>`` tensors plus the non-tensor
    values per parameter (JSON); its ``param_groups`` are plain JSON already."""
    import torch

    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[int, dict[str, Any]] = {}
    for pid, entry in state_dict.get("state", {}).items():
        for key, value in entry.items():
            if torch.is_tensor(value):
                tensors[f"{prefix}.{pid}.{key}"] = value
            else:
                scalars.setdefault(int(pid), {})[key] = value
    return cpu_tensors(tensors), scalars


def join_optimizer_state(
    tensors: Mapping[str, torch.Tensor],
    prefix: str,
    scalars: Mapping[int, Mapping[str, Any]],
    param_groups: list[Any],
) -> dict[str, Any]:
    """Inverse of :func:`split_optimizer_state`: a state dict for ``optimizer.load_state_dict``."""
    state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        owner, pid, key = name.split(".", 2)
        if owner == prefix:
            state.setdefault(int(pid), {})[key] = value
    for index, values in scalars.items():
        state.setdefault(int(index), {}).update(values)
    return {"state": state, "param_groups": param_groups}


def write_pointer(pointer: Path, name: str) -> None:
    """Point ``pointer`` (a file beside the checkpoint folders) at folder ``name``, atomically."""
    write_file_atomically(pointer, name + "\n")


def read_pointer(pointer: Path, names: re.Pattern[str]) -> Path | None:
    """The checkpoint folder ``pointer`` names, or None when there is no pointer yet.

    The name must match ``names`` (so a pointer never leads out of its folder) and the folder must exist."""
    if not pointer.is_file():
        return None
    name = pointer.read_text().strip()
    folder = pointer.parent / name
    if not names.fullmatch(name) or not folder.is_dir():
        raise CheckpointError(f"{pointer} names {name!r}, which is not a checkpoint folder")
    return folder


def require_files(folder: Path, names: tuple[str, ...]) -> None:
    """Every part ``names`` lists is present in ``folder``."""
    for name in names:
        if not (folder / name).is_file():
            raise CheckpointError(f"checkpoint {folder} lacks {name}")


def upload_folder(folder: Path, store: ObjectStore) -> bool:
    """Copy the files of ``folder`` to ``store`` (streamed), then the manifest naming them; False when the manifest
    was already there (a version names its weights, so the stored copy holds the same files).

    Only the folder's own files travel: subfolders (the ONNX graphs a host exports into ``onnx/``, keyed by its
    torch and runtime versions) are per host and rebuilt where they are needed."""
    if store.exists(FOLDER_MANIFEST):
        return False
    files = []
    for path in sorted(p for p in folder.iterdir() if p.is_file() and _PART_NAME.fullmatch(p.name)):
        if path.stat().st_size <= _SMALL_FILE:  # one request, where a multipart upload would take three
            data = path.read_bytes()
            store.put(path.name, data)
            files.append({"name": path.name, "size": len(data), "sha256": hashlib.sha256(data).hexdigest()})
            continue
        with path.open("rb") as stream:
            put = store.put_stream(path.name, stream)
        files.append({"name": path.name, "size": put.size, "sha256": put.sha256})
    if not files:
        raise CheckpointError(f"checkpoint folder {folder} holds no files to publish")
    manifest = {"format": FOLDER_FORMAT, "files": files}
    try:
        store.put(FOLDER_MANIFEST, json.dumps(manifest, sort_keys=True).encode(), create_only=True)
    except ObjectExists:  # a concurrent publisher of the same version finished first
        return False
    return True


def stored_files(store: ObjectStore) -> list[dict[str, Any]] | None:
    """The files the manifest in ``store`` names (name, size, sha256), or None when there is no manifest."""
    try:
        data = json.loads(store.get(FOLDER_MANIFEST))
    except ObjectNotFound:
        return None
    except ValueError as exc:
        raise CheckpointError(f"the folder manifest in {store.url} is unreadable: {exc}") from None
    files = data.get("files") if isinstance(data, dict) and data.get("format") == FOLDER_FORMAT else None
    if not isinstance(files, list) or not all(
        isinstance(f, dict) and isinstance(f.get("name"), str) and _PART_NAME.fullmatch(f["name"]) for f in files
    ):
        raise CheckpointError(f"the folder manifest in {store.url} is not a {FOLDER_FORMAT} manifest")
    return files


def download_folder(store: ObjectStore, final: Path) -> Path | None:
    """The folder ``store`` holds, copied to ``final`` whole or not at all, each file checked against the sha256 the
    manifest gives (``CheckpointError`` when one does not match or cannot be read); ``final`` as it is when it
    exists already, None when the store holds no manifest."""
    if final.is_dir():
        return final
    files = stored_files(store)
    if files is None:
        return None
    try:
        with new_checkpoint_folder(final) as tmp:
            for entry in files:
                store.download(entry["name"], tmp / entry["name"], sha256=str(entry["sha256"]))
    except StorageError as exc:
        raise CheckpointError(f"cannot download the checkpoint in {store.url}: {exc}") from exc
    return final
