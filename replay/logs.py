"""The ``logs`` table: registering a drive log (its split fixed at that moment), reading and updating its record."""

from __future__ import annotations

import hashlib
import logging
from typing import Any, cast

import numpy as np
from sqlalchemy import Connection, Table, func, insert, or_, select, text, update
from sqlalchemy.exc import IntegrityError

from replay.errors import InvalidFieldError, UnknownLogError
from replay.records import LOG_STATUSES, LogRecord
from replay.schema import LogRow, SampleRow, utcnow
from replay.store import Store

log = logging.getLogger(__name__)

_S = cast(Table, SampleRow.__table__)
_L = cast(Table, LogRow.__table__)
UPDATABLE_LOG_FIELDS: dict[str, type | tuple[type, ...]] = {
    "status": str,
    "frames": int,
    "frames_skipped": int,
    "path_length_m": float,
    "progress": float,
    "error": (str, type(None)),
    "info": dict,
    "world": (str, type(None)),
    "path": (str, type(None)),
}


def assign_split(sha256: str, val_fraction: float, seed: int) -> str:
    """The split of a log: a pure function of its bytes' hash and the seed, so it never changes."""
    digest = hashlib.sha256(f"pwm-split:{seed}:{sha256}".encode()).digest()
    return "val" if int.from_bytes(digest[:8], "big") / 2**64 < val_fraction else "train"


# Statuses a log ends in (its ingestion is over); with no sample stored, such a log holds no state.
_ENDED = ("ok", "partial", "too_short", "refused", "failed")


class LogTable:
    """The drive logs of one buffer; ``val_fraction`` and ``seed`` decide the split of a log registered without one."""

    def __init__(self, store: Store, val_fraction: float, seed: int) -> None:
        self._store = store
        self._val_fraction = val_fraction
        self._seed = seed

    def register(
        self,
        sha256: str,
        original_name: str,
        size_bytes: int,
        *,
        path: str | None,
        world: str | None,
        split: str | None,
    ) -> LogRecord:
        """The log with these bytes, registered now (status ``queued``) unless it already was; see
        ``ReplayBuffer.register_log``, which holds the defaults."""
        if split is not None and split not in ("train", "val"):
            raise InvalidFieldError(f"split must be 'train' or 'val', got {split!r}")
        sha256 = str(sha256).lower()
        if len(sha256) != 64 or any(c not in "0123456789abcdef" for c in sha256):
            raise InvalidFieldError("sha256 must be 64 hexadecimal digits")
        if size_bytes < 0:
            raise InvalidFieldError(f"size_bytes must not be negative, got {size_bytes}")
        existing = self.find(sha256)
        if existing is not None:
            return existing
        now = utcnow()
        values: dict[str, Any] = {
            "sha256": sha256,
            "original_name": str(original_name)[:512],
            "path": path,
            "size_bytes": int(size_bytes),
            "status": "queued",
            "split": split,
            "world": world,
            "frames": 0,
            "frames_skipped": 0,
            "samples": 0,
            "path_length_m": 0.0,
            "progress": 0.0,
            "error": None,
            "info": {},
            "created_at": now,
            "updated_at": now,
        }
        try:
            with self._store.engine.connect() as conn, self._store.write_txn(conn):
                if split is None:
                    values["split"] = self._split_for_new_log(conn, sha256)
                conn.execute(insert(_L).values(**values))
        except IntegrityError:
            pass  # registered by another process at the same moment: theirs is the record
        record = self.find(sha256)
        if record is None:  # pragma: no cover - the insert or the concurrent one committed
            raise UnknownLogError(f"log {sha256[:12]} vanished while registering")
        log.info("registered log %d (%s, split %s)", record.id, record.original_name, record.split)
        return record

    def _split_for_new_log(self, conn: Connection, sha256: str) -> str:
        """The hash split, except where it would leave a split empty that a model needs: the first log goes to
        training whatever its hash (a buffer whose only drive is held out has nothing to train or fine-tune on),
        and a later log joins the validation split while it has none (without a validation log the promotion gate
        has nothing to score a candidate on). Decided inside the registering write transaction (on PostgreSQL under
        an advisory lock), so two logs registered at once cannot both see the same empty split."""
        split = assign_split(sha256, self._val_fraction, self._seed)
        if self._val_fraction <= 0:
            return split
        if conn.dialect.name == "postgresql":
            conn.execute(text("SELECT pg_advisory_xact_lock(hashtext('pwm:logs:split'))"))
        # A log that ended without a sample (refused, too short, failed before its first) fills neither split; one
        # still waiting or being ingested counts, as does one that failed after storing some.
        usable = or_(_L.c.samples > 0, _L.c.status.not_in(_ENDED))
        counts = dict(conn.execute(select(_L.c.split, func.count()).where(usable).group_by(_L.c.split)).all())
        if counts.get("train", 0) == 0:
            return "train"
        if counts.get("val", 0) == 0:
            return "val"
        return split

    def find(self, sha256: str) -> LogRecord | None:
        with self._store.engine.connect() as conn:
            row = conn.execute(select(_L).where(_L.c.sha256 == sha256.lower())).one_or_none()
        return LogRecord.model_validate(dict(row._mapping)) if row is not None else None

    def get(self, log_id: int) -> LogRecord:
        with self._store.engine.connect() as conn:
            row = conn.execute(select(_L).where(_L.c.id == log_id)).one_or_none()
        if row is None:
            raise UnknownLogError(f"no log with id {log_id}")
        return LogRecord.model_validate(dict(row._mapping))

    def all(self, status: str | None = None) -> list[LogRecord]:
        stmt = select(_L).order_by(_L.c.id)
        if status is not None:
            stmt = stmt.where(_L.c.status == status)
        with self._store.engine.connect() as conn:
            return [LogRecord.model_validate(dict(r._mapping)) for r in conn.execute(stmt)]

    def update(self, log_id: int, **fields: Any) -> LogRecord:
        """Set ingestion fields of a log (see ``UPDATABLE_LOG_FIELDS``), each checked for its type."""
        for name, value in fields.items():
            kind = UPDATABLE_LOG_FIELDS.get(name)
            if kind is None:
                raise InvalidFieldError(f"log field {name!r} cannot be set; settable: {sorted(UPDATABLE_LOG_FIELDS)}")
            if kind is float and isinstance(value, int):
                value = float(value)
            if not isinstance(value, kind) or isinstance(value, bool):
                raise InvalidFieldError(f"log field {name!r} cannot take {value!r}")
            if isinstance(value, float) and not np.isfinite(value):
                raise InvalidFieldError(f"log field {name!r} must be finite")
            fields[name] = value
        if "status" in fields and fields["status"] not in LOG_STATUSES:
            raise InvalidFieldError(f"log status must be one of {LOG_STATUSES}, got {fields['status']!r}")
        if fields:
            with self._store.engine.connect() as conn, self._store.write_txn(conn):
                done = conn.execute(update(_L).where(_L.c.id == log_id).values(**fields, updated_at=utcnow()))
                if done.rowcount == 0:
                    raise UnknownLogError(f"no log with id {log_id}")
        return self.get(log_id)

    def frame_indices(self, log_id: int) -> set[int]:
        """Frame indices of the log's samples in the buffer (so an interrupted ingestion can resume)."""
        with self._store.engine.connect() as conn:
            return {int(i) for i in conn.execute(select(_S.c.frame_index).where(_S.c.log_id == log_id)).scalars()}
