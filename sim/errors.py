"""Typed errors raised by the simulator."""


class SimError(Exception):
    """Base class: anything the simulator refuses or fails to do."""


class InvalidSimConfigError(SimError, ValueError):
    """Simulation parameters out of range (beams, rate, duration, world style...)."""


class OutputPathError(SimError, OSError):
    """The output log cannot be written where asked."""
