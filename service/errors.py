"""Typed errors raised by the service layer (jobs, registry, uploads)."""


def first_line(exc: BaseException) -> str:
    """The first line of ``exc``'s message, or its type's name when it has none: a log line or a problem detail
    that stays one line (a driver's error can run to a page of context)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


class ServiceError(Exception):
    """Base class for service-level failures."""


class JobInterruptedError(Exception):
    """A job stopped before its end on purpose (its worker is stopping, or it gave way to an upload) and goes back to
    the queue: what it was doing is not a failure, and it resumes from what it committed. Not a ServiceError, which
    the worker treats as bad input."""


class NotFoundError(ServiceError, LookupError):
    """A log, job or model version that does not exist."""


class UploadError(ServiceError, ValueError):
    """An upload that is refused (not MCAP, truncated...)."""


class UploadTooLargeError(UploadError):
    """An upload above the configured size cap."""


class UploadStorageError(ServiceError, RuntimeError):
    """An accepted upload that the object store could not keep (unreachable, denied): the client may retry."""


class UploadDiskFullError(UploadStorageError):
    """An upload refused because the server's disk is full: nothing of it was kept, and the client may upload it
    again once space is freed."""


class NoModelError(ServiceError, RuntimeError):
    """No model has been promoted yet."""


class ConflictError(ServiceError, ValueError):
    """A state transition that is not allowed (promoting a rejected model that failed to load...)."""


class InvalidArgumentsError(ServiceError, ValueError):
    """Command-line options that do not go together (the CLI's one-line message, exit code 2)."""


class OverloadedError(ServiceError, RuntimeError):
    """Sampling work refused at admission: the queue already holds its bound of samples (a 503 with Retry-After)."""

    def __init__(self, message: str, retry_after_s: int) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


class DeadlineExceededError(ServiceError, TimeoutError):
    """A sampling request whose deadline passed before its samples came; its queued work was dropped."""


class NonFiniteSamplesError(ServiceError, ArithmeticError):
    """A model sampled NaN or infinite values: it is not fit to serve (the promotion gate rejects it)."""
