"""Typed errors raised by the world model."""


class WorldModelError(Exception):
    """Base class: anything the world model refuses or fails to do."""


class InvalidStateError(WorldModelError, ValueError):
    """A partial state with the wrong channels or grid size, NaN, or values outside [0, 1]."""


class InvalidRequestError(WorldModelError, ValueError):
    """Sampling arguments out of range (n <= 0 or above the limit, bad temperature)."""


class CheckpointError(WorldModelError, OSError):
    """A checkpoint is missing, incomplete or does not match its config."""


class UnknownPresetError(WorldModelError, ValueError):
    """An architecture preset that does not exist."""


class GeometryMismatchError(WorldModelError, ValueError):
    """States whose BEV geometry (grid size, extent, past/future windows) is not the one a model expects."""


class UnlabelledLogError(WorldModelError, ValueError):
    """A log given as road-labeller training data carries no per-point labels."""
