"""Real BEV samples for the buffer tests (small grids with a road band, observed masks and a trajectory), and reading
or damaging what the buffer stored for one."""

from __future__ import annotations

import hashlib

import numpy as np
from sqlalchemy import select

from perception.grid import N_CHANNELS, Channel
from perception.sample import BevSample, SampleMeta
from replay.buffer import ReplayBuffer
from replay.schema import SampleRow


def make_sample(seed: int, size: int = 64, frame: int | None = None, log_name: str = "drive.mcap") -> BevSample:
    """A distinct, plausible sample: the road band and observed area depend on ``seed``."""
    rng = np.random.default_rng(seed)
    full = np.zeros((N_CHANNELS, size, size), dtype=np.float32)
    full[Channel.ROAD] = 0.5
    col = int(rng.integers(size // 4, 3 * size // 4))
    width = int(rng.integers(3, 8))
    full[Channel.ROAD, :, :] = 0.05
    full[Channel.ROAD, :, col : col + width] = 0.95
    full[Channel.INTENSITY] = rng.random((size, size), dtype=np.float32)
    full[Channel.OBSERVED] = 1.0
    past = full.copy()
    cut = int(rng.integers(size // 4, 3 * size // 4))
    past[Channel.OBSERVED, :cut] = 0.0
    past[Channel.ROAD, :cut] = 0.5
    past[Channel.INTENSITY, :cut] = 0.0
    trajectory = np.cumsum(rng.normal(size=(20, 3)), axis=0).astype(np.float32)
    index = seed if frame is None else frame
    meta = SampleMeta(log_name, index, 1_000_000 * index, (float(index), 2.0 * index, 0.1), "labels", "kiss-icp")
    return BevSample(past, full, trajectory, meta, extras={"speed": 1.5})


def fake_sha(name: str) -> str:
    return hashlib.sha256(name.encode()).hexdigest()


def stored_key(buffer: ReplayBuffer, sample_id: int, column: str = "blob_key") -> str | None:
    """The key a sample's row names in ``column`` (``blob_key``, ``x_star_key``)."""
    with buffer.engine.connect() as conn:
        key = conn.execute(select(getattr(SampleRow, column)).where(SampleRow.id == sample_id)).scalar_one()
    return None if key is None else str(key)


def corrupt_blob(buffer: ReplayBuffer, key: str) -> bytes:
    """Flip one byte of blob ``key`` on disk; its sound bytes, for a repair."""
    path = buffer.blobs.path(key)
    sound = path.read_bytes()
    data = bytearray(sound)
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    return sound
