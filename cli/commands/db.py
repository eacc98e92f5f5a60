"""``pwm db upgrade|current``: the database schema (Alembic migrations shipped with pwm)."""

from __future__ import annotations

import argparse

from cli.arguments import add_action, add_actions
from cli.output import emit
from replay.db import make_engine, redact_url
from service.settings import Settings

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
    from replay.migrate import current_revision, upgrade

    url = settings.resolved_database_url
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            before = current_revision(conn)
        head = upgrade(engine)
    finally:
        engine.dispose()
    result = {"database_url": redact_url(url), "from": before, "to": head, "changed": before != head}
    change = f"upgraded {before} -> {head}" if before != head else f"already at {head}"
    line = f"{result['database_url']}: {change}"
    emit(result, args.json, line)
    return 0


def run_current(args: argparse.Namespace, settings: Settings) -> int:
    from replay.migrate import current_revision, head_revision

    url = settings.resolved_database_url
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            current = current_revision(conn)
    finally:
        engine.dispose()
    head = head_revision()
    result = {"database_url": redact_url(url), "current": current, "head": head, "up_to_date": current == head}
    emit(result, args.json, f"{result['database_url']}: at {current}, newest {head}")
    return 0
