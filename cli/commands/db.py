"""``pwm db upgrade|current``: the database schema (Alembic migrations shipped with pwm)."""

from __future__ import annotations

import argparse

from cli.output import Subparsers, emit
from replay.db import make_engine, redact_url
from service.settings import Settings


def register(sub: Subparsers) -> None:
    parser = sub.add_parser(
        "db",
        help="database schema: upgrade to the current revision, or show the revision",
        description="pwm migrates the database automatically whenever it opens it; `pwm db upgrade` does it "
        "explicitly (for example before starting several workers).",
    )
    actions = parser.add_subparsers(dest="action", metavar="ACTION")
    actions.required = True
    upgrade = actions.add_parser("upgrade", help="apply every pending migration")
    upgrade.add_argument("--json", action="store_true", help="print the result as one JSON object")
    upgrade.set_defaults(handler=run_upgrade)
    current = actions.add_parser("current", help="print the database's revision and the newest one")
    current.add_argument("--json", action="store_true", help="print the result as one JSON object")
    current.set_defaults(handler=run_current)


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
