"""One incoming sample between validation and its row: its encoded blobs, their keys and its content hash."""

from __future__ import annotations

import hashlib

import numpy as np

from perception.sample import BevSample
from replay import codec
from replay.blobs import blob_key


class PendingSample:
    """A sample of log ``log_id``, encoded; ``accept`` and ``rng`` are the reservoir's decision (see the writer)."""

    __slots__ = ("sample", "blob", "key", "content_hash", "x_star", "x_star_key", "accept", "rng", "nbytes")

    def __init__(self, sample: BevSample, log_id: int) -> None:
        self.sample = sample
        self.blob = codec.encode_sample(sample.x_past, sample.x_full, np.asarray(sample.trajectory, np.float32))
        self.key = blob_key(self.blob)
        meta = sample.meta
        # Arrays plus where they come from: identical arrays at another frame are another sample.
        ident = f"{self.key}:{log_id}:{int(meta.frame_index)}:{int(meta.timestamp_ns)}"
        self.content_hash = hashlib.sha256(ident.encode()).hexdigest()
        self.x_star = codec.encode_x_star(sample.x_star) if sample.x_star is not None else None
        self.x_star_key = blob_key(self.x_star) if self.x_star is not None else None
        self.nbytes = len(self.blob) + (len(self.x_star) if self.x_star is not None else 0)
        self.accept = True
        self.rng: np.random.Generator | None = None
