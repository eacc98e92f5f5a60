"""The model registry over the ``models`` table: versions with their checkpoints and metrics, and promotion.

At most one version per kind is ``promoted`` (the one servers load). Promoting another retires the previous one
and records ``promoted_at``; rows are never deleted, so the history stays and a rollback is a promotion of an
older version. The first version registered for a kind is promoted at once, so a server is ready after a single
training run. Promotions are serialised (an advisory lock on PostgreSQL, the write lock on SQLite), so two
concurrent promotions can never leave two versions promoted.

With ``folders`` (a bucket is configured: ``service.model_folders``) a version's folder is published to the store
before its row exists, and ``current`` and ``get`` return versions whose ``path`` is a folder on this host,
downloaded from the store when another host published it.

A version whose stored copy does not match its manifest is ``quarantined``: never promoted again, kept with its
reason (``metrics["quarantined"]``) for an operator to look at. ``promote`` checks the stored copy first (the host
that trained a version scores its own copy, which says nothing about the bytes every other host downloads), and a
host whose download of a version fails its sha256 quarantines it. Quarantining the promoted version promotes the
newest earlier promoted version whose stored copy verifies (finally the shipped base, which every host has), so a
server started afterwards has a promoted version it can load rather than none.

A version whose folder was deleted to bound disk use (``service.retention``) is ``pruned``: its row stays with its
status and metrics, marked in ``metrics["pruned"]``; asking for its folder (``get``, ``local``) or promoting it
(a rollback) is refused with ``PrunedModelError``, and it is never chosen as a fallback.
"""

from __future__ import annotations

import builtins
import dataclasses
import datetime as dt
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

from sqlalchemy import Engine, select, text, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from replay.db import snapshot, transaction
from replay.schema import ModelRow
from service.errors import ConflictError, NoModelError, NotFoundError
from service.model_folders import ModelFolders
from worldmodel.errors import CheckpointError

log = logging.getLogger(__name__)

ModelKind = Literal["world-model", "pseudo-gt", "road-labeller"]
ModelStatus = Literal["candidate", "promoted", "rejected", "retired", "quarantined"]
MODEL_KINDS: tuple[str, ...] = get_args(ModelKind)
MODEL_STATUSES: tuple[str, ...] = get_args(ModelStatus)
WORLD_MODEL = "world-model"
PSEUDO_GT = "pseudo-gt"
ROAD_LABELLER = "road-labeller"

# What "nothing promoted" tells the user, per kind.
NO_PROMOTED: dict[str, str] = {
    WORLD_MODEL: "no promoted world model: train one with `pwm train --stage world-model`",
    PSEUDO_GT: "no pseudo-ground-truth model yet: run `pwm train --stage pseudo-gt` first",
    ROAD_LABELLER: "no promoted road labeller: run `pwm train --stage road-labeller` first",
}


class CorruptModelError(ConflictError):
    """A version whose stored copy does not match its manifest: refused, and quarantined in the registry."""


class PrunedModelError(ConflictError):
    """A version whose folder was deleted by the retention policy: its row is history, its weights are gone."""


@dataclass(frozen=True)
class ModelVersion:
    """A snapshot of one registered model version."""

    id: int
    kind: str
    version: str
    parent: str | None
    preset: str
    path: str
    status: str
    metrics: dict[str, Any] = field(default_factory=dict)
    created_at: dt.datetime | None = None
    promoted_at: dt.datetime | None = None

    @classmethod
    def from_row(cls, row: ModelRow) -> ModelVersion:
        return snapshot(cls, row)


@dataclass(frozen=True)
class Quarantined:
    """A quarantined version, and the earlier version promoted in its place (None: it was not the promoted one, or
    no earlier version verifies)."""

    version: ModelVersion
    restored: ModelVersion | None


