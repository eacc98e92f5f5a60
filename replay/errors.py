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


class UnknownLogError(ReplayError, LookupError):
    """A log id that the buffer does not know."""


class UnknownSampleError(ReplayError, LookupError):
    """A sample id that is not (or no longer) in the buffer."""


class QuarantinedSampleError(UnknownSampleError):
    """A sample whose blob failed its sha256: kept in the buffer for inspection, never read for training."""


class InvalidFieldError(ReplayError, ValueError):
    """An update naming a field that cannot be set, or a value it cannot take."""


class MigrationError(ReplayError, RuntimeError):
    """The database schema could not be brought to the current revision."""
