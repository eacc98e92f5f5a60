"""Typed errors raised by the replay buffer."""


class ReplayError(Exception):
    """Base class: anything the buffer refuses or fails to do."""


class InvalidSampleError(ReplayError, ValueError):
    """A sample has the wrong shape, dtype or non-finite values; nothing was written."""


class UnknownStrategyError(ReplayError, ValueError):
    """A sampling strategy that does not exist."""


class EmptyBufferError(ReplayError, LookupError):
    """Sampling from a buffer (or split) that holds nothing."""


class DatabaseUnavailableError(ReplayError, ConnectionError):
    """The database cannot be reached; the message names the URL without its password."""


class BlobError(ReplayError, OSError):
    """A blob is missing, torn or cannot be written (disk full...)."""


class CapacityError(ReplayError, ValueError):
    """A capacity setting that cannot be honoured."""