class ModelRegistry:
    """Registered model versions and which one is promoted, per kind.

    >>> registry = ModelRegistry(factory)                                   # doctest: +SKIP
    >>> registry.register("world-model", "wm-1", "/ckpt/wm-1", "tiny")     # first one: promoted  # doctest: +SKIP
    >>> registry.register("world-model", "wm-2", "/ckpt/wm-2", "tiny", parent="wm-1")  # doctest: +SKIP
    >>> registry.promote("wm-2").status                                     # doctest: +SKIP
    'promoted'
    """

    def __init__(self, factory: sessionmaker[Session], folders: ModelFolders | None = None) -> None:
        self._factory = factory
        self.folders = folders
        bind = factory.kw.get("bind")
        self._postgres = isinstance(bind, Engine) and bind.dialect.name == "postgresql"

    def register(
        self,
        kind: str,
        version: str,
        path: str | Path,
        preset: str,
        metrics: dict[str, Any] | None = None,
        parent: str | None = None,
        auto_promote: bool = True,
    ) -> ModelVersion:
        """Record a new version as a candidate; promote it when no version of ``kind`` is promoted yet (unless
        ``auto_promote`` is off: a kind with its own gate, such as the road labeller, promotes explicitly).

        Raises ``ConflictError`` when the version is already registered for that kind. With ``folders``, the
        folder is in the store before the row is written (a shipped base version excepted: hosts have it)."""
        _check_kind(kind)
        if not version or len(version) > 64:
            raise ValueError(f"a model version must be 1 to 64 characters, got {version!r}")
        if self.folders is not None and not is_base(metrics or {}):
            self.folders.publish(kind, version, Path(path))
        try:
            with transaction(self._factory) as session:
                self._serialise(session, kind)
                if self._row(session, kind, version) is not None:
                    raise ConflictError(f"{kind} version {version} is already registered")
                first = auto_promote and self._promoted(session, kind) is None
                now = dt.datetime.now(dt.UTC)
                row = ModelRow(
                    kind=kind,
                    version=version,
                    parent=parent,
                    preset=preset,
                    path=str(path),
                    status="promoted" if first else "candidate",
                    metrics=dict(metrics or {}),
                    created_at=now,
                    promoted_at=now if first else None,
                )
                session.add(row)
                session.flush()
                registered = ModelVersion.from_row(row)
        except IntegrityError as exc:  # a concurrent registration of the same version won
            raise ConflictError(f"{kind} version {version} is already registered") from exc
        log.info("registered %s %s (%s)%s", kind, version, preset, ", promoted as the first" if first else "")
        return registered

    def promote(self, version: str, kind: str = WORLD_MODEL) -> ModelVersion:
        """Make ``version`` the served one; the previously promoted version becomes ``retired``.

        Promoting an older (retired) version is a rollback. A rejected or quarantined version is refused with
        ``ConflictError``, a pruned one with ``PrunedModelError``; promoting the version already promoted changes
        nothing. With ``folders`` the stored copy is checked first: one that does not verify is quarantined and
        refused (``CorruptModelError``)."""
        _check_kind(kind)
        wanted = self._version(kind, version)
        if wanted.status != "promoted":
            _refuse_pruned(wanted)
        self._refuse_corrupt(wanted)
        with transaction(self._factory) as session:
            self._serialise(session, kind)
            row = self._registered(session, kind, version)
            if row.status == "promoted":
                return ModelVersion.from_row(row)
            if row.status in ("rejected", "quarantined"):
                raise ConflictError(f"{kind} version {version} was {row.status} and cannot be promoted")
            now = dt.datetime.now(dt.UTC)
            previous_row = self._promoted(session, kind)
            previous = previous_row.version if previous_row is not None else "none"
            session.execute(
                update(ModelRow)
                .where(ModelRow.kind == kind, ModelRow.status == "promoted")
                .values(status="retired")
                .execution_options(synchronize_session=False)
            )
            session.execute(
                update(ModelRow)
                .where(ModelRow.id == row.id)
                .values(status="promoted", promoted_at=now)
                .execution_options(synchronize_session=False)
            )
            session.expire_all()
            promoted = self._row(session, kind, version)
            assert promoted is not None
            result = ModelVersion.from_row(promoted)
        log.info("promoted %s %s (was %s)", kind, version, previous)
        return result

    def reject(self, version: str, kind: str = WORLD_MODEL, reason: str | None = None) -> ModelVersion:
        """Mark a candidate as rejected (it failed evaluation); ``reason`` goes into its metrics."""
        _check_kind(kind)
        with transaction(self._factory) as session:
            self._serialise(session, kind)
            row = self._registered(session, kind, version)
            if row.status == "promoted":
                raise ConflictError(f"{kind} version {version} is promoted; promote another one first")
            row.status = "rejected"
            if reason:
                row.metrics = {**(row.metrics or {}), "rejected_reason": reason}
            session.flush()
            return ModelVersion.from_row(row)

    def problem(self, version: ModelVersion) -> str | None:
        """Why ``version``'s stored copy is unusable (``ModelFolders.problem``); None when it verifies, and always
        without ``folders`` or for a shipped base version (every host makes that one from its package)."""
        if self.folders is None or is_base(version.metrics):
            return None
        return self.folders.problem(version.kind, version.version)

    def quarantine(self, version: str, kind: str = WORLD_MODEL, reason: str = "") -> Quarantined:
        """Mark ``version`` quarantined with ``reason`` (it stays listed; it is never promoted again). When it was
        the promoted version, the newest earlier promoted version whose stored copy verifies is promoted in the same
        transaction (an earlier one that does not verify is quarantined too); nothing is promoted when none does."""
        _check_kind(kind)
        quarantined = {"reason": reason, "at": dt.datetime.now(dt.UTC).isoformat()}
        # Stored copies are read outside the transaction: a download must not hold the promotion lock.
        restore = self._verified_fallback(kind, version) if self._version(kind, version).status == "promoted" else None
        with transaction(self._factory) as session:
            self._serialise(session, kind)
            row = self._registered(session, kind, version)
            if row.status == "quarantined":
                return Quarantined(ModelVersion.from_row(row), None)
            was_promoted = row.status == "promoted"
            row.status = "quarantined"
            row.metrics = {**(row.metrics or {}), "quarantined": quarantined}
            restored = None
            if was_promoted and restore is not None:
                back = self._row(session, kind, restore)
                if back is not None and back.status == "retired":  # not quarantined or promoted meanwhile
                    back.status = "promoted"
                    back.promoted_at = dt.datetime.now(dt.UTC)
                    back.metrics = {**(back.metrics or {}), "restored": {**quarantined, "instead_of": version}}
                    restored = back
            session.flush()
            result = Quarantined(
                ModelVersion.from_row(row), ModelVersion.from_row(restored) if restored is not None else None
            )
        if was_promoted:
            now = result.restored.version if result.restored is not None else "none (no earlier version verifies)"
            log.error("quarantined the promoted %s %s (%s); promoted now: %s", kind, version, reason, now)
        else:
            log.error("quarantined %s %s (%s)", kind, version, reason)
        return result

    def _verified_fallback(self, kind: str, version: str) -> str | None:
        """The newest version promoted before (most recent promotion first) whose stored copy verifies; the ones
        found corrupt on the way are quarantined."""
        earlier = sorted(
            (m for m in self.list(kind) if m.promoted_at is not None and m.status == "retired" and not is_pruned(m)),
            key=lambda m: (m.promoted_at, m.id),
            reverse=True,
        )
        for candidate in earlier:
            problem = self.problem(candidate)
            if problem is None:
                return candidate.version
            self.quarantine(candidate.version, kind, reason=problem)
        return None

    def _refuse_corrupt(self, version: ModelVersion) -> None:
        """Quarantine ``version`` and raise ``CorruptModelError`` when its stored copy does not verify."""
        problem = self.problem(version)
        if problem is not None:
            self.quarantine(version.version, version.kind, reason=problem)
            raise CorruptModelError(f"{version.kind} version {version.version} is quarantined: {problem}")

    def update_metrics(self, version: str, metrics: dict[str, Any], kind: str = WORLD_MODEL) -> ModelVersion:
        """Merge ``metrics`` (an evaluation's figures) into a version's metrics."""
        _check_kind(kind)
        with transaction(self._factory) as session:
            row = self._registered(session, kind, version)
            row.metrics = {**(row.metrics or {}), **metrics}
            session.flush()
            return ModelVersion.from_row(row)

    def current(self, kind: str = WORLD_MODEL, *, local: bool = True) -> ModelVersion | None:
        """The promoted version of ``kind``, or None when nothing has been promoted yet. ``local`` False: its
        registered path, without making sure its folder is on this host (a look at which version it is)."""
        _check_kind(kind)
        with self._factory() as session:
            row = self._promoted(session, kind)
            found = ModelVersion.from_row(row) if row is not None else None
        return self.local(found) if found is not None and local else found

    def get(self, version: str, kind: str = WORLD_MODEL, *, local: bool = True) -> ModelVersion:
        """A registered version (``NotFoundError`` otherwise); ``local`` as for :meth:`current`."""
        found = self._version(kind, version)
        return self.local(found) if local else found

    def _version(self, kind: str, version: str) -> ModelVersion:
        _check_kind(kind)
        with self._factory() as session:
            return ModelVersion.from_row(self._registered(session, kind, version))

    def local(self, version: ModelVersion) -> ModelVersion:
        """``version`` with a ``path`` on this host: downloaded from the store when it is not here yet (with
        ``folders``; without, the registered path as it is). A download refused because the stored copy does not
        verify quarantines the version (``CorruptModelError``); another failure (the store unreachable) is raised
        as it is, since it says nothing about the bytes. A pruned version is ``PrunedModelError``."""
        _refuse_pruned(version)
        if self.folders is None:
            return version
        try:
            path = self.folders.local(version.kind, version.version, version.path, shipped=is_base(version.metrics))
        except CheckpointError:
            self._refuse_corrupt(version)
            raise
        return dataclasses.replace(version, path=str(path))

    def mark_pruned(self, version: str, kind: str, freed_bytes: int) -> ModelVersion:
        """Record that ``version``'s folders were deleted (``service.retention``); its status stays as it was.
        Refused (``ConflictError``) for the promoted version: it is never pruned."""
        _check_kind(kind)
        with transaction(self._factory) as session:
            self._serialise(session, kind)
            row = self._registered(session, kind, version)
            if row.status == "promoted":
                raise ConflictError(f"{kind} version {version} is promoted and cannot be pruned")
            pruned = {"at": dt.datetime.now(dt.UTC).isoformat(), "freed_bytes": int(freed_bytes)}
            row.metrics = {**(row.metrics or {}), "pruned": pruned}
            session.flush()
            return ModelVersion.from_row(row)

    def list(self, kind: str | None = None) -> builtins.list[ModelVersion]:
        """Every version (of ``kind``, when given), newest registration first."""
        query = select(ModelRow).order_by(ModelRow.id.desc())
        if kind is not None:
            _check_kind(kind)
            query = query.where(ModelRow.kind == kind)
        with self._factory() as session:
            return [ModelVersion.from_row(row) for row in session.scalars(query)]

    def _registered(self, session: Session, kind: str, version: str) -> ModelRow:
        """The row of a version that must exist (``NotFoundError`` otherwise)."""
        row = self._row(session, kind, version)
        if row is None:
            raise NotFoundError(f"{kind} version {version} is not registered")
        return row

    def _row(self, session: Session, kind: str, version: str) -> ModelRow | None:
        return session.scalars(select(ModelRow).where(ModelRow.kind == kind, ModelRow.version == version)).first()

    def _promoted(self, session: Session, kind: str) -> ModelRow | None:
        return session.scalars(
            select(ModelRow).where(ModelRow.kind == kind, ModelRow.status == "promoted").order_by(ModelRow.id.desc())
        ).first()

    def _serialise(self, session: Session, kind: str) -> None:
        """One promotion decision at a time per kind, across processes."""
        if self._postgres:
            session.execute(text("SELECT pg_advisory_xact_lock(hashtext(:key))"), {"key": f"models:{kind}"})
        else:
            # A write that changes nothing still takes SQLite's write lock for the rest of the transaction.
            session.execute(update(ModelRow).where(ModelRow.id == -1).values(status="retired"))


