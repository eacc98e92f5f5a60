"""Durable writes: files and folders that appear whole or not at all, and survive a crash once written.

The bottom of the package graph: it imports only the standard library, so every layer (replay's blob store,
every checkpoint, the upload store) can use it.
"""

from durable.atomic import (
    TMP_PREFIX,
    atomic_folder,
    atomic_output,
    fsync_dir,
    fsync_file,
    temp_sibling,
    write_file_atomically,
    write_temp_sibling,
)
from durable.space import is_disk_full

__all__ = [
    "TMP_PREFIX",
    "atomic_folder",
    "atomic_output",
    "fsync_dir",
    "fsync_file",
    "is_disk_full",
    "temp_sibling",
    "write_file_atomically",
    "write_temp_sibling",
]
