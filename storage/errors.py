"""Typed errors of the object store: every backend raises these, never its client's own exceptions."""


class StorageError(Exception):
    """Base class: anything the object store refuses or fails to do (unreachable, denied, disk full...)."""


class InvalidKeyError(StorageError, ValueError):
    """A key that could name something outside the store (``..``, a leading ``/``, an empty segment...)."""


class StorageConfigError(StorageError, ValueError):
    """A storage URL or credentials setting that cannot be used (unknown scheme, no bucket...)."""


class ObjectNotFound(StorageError, LookupError):
    """No object under the key."""


class ObjectExists(StorageError, FileExistsError):
    """A create-only write found an object already under the key; the stored object is left as it was."""


class ObjectCorrupt(StorageError):
    """An object's bytes do not hash to the sha256 they were written (or are read) under."""
