"""Registered model folders through the object store, for hosts that share no disk.

With a bucket configured (``storage.url``), every version the registry records is published there under
``models/<kind>/<version>/`` (``worldmodel.checkpoint_folder.upload_folder``: the files, then the manifest) before
its row is inserted, so a row never names a version whose bytes are not whole in the bucket. A host that reads a
version it does not have (a replica that sees a new promotion, a worker fine-tuning another worker's model)
downloads it into its own ``<checkpoint_dir>/<kind>/<version>``: the same place a training host publishes it, so a
folder present there is the version (written whole by a rename, on either path) and nothing is fetched twice.

Shipped base versions are not published: every host has the package, and materialises them from there. Without a
bucket there is nothing to do and the registry's paths are used as they are, as before.

A host that holds its own copy (the one that trained the version) never downloads it, so its copy says nothing about
the stored one every other host reads: ``problem`` checks the stored copy itself, every file against the manifest's
sha256, before the registry promotes a version (``service.registry``).

``delete`` removes a stored version (the retention policy's pruning): its manifest first, so no host starts a
download of a folder that is half gone, then its files.
"""

from __future__ import annotations

import logging
import re
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from storage import ObjectCorrupt, ObjectNotFound, ObjectStore
from worldmodel.checkpoint_folder import FOLDER_MANIFEST, download_folder, stored_files, upload_folder
from worldmodel.errors import CheckpointError

log = logging.getLogger(__name__)

MODELS = "models"  # the prefix of published model folders in the store
_VERSION = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")

# Makes a shipped base version's folder from the package on this host: (kind, version) -> folder, or None.
ShippedMaterialiser = Callable[[str, str], Path | None]


@dataclass(frozen=True)
class ModelFolders:
    """Model folders in ``store`` (below its ``models/``) and their local copies under ``root`` (the checkpoint
    dir); ``shipped`` makes a base version's folder from the package."""

    store: ObjectStore
    root: Path
    shipped: ShippedMaterialiser | None = None

    def _stored(self, kind: str, version: str) -> ObjectStore:
        if not _VERSION.fullmatch(version):
            raise ValueError(f"model version {version!r} cannot name a stored folder")
        return self.store.child(f"{MODELS}/{kind}/{version}")

    def publish(self, kind: str, version: str, folder: Path) -> None:
        """Put ``folder`` in the store as ``kind``'s ``version`` (nothing when it is there already)."""
        if upload_folder(Path(folder), self._stored(kind, version)):
            log.info("published %s %s to %s", kind, version, self.store.url)

    def local(self, kind: str, version: str, registered_path: str, *, shipped: bool = False) -> Path:
        """A folder on this host holding ``version``: its local copy, downloaded from the store when missing. A
        version the store does not hold (registered before the bucket was configured) keeps its registered path;
        a shipped base version is materialised from the package when its registered folder is not on this host."""
        registered = Path(registered_path)
        if shipped:
            if not registered.is_dir() and self.shipped is not None:
                return self.shipped(kind, version) or registered
            return registered
        cache = self.root / kind / version
        if cache.is_dir():
            return cache
        fetched = download_folder(self._stored(kind, version), cache)
        if fetched is None:
            return registered
        log.info("downloaded %s %s from %s", kind, version, self.store.url)
        return fetched

    def delete(self, kind: str, version: str) -> int:
        """Remove ``version``'s stored copy: the manifest first (a host that reads the store from then on sees no
        version, never part of one), then every object below its prefix. The number of objects removed."""
        stored = self._stored(kind, version)
        had_manifest = stored.exists(FOLDER_MANIFEST)
        stored.delete(FOLDER_MANIFEST)
        keys = [info.key for info in stored.list()]
        stored.delete_many(keys)
        if had_manifest or keys:
            log.info("deleted %s %s from %s (%d objects)", kind, version, self.store.url, len(keys) + had_manifest)
        return len(keys) + int(had_manifest)

    def problem(self, kind: str, version: str) -> str | None:
        """Why the stored copy of ``version`` is unusable (a file missing, one that does not hash to the manifest's
        sha256, an unreadable manifest), or None when every file verifies or the store holds no copy (a version
        registered before the bucket was configured). Reads the store, never a local copy; the files stream
        through a temporary folder, so a large checkpoint is never held whole. An unreachable store is a
        ``StorageError``: it says nothing about the bytes."""
        stored = self._stored(kind, version)
        try:
            files = stored_files(stored)
        except CheckpointError as exc:
            return str(exc)
        if files is None:
            return None
        with tempfile.TemporaryDirectory(prefix="pwm-verify-") as tmp:
            for entry in files:
                name = str(entry["name"])
                try:
                    stored.download(name, Path(tmp) / name, sha256=str(entry.get("sha256")))
                except ObjectNotFound:
                    return f"{name} of the stored copy in {stored.url} is missing"
                except ObjectCorrupt:
                    return f"{name} of the stored copy in {stored.url} does not match its sha256 in the manifest"
                (Path(tmp) / name).unlink(missing_ok=True)
        return None