def is_base(metrics: dict[str, Any]) -> bool:
    """Whether a registered version's metrics mark it as the shipped base (``service.base_models`` records them)."""
    base = metrics.get("base")
    return isinstance(base, dict) and bool(base.get("shipped"))


def is_pruned(version: ModelVersion) -> bool:
    """Whether the retention policy deleted ``version``'s folders (``ModelRegistry.mark_pruned``)."""
    return isinstance(version.metrics.get("pruned"), dict)


def _refuse_pruned(version: ModelVersion) -> None:
    if is_pruned(version):
        raise PrunedModelError(
            f"{version.kind} version {version.version} was pruned (its folder was deleted to bound disk use, "
            f"settings retention.keep_versions); promote a version that is kept, or train a new one"
        )


def _check_kind(kind: str) -> None:
    if kind not in MODEL_KINDS:
        raise ValueError(f"unknown model kind {kind!r}; known: {', '.join(MODEL_KINDS)}")


def resolve_checkpoint(
    registry: ModelRegistry, kind: str, ref: str | Path | None, *, root: Path | None = None
) -> tuple[Path, str | None]:
    """The one reading of a checkpoint reference, for every model kind: (folder, registered version or None).

    ``ref`` is a folder that exists (taken as is; no version), None or ``"current"`` (the promoted version), a
    registered version, or, with ``root``, the name of a folder under ``root`` (a checkpoint written but not
    registered). Raises :class:`NoModelError` when nothing of ``kind`` is promoted and :class:`NotFoundError` for
    a version that is neither registered nor (with ``root``) a folder.
    """
    if ref is not None and Path(ref).exists():
        return Path(ref), None
    if ref is None or str(ref) == "current":
        current = registry.current(kind)
        if current is None:
            raise NoModelError(NO_PROMOTED[kind])
        return Path(current.path), current.version
    name = str(ref)
    try:
        row = registry.get(name, kind)
    except NotFoundError:
        if root is None:
            raise
        if (root / name).is_dir():
            return root / name, name
        raise NotFoundError(f"no {kind} model {name!r}: neither a checkpoint folder nor a known version") from None
    return Path(row.path), row.version
