"""Object storage: one small interface (``ObjectStore``) over a local folder (``LocalStore``, the embedded default)
and an S3-compatible bucket (``S3Store``), chosen by a URL (``open_store``).

The layer below replay, worldmodel and service and above ``durable``: it imports only ``durable`` and third-party
packages. Every backend raises the errors of ``storage.errors``, never its client's own.
"""

from storage.base import ObjectInfo, ObjectStore, PutResult, Source
from storage.errors import (
    InvalidKeyError,
    ObjectCorrupt,
    ObjectExists,
    ObjectNotFound,
    StorageConfigError,
    StorageError,
)
from storage.factory import DEFAULT_PART_SIZE, open_store
from storage.keys import check_key, sha256_hex
from storage.local import LocalStore

__all__ = [
    "DEFAULT_PART_SIZE",
    "InvalidKeyError",
    "LocalStore",
    "ObjectCorrupt",
    "ObjectExists",
    "ObjectInfo",
    "ObjectNotFound",
    "ObjectStore",
    "PutResult",
    "Source",
    "StorageConfigError",
    "StorageError",
    "check_key",
    "open_store",
    "sha256_hex",
]
