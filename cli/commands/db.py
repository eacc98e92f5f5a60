"""``pwm db upgrade|current``: the database schema (Alembic migrations shipped with pwm)."""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

from cli.arguments import add_action, add_actions
from cli.output import emit
from replay.db import redact_url
from service.settings import Settings

if TYPE_CHECKING:
    from sqlalchemy import Engine

HELP = "database schema: upgrade to the current revision, or show the revision"
DESCRIPTION = (
    "pwm migrates the database automatically whenever it opens it; `pwm db upgrade` does it "
    "explicitly (for example before starting several workers)."
)


def register(parser: argparse.ArgumentParser) -> None:
    actions = add_actions(parser)
    add_action(actions, "upgrade", run_upgrade, "apply every pending migration", json="the result")
    add_action(actions, "current", run_current, "print the database's revision and the newest one", json="the result")


def run_upgrade(args: argparse.Namespace, settings: Settings) -> int:
    from replay.migrate import upgrade

    with _database(settings) as engine:
        before = _revision(engine)
        head = upgrade(engine)
    url = redact_url(settings.resolved_database_url)
    result = {"database_url": url, "from": before, "to": head, "changed": before != head}
    change = f"upgraded {before} -> {head}" if before != head else f"already at {head}"
    line = f"{result['database_url']}: {change}"
    emit(result, args.json, line)
    return 0


def run_current(args: argparse.Namespace, settings: Settings) -> int:
    from replay.migrate import head_revision

    with _database(settings) as engine:
        current = _revision(engine)
    head = head_revision()
    url = redact_url(settings.resolved_database_url)
    result = {"database_url": url, "current": current, "head": head, "up_to_date": current == head}
    emit(result, args.json, f"{url}: at {current}, newest {head}")
    return 0


@contextmanager
def _database(settings: Settings) -> Iterator[Engine]:
    """The settings' database for one command (service.runtime opens it), disposed when the block ends."""
    from service.runtime import open_engine

    engine = open_engine(settings)
    try:
        yield engine
    finally:
        engine.dispose()


def _revision(engine: Engine) -> str | None:
    from replay.migrate import current_revision

    with engine.connect() as conn:
        return current_revision(conn)
