"""Logging, configured once by the CLI entry point (library code only calls ``logging.getLogger``)."""

from __future__ import annotations

import logging
import sys


def configure_logging(level: str = "INFO") -> None:
    """Send log records to stderr in one compact format; safe to call more than once."""
    root = logging.getLogger()
    for handler in list(root.handlers):
        root.removeHandler(handler)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s", "%H:%M:%S"))
    root.addHandler(handler)
    root.setLevel(level)
    # Third-party chatter that drowns our own progress lines.
    for noisy in ("alembic.runtime.migration", "httpx", "multipart"):
        logging.getLogger(noisy).setLevel(max(logging.WARNING, root.level))
