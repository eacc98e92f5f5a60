"""Registered model folders through the bucket: published before the row, fetched whole and checked by a registry on
another host (its own checkpoint folder), never half-visible; without a bucket the registry is as it was."""

from __future__ import annotations

from pathlib import Path

import pytest

from replay.db import make_engine, session_factory
from replay.migrate import upgrade
from service.model_folders import ModelFolders
from service.registry import ModelRegistry
from storage import ObjectStore
from worldmodel.checkpoint_folder import FOLDER_MANIFEST, download_folder, upload_folder
from worldmodel.errors import CheckpointError


def _registry(url: str, folders: ModelFolders | None) -> ModelRegistry:
    engine = make_engine(url)
    upgrade(engine)
    return ModelRegistry(session_factory(engine), folders)


def _folder(path: Path, seed: int) -> Path:
    path.mkdir(parents=True)
    (path / "config.json").write_text(f'{{"seed": {seed}}}')
    (path / "model.safetensors").write_bytes(bytes(range(256)) * (40 + seed))
    (path / "onnx").mkdir()  # a host's exported graphs: not published
    (path / "onnx" / "decoder.onnx").write_bytes(b"graph")
    return path


def test_a_version_published_by_one_host_is_fetched_whole_by_another(
    s3_store: ObjectStore, tmp_path: Path, sqlite_url: str
) -> None:
    models = s3_store.child("models")
    host_a, host_b = tmp_path / "a" / "checkpoints", tmp_path / "b" / "checkpoints"
    trainer = _registry(sqlite_url, ModelFolders(s3_store, host_a))
    replica = _registry(sqlite_url, ModelFolders(s3_store, host_b))
    published = _folder(host_a / "world-model" / "wm-1", seed=1)
    trainer.register("world-model", "wm-1", published, "tiny")

    stored = {info.key for info in models.list("world-model/wm-1")}
    assert stored == {f"world-model/wm-1/{n}" for n in ("config.json", "model.safetensors", FOLDER_MANIFEST)}
    assert replica.current("world-model", local=False).path == str(published)  # type: ignore[union-attr]
    here = replica.current("world-model")
    assert here is not None and Path(here.path) == host_b / "world-model" / "wm-1"
    for name in ("config.json", "model.safetensors"):
        assert (Path(here.path) / name).read_bytes() == (published / name).read_bytes()
    assert not (Path(here.path) / "onnx").exists()
    assert Path(trainer.get("wm-1").path) == published  # the publishing host uses its own copy


def test_a_corrupt_object_never_becomes_a_local_folder(s3_store: ObjectStore, tmp_path: Path) -> None:
    stored = s3_store.child("models/world-model/wm-2")
    upload_folder(_folder(tmp_path / "src", seed=2), stored)
    stored.put("model.safetensors", b"bit rot")
    dest = tmp_path / "cache" / "wm-2"
    with pytest.raises(CheckpointError, match="sha256"):
        download_folder(stored, dest)
    assert not dest.exists() and not any((tmp_path / "cache").iterdir())


def test_files_without_their_manifest_are_no_version(s3_store: ObjectStore, tmp_path: Path, sqlite_url: str) -> None:
    # A publisher that died before its manifest: the files are there, the version is not (nor is its row).
    stored = s3_store.child("models/world-model/wm-3")
    stored.put("config.json", b"{}")
    assert download_folder(stored, tmp_path / "wm-3") is None
    # A version registered before the bucket was configured keeps the path it was registered with.
    old = _registry(sqlite_url, None).register("world-model", "wm-0", tmp_path / "old", "tiny")
    replica = _registry(sqlite_url, ModelFolders(s3_store, tmp_path / "b"))
    assert replica.get("wm-0").path == old.path


def test_without_a_bucket_paths_are_as_registered(tmp_path: Path, sqlite_url: str) -> None:
    registry = _registry(sqlite_url, None)
    folder = _folder(tmp_path / "wm-4", seed=4)
    registry.register("world-model", "wm-4", folder, "tiny")
    assert registry.current() == registry.current(local=False)
    assert registry.get("wm-4").path == str(folder)
