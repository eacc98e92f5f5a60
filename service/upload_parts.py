"""Stale ``.part`` files of uploads: what a killed upload leaves under ``<upload_dir>/.incoming``.

``service.uploads.UploadStore.receive`` streams every upload into ``.incoming/<uuid>.part`` and removes it on any
error it sees, but a SIGKILL or power loss sees none. These are found and removed here, by age only: a ``.part``
still being written by a concurrent upload (another API process, or this one) is younger than the grace period
and is never touched, both at start-up and by ``pwm replay vacuum``.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from pydantic import BaseModel

log = logging.getLogger(__name__)

INCOMING = ".incoming"  # the folder under the upload dir where uploads stream (service.uploads)
PART_SUFFIX = ".part"


class StalePart(BaseModel):
    """One abandoned upload file."""

    name: str
    size_bytes: int
    age_s: float


class PartSweep(BaseModel):
    """Stale ``.part`` files found (``check``) or removed (``sweep``) under the upload dir's incoming folder."""

    grace_s: float
    parts: list[StalePart]
    removed: int = 0
    removed_bytes: int = 0

    @property
    def stale_bytes(self) -> int:
        return sum(p.size_bytes for p in self.parts)


def incoming_dir(upload_dir: Path) -> Path:
    return Path(upload_dir) / INCOMING


def stale_parts(upload_dir: Path, grace_s: float, now: float | None = None) -> PartSweep:
    """The ``.part`` files not modified for more than ``grace_s`` seconds (none when the folder is missing)."""
    now = time.time() if now is None else now
    found: list[StalePart] = []
    folder = incoming_dir(upload_dir)
    if folder.is_dir():
        for path in sorted(folder.iterdir()):
            if path.suffix != PART_SUFFIX or not path.is_file() or path.is_symlink():
                continue
            try:
                info = path.stat()
            except FileNotFoundError:  # its upload finished or failed meanwhile
                continue
            age = now - info.st_mtime
            if age > grace_s:
                found.append(StalePart(name=path.name, size_bytes=info.st_size, age_s=round(age, 1)))
    return PartSweep(grace_s=grace_s, parts=found)


def sweep_stale_parts(upload_dir: Path, grace_s: float, now: float | None = None) -> PartSweep:
    """Remove the stale ``.part`` files; a file that vanished meanwhile is not counted."""
    sweep = stale_parts(upload_dir, grace_s, now)
    folder = incoming_dir(upload_dir)
    for part in sweep.parts:
        try:
            (folder / part.name).unlink()
        except FileNotFoundError:
            continue
        sweep.removed += 1
        sweep.removed_bytes += part.size_bytes
    if sweep.removed:
        log.info("removed %d stale upload files (%d bytes) from %s", sweep.removed, sweep.removed_bytes, folder)
    return sweep
