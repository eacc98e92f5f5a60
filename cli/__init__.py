"""The ``pwm`` command line. Each subcommand lives in its own module under ``cli.commands`` and exposes
``register(subparsers)``; this module discovers them, sets up logging once and maps typed errors to a one-line
message with exit code 2. It is the only place in pwm that exits the process.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from pydantic import ValidationError

from cli.arguments import given
from perception.errors import PerceptionError
from replay.errors import ReplayError
from service.errors import ServiceError
from service.logging_setup import configure_logging
from service.settings import Settings, load_settings
from service.threads import prepare_process
from sim.errors import SimError
from worldmodel.errors import WorldModelError

log = logging.getLogger("pwm")

# Errors that mean "the input or the request was wrong": one line, exit code 2.
USER_ERRORS: tuple[type[BaseException], ...] = (
    SimError,
    PerceptionError,
    ReplayError,
    WorldModelError,
    ServiceError,
    ValidationError,
    FileNotFoundError,
    IsADirectoryError,
    PermissionError,
)


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr (and exit code 2, as argparse does)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="pwm",
        description="pwm: predictive world models for mobile robots, continually learned from drive logs.",
        epilog="Settings come from PWM_* environment variables, an optional YAML file, then these flags.",
    )
    parser.add_argument("--config", type=Path, help="YAML settings file (also PWM_CONFIG)")
    parser.add_argument("--data-dir", type=Path, help="data folder (PWM_DATA_DIR, default ./var)")
    parser.add_argument("--database-url", help="SQLAlchemy URL (PWM_DATABASE_URL, default SQLite in data dir)")
    parser.add_argument("--log-level", help="DEBUG, INFO, WARNING or ERROR (PWM_LOG_LEVEL)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    sub.required = True
    from cli import commands

    # Each command module names its help and description; the parser for it is made here, once for all of them.
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        command = sub.add_parser(
            info.name.replace("_", "-"),
            help=module.HELP,
            description=getattr(module, "DESCRIPTION", None),
            epilog=getattr(module, "EPILOG", None),
        )
        module.register(command)
    return parser


def settings_from_args(args: argparse.Namespace) -> Settings:
    overrides = given(data_dir=args.data_dir, database_url=args.database_url, log_level=args.log_level)
    return load_settings(args.config, **overrides)


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, ValidationError):
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ()))
        return f"invalid setting {where}: {first.get('msg')}"
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        settings = settings_from_args(args)
    except (ValidationError, ValueError, OSError) as exc:
        print(f"pwm: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    configure_logging(settings.log_level)
    # OpenMP's wait policy is read once when torch loads: set it before any command imports torch.
    prepare_process(settings.threads)
    try:
        code: int = args.handler(args, settings)
    except USER_ERRORS as exc:
        print(f"pwm {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pwm: interrupted", file=sys.stderr)
        return 130
    return code


def entry_point() -> NoReturn:
    sys.exit(main())
