"""Typed errors raised by perception. Each names what was wrong with the input."""


class PerceptionError(Exception):
    """Base class: anything perception refuses or fails to do."""


class InvalidLogError(PerceptionError, ValueError):
    """The file is not a readable MCAP log (empty, random bytes, text, corrupt header)."""


class DecompressionBombError(InvalidLogError):
    """A chunk declares an uncompressed size or ratio beyond the configured caps."""


class NoPointCloudTopicError(InvalidLogError):
    """The log holds no point-cloud topic; the message lists the topics found."""


class NoPoseTopicError(InvalidLogError):
    """A named pose topic is not in the log, or poses are needed and it has none; the message lists the topics."""


class AmbiguousTopicError(PerceptionError, ValueError):
    """Several point-cloud (or, where poses are needed, pose) topics and none chosen; the message lists them."""


class InvalidExtrinsicsError(PerceptionError, ValueError):
    """An ``--extrinsics`` value is not six finite numbers ``x,y,z,roll,pitch,yaw`` (metres, degrees)."""


class InvalidPointCloudError(PerceptionError, ValueError):
    """A point-cloud message is inconsistent (data length, missing x/y/z, point_step too small...)."""


class ConversionError(PerceptionError, ValueError):
    """A dataset folder cannot be converted (no frames, unreadable files, mismatched labels)."""


class FrameError(PerceptionError, ValueError):
    """The clouds cannot be put into the vehicle frame: the log's tf does not say where their sensor is."""


class TransformNotFoundError(FrameError):
    """No tf chain joins two frames (or not at the time asked); the message names both frames."""


class TfCycleError(FrameError):
    """The log's tf parents loop back on themselves; the message lists the loop."""
