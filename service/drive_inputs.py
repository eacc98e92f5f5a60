"""The MCAP drive log a command reads for what the user named: an MCAP file as it is, a ROS bag converted once.

A ROS 1 ``.bag`` file or a ROS 2 bag folder is converted with ``perception.bags.convert_bag`` into
``<data_dir>/converted/<content key>/<bag stem>.mcap`` and the file is kept: the replay buffer records each log's
path, and the road labeller's training and re-labelling read the logs again from there. The key is the sha256 of
the bag's bytes (for a folder, of its files' names and sha256s in sorted order), so the same bag is converted
once, and a bag changed in place, even under the same name, is converted again. ``convert_bag`` writes through a
temporary sibling renamed into place at the end, so the cached name only ever holds a whole conversion; a bag that
cannot be read raises its ``InvalidBagError`` and leaves no key folder behind.

Example::

    log = drive_log(Path("drive.bag"), settings)   # var/converted/<sha256>/drive.mcap
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Callable
from pathlib import Path

from perception.bags import convert_bag, is_bag
from perception.frames import parse_extrinsics
from service.ingestion import file_sha256
from service.settings import Settings

log = logging.getLogger(__name__)

CONVERTED = "converted"


def bag_sha256(path: Path) -> str:
    """The content key of a bag: its file's sha256, or for a folder the sha256 of each file's relative name and
    sha256, in name order (names count: a ROS 2 bag's metadata.yaml refers to its storage files by name)."""
    if not path.is_dir():
        return file_sha256(path)
    digest = hashlib.sha256()
    for file in sorted(p for p in path.rglob("*") if p.is_file()):
        digest.update(f"{file.relative_to(path).as_posix()}\0{file_sha256(file)}\n".encode())
    return digest.hexdigest()


def converted_path(path: Path, settings: Settings) -> Path:
    """Where the conversion of the bag ``path`` is cached (whether it exists yet or not)."""
    stem = path.name if path.is_dir() else path.stem  # a folder's name may hold dots that are no suffix
    return settings.data_dir / CONVERTED / bag_sha256(path) / f"{stem}.mcap"


def with_topics(
    settings: Settings, *, topic: str | None = None, pose_topic: str | None = None, extrinsics: str | None = None
) -> Settings:
    """``settings`` with the cloud topic, pose topic and extrinsics a command was given (None: the settings'
    own). Raises ``InvalidExtrinsicsError`` for an extrinsics string that is not six numbers."""
    if extrinsics:
        parse_extrinsics(extrinsics)  # its own message, before the settings wrap it in a validation error
    given = {k: v for k, v in {"topic": topic, "pose_topic": pose_topic, "extrinsics": extrinsics}.items() if v}
    if not given:
        return settings
    perception = type(settings.perception).model_validate({**settings.perception.model_dump(), **given})
    return settings.model_copy(update={"perception": perception})


def drive_log(path: Path, settings: Settings, on_progress: Callable[[int, int], None] | None = None) -> Path:
    """``path`` itself for anything but a ROS bag; for a bag, its MCAP conversion, made on first use and reused
    after. ``on_progress(messages written, total)`` follows a conversion. Raises ``FileNotFoundError`` for a
    missing bag and ``InvalidBagError`` / ``ConversionError`` (``perception.bags``) for one that cannot be
    converted."""
    path = Path(path)
    if not is_bag(path):
        return path
    if not path.exists():
        raise FileNotFoundError(f"no such bag: {path}")
    out = converted_path(path, settings)
    if out.is_file():
        log.info("%s: using its conversion %s", path, out)
        return out
    try:
        # overwrite: another process converting the same bag at the same time renames the same bytes into place.
        convert_bag(path, out, overwrite=True, on_progress=on_progress)
    except BaseException:
        _remove_if_empty(out.parent)  # convert_bag made the key folder; an empty one would look like a cache entry
        raise
    return out


def _remove_if_empty(folder: Path) -> None:
    try:
        folder.rmdir()
    except OSError:  # not empty: another process converting the same bag has its temporary file there
        pass
