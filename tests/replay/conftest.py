"""The replay tests' buffer: a real SQLite file or PostgreSQL database (``db_url``), blobs in a fresh folder, every
log in the training split (a test that needs a validation split builds its own)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from replay.buffer import BufferConfig, ReplayBuffer


@pytest.fixture
def buffer(db_url: str, data_dir: Path) -> Iterator[ReplayBuffer]:
    buf = ReplayBuffer(db_url, data_dir / "blobs", BufferConfig(val_fraction=0.0))
    yield buf
    buf.close()
