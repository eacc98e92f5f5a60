"""SQLAlchemy 2.0 models: drive logs, samples, model versions, jobs and where-next maps. Alembic migrations
mirror this file.

The same tables serve SQLite (embedded) and PostgreSQL (scale-out). Times are UTC. Every column a query filters
or orders on in a hot path has an index.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Double,
    Float,
    ForeignKey,
    Index,
    Integer,
    SmallInteger,
    String,
    Text,
    UniqueConstraint,
    func,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class Base(DeclarativeBase):
    type_annotation_map = {dict[str, Any]: JSON, dt.datetime: DateTime(timezone=True)}


class LogRow(Base):
    """One ingested (or queued) drive log, identified by the sha256 of its bytes."""

    __tablename__ = "logs"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    sha256: Mapped[str] = mapped_column(String(64), unique=True)
    original_name: Mapped[str] = mapped_column(String(512))  # metadata only, never a path
    path: Mapped[str | None] = mapped_column(Text)  # server-side location of the stored log
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    status: Mapped[str] = mapped_column(String(16), index=True)  # queued|ingesting|ok|partial|too_short|refused|failed
    split: Mapped[str] = mapped_column(String(8), index=True)  # train|val, fixed per log
    world: Mapped[str | None] = mapped_column(String(32))  # simulator world style, when known
    frames: Mapped[int] = mapped_column(Integer, default=0)
    frames_skipped: Mapped[int] = mapped_column(Integer, default=0)
    samples: Mapped[int] = mapped_column(Integer, default=0)
    path_length_m: Mapped[float] = mapped_column(Float, default=0.0)
    progress: Mapped[float] = mapped_column(Float, default=0.0)  # 0..1 during ingestion
    error: Mapped[str | None] = mapped_column(Text)
    info: Mapped[dict[str, Any]] = mapped_column(default=dict)  # ingestion summary
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow, onupdate=utcnow)

    sample_rows: Mapped[list[SampleRow]] = relationship(back_populates="log")


class SampleRow(Base):
    """One BEV sample; its arrays live in the blob store under ``blob_key`` (and ``x_star_key``).

    ``slot`` numbers the samples of a split densely (0..n-1) and ``log_slot`` those of a log, so a sampler draws a
    uniform random integer and looks the row up by index: O(log n) per draw however large the buffer grows.
    Eviction fills the hole with the split's (and log's) last row to keep both dense.
    """

    __tablename__ = "samples"
    __table_args__ = (
        UniqueConstraint("content_hash", name="uq_samples_content_hash"),
        UniqueConstraint("split", "slot", name="uq_samples_split_slot"),
        UniqueConstraint("log_id", "log_slot", name="uq_samples_log_slot"),
        Index("ix_samples_seq", "seq", unique=True),
        Index("ix_samples_split_seq", "split", "seq"),
        Index("ix_samples_split_priority", "split", "priority"),
        Index("ix_samples_pseudo_gt_version", "pseudo_gt_version"),
        Index("ix_samples_x_star_key", "x_star_key"),
        Index("ix_samples_blob_key", "blob_key"),
        Index("ix_samples_log_frame", "log_id", "frame_index"),
        # Covering indexes for stats(): SQL aggregates read these instead of the wide rows.
        Index("ix_samples_log_stats", "log_id", "blob_bytes", "x_star_bytes"),
        Index("ix_samples_observed_bins", "observed_past_bin", "observed_full_bin"),
        Index("ix_samples_times_sampled", "times_sampled"),
        Index("ix_samples_label_source", "labels_source", "labeller_version"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    log_id: Mapped[int] = mapped_column(ForeignKey("logs.id", ondelete="CASCADE"))
    seq: Mapped[int] = mapped_column(BigInteger)  # global insertion order (for FIFO, recency, reservoir)
    slot: Mapped[int] = mapped_column(BigInteger)  # dense rank within the split
    log_slot: Mapped[int] = mapped_column(BigInteger)  # dense rank within the log
    content_hash: Mapped[str] = mapped_column(String(64))
    frame_index: Mapped[int] = mapped_column(Integer)
    timestamp_ns: Mapped[int] = mapped_column(BigInteger)
    pose_x: Mapped[float] = mapped_column(Double)
    pose_y: Mapped[float] = mapped_column(Double)
    pose_yaw: Mapped[float] = mapped_column(Double)
    split: Mapped[str] = mapped_column(String(8))
    grid_size: Mapped[int] = mapped_column(Integer)
    observed_past: Mapped[float] = mapped_column(Float)
    observed_full: Mapped[float] = mapped_column(Float)
    observed_past_bin: Mapped[int] = mapped_column(SmallInteger, default=0)  # histogram bin (tenths), for stats
    observed_full_bin: Mapped[int] = mapped_column(SmallInteger, default=0)
    labels_source: Mapped[str] = mapped_column(String(16), default="")
    labeller_version: Mapped[str | None] = mapped_column(String(64))  # set when labels_source == "learned"
    odometry: Mapped[str] = mapped_column(String(16), default="")
    extras: Mapped[dict[str, Any]] = mapped_column(default=dict)
    blob_key: Mapped[str] = mapped_column(String(64))
    blob_bytes: Mapped[int] = mapped_column(Integer)
    x_star_key: Mapped[str | None] = mapped_column(String(64))
    x_star_bytes: Mapped[int] = mapped_column(Integer, default=0)
    pseudo_gt_version: Mapped[str | None] = mapped_column(String(64))
    priority: Mapped[float] = mapped_column(Double, default=1.0)
    times_sampled: Mapped[int] = mapped_column(Integer, default=0)
    last_loss: Mapped[float | None] = mapped_column(Double)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    # Why the sample is quarantined (its own blob failed its sha256), None while it is sound: never drawn or read
    # for training, kept for inspection (replay.quarantine; a corrupt x_star is dropped instead).
    quarantined: Mapped[str | None] = mapped_column(String(200))

    log: Mapped[LogRow] = relationship(back_populates="sample_rows")


class BufferStateRow(Base):
    """Durable sampler state (insert/sample counters, reservoir count, byte total) as key/value rows."""

    __tablename__ = "buffer_state"

    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[int] = mapped_column(BigInteger, default=0)


class PriorityNodeRow(Base):
    """One node of a split's Fenwick (binary indexed) tree over sample priorities, keyed by 1-based position.

    Node ``i`` holds the sum of the priorities at slots ``i - lowbit(i) .. i - 1``; a prioritized draw walks
    O(log n) nodes, so sampling cost does not grow with the buffer. Rebuilt from ``samples.priority`` by vacuum.
    """

    __tablename__ = "priority_tree"

    split: Mapped[str] = mapped_column(String(8), primary_key=True)
    node: Mapped[int] = mapped_column(BigInteger, primary_key=True, autoincrement=False)
    total: Mapped[float] = mapped_column(Double)


class ModelRow(Base):
    """A model version: a checkpoint folder plus its evaluation, and its place in the promotion history."""

    __tablename__ = "models"
    __table_args__ = (UniqueConstraint("kind", "version", name="uq_models_kind_version"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    kind: Mapped[str] = mapped_column(String(32), index=True)  # world-model | pseudo-gt
    version: Mapped[str] = mapped_column(String(64))
    parent: Mapped[str | None] = mapped_column(String(64))
    preset: Mapped[str] = mapped_column(String(32))
    path: Mapped[str] = mapped_column(Text)
    status: Mapped[str] = mapped_column(String(16), index=True)  # candidate|promoted|rejected|retired|quarantined
    metrics: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    promoted_at: Mapped[dt.datetime | None] = mapped_column()


class JobRow(Base):
    """A unit of background work, claimed by a worker under a lease renewed by heartbeats."""

    __tablename__ = "jobs"
    __table_args__ = (Index("ix_jobs_claim", "status", "kind", "id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    kind: Mapped[str] = mapped_column(String(32))  # ingest | pseudo-gt | fine-tune | evaluate
    status: Mapped[str] = mapped_column(String(16))  # queued | running | done | failed
    payload: Mapped[dict[str, Any]] = mapped_column(default=dict)
    progress: Mapped[dict[str, Any]] = mapped_column(default=dict)
    result: Mapped[dict[str, Any]] = mapped_column(default=dict)
    worker: Mapped[str | None] = mapped_column(String(128))
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    lease_until: Mapped[dt.datetime | None] = mapped_column()
    heartbeat_at: Mapped[dt.datetime | None] = mapped_column()
    error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow, server_default=func.now())
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow, onupdate=utcnow)


class WhereNextMapRow(Base):
    """One computed map of what a world-model version does not know (``service.where_next``); its tiles below."""

    __tablename__ = "where_next_maps"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    model_version: Mapped[str] = mapped_column(String(64), index=True)
    tile_m: Mapped[float] = mapped_column(Double)
    visit_scale: Mapped[float] = mapped_column(Double)
    logs: Mapped[int] = mapped_column(Integer)
    states: Mapped[int] = mapped_column(Integer)
    complete: Mapped[bool] = mapped_column(Boolean)  # false when the time budget stopped it before the last log
    info: Mapped[dict[str, Any]] = mapped_column(default=dict)  # samples per state, seconds taken
    computed_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class WhereNextTileRow(Base):
    """One tile of one log in a where-next map; ``score`` is indexed per map so the top K is one index scan."""

    __tablename__ = "where_next_tiles"
    __table_args__ = (Index("ix_where_next_tiles_map_score", "map_id", "score"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    map_id: Mapped[int] = mapped_column(ForeignKey("where_next_maps.id", ondelete="CASCADE"))
    log_id: Mapped[int] = mapped_column(Integer)
    ix: Mapped[int] = mapped_column(Integer)
    iy: Mapped[int] = mapped_column(Integer)
    score: Mapped[float] = mapped_column(Double)
    entropy_sum: Mapped[float] = mapped_column(Double)
    cells: Mapped[int] = mapped_column(Integer)
    visits: Mapped[int] = mapped_column(Integer)
    state_ids: Mapped[dict[str, Any]] = mapped_column(default=dict)  # {"ids": [...]}: JSON on both databases
    nearest_state_id: Mapped[int | None] = mapped_column(Integer)
    pose_x: Mapped[float | None] = mapped_column(Double)
    pose_y: Mapped[float | None] = mapped_column(Double)
    pose_yaw: Mapped[float | None] = mapped_column(Double)
