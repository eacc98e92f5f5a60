"""``pwm version``: the package version and the resolved settings that matter for locating data."""

from __future__ import annotations

import argparse
from importlib.metadata import PackageNotFoundError, version

from cli.arguments import add_json
from cli.output import emit
from replay.db import redact_url
from service.settings import Settings

HELP = "print the version, data folder and database URL"


def register(parser: argparse.ArgumentParser) -> None:
    add_json(parser)
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace, settings: Settings) -> int:
    try:
        pkg_version = version("pwm")
    except PackageNotFoundError:
        pkg_version = "0+unknown"
    result = {
        "version": pkg_version,
        "data_dir": str(settings.data_dir),
        "database_url": redact_url(settings.resolved_database_url),
    }
    emit(result, args.json, f"pwm {pkg_version}  data={settings.data_dir}  db={result['database_url']}")
    return 0
