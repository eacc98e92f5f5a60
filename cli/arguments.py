"""Argument types and declarations shared by several commands (one definition each, so every command words a flag
and a bad value the same)."""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, TypeVar

# What ``add_actions`` returns: the sub-parsers of a command with actions (``pwm db upgrade|current``).
if TYPE_CHECKING:
    from _typeshed import DataclassInstance

    Actions = argparse._SubParsersAction[argparse.ArgumentParser]
else:
    Actions = argparse._SubParsersAction

Handler = Callable[..., int]
Request = TypeVar("Request", bound="DataclassInstance")


def port(text: str) -> int:
    """A TCP port, 0 to 65535 (0: the system picks a free one)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a port lies in 0..65535, got {value}")
    return value


def _whole(text: str, least: int, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
    if value < least:
        raise argparse.ArgumentTypeError(f"must be {what}, got {value}")
    return value


def positive_int(text: str) -> int:
    """A whole number of 1 or more (a count of steps, samples or states)."""
    return _whole(text, 1, "a positive integer")


def count(text: str) -> int:
    """A whole number of 0 or more."""
    return _whole(text, 0, "0 or more")


def positive_metres(text: str) -> float:
    """A finite distance in metres, above 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a distance in metres, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive distance in metres, got {text}")
    return value


def non_negative(what: str) -> Callable[[str], float]:
    """A type for a finite number of 0 or more; ``what`` names it in the message ("a number of seconds")."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        if not 0 <= value < float("inf"):
            raise argparse.ArgumentTypeError(f"must be {what} (0 or more, finite), got {text}")
        return value

    return parse


def add_json(parser: argparse.ArgumentParser, what: str = "the result") -> None:
    """The ``--json`` flag every command with a report has: ``what`` is the thing printed."""
    parser.add_argument("--json", action="store_true", help=f"print {what} as one JSON object")


def add_actions(parser: argparse.ArgumentParser) -> Actions:
    """The required ACTION of a command made of actions (``pwm replay stats|check|vacuum``)."""
    actions = parser.add_subparsers(dest="action", metavar="ACTION")
    actions.required = True
    return actions


def add_action(
    actions: Actions, name: str, handler: Handler, help: str, *, description: str | None = None, json: str
) -> argparse.ArgumentParser:
    """One action with its handler and its ``--json`` flag (``json`` names what it prints)."""
    action = actions.add_parser(name, help=help, description=description)
    add_json(action, json)
    action.set_defaults(handler=handler)
    return action


def request_from(cls: type[Request], args: argparse.Namespace, **values: object) -> Request:
    """The service request ``cls`` (a dataclass) a command's flags describe: each field is the flag whose ``dest``
    is its name, or one of ``values`` (what no single flag gives, such as an options object several flags make). A
    field with neither is a mistake in the command and fails here, not as a silent default."""
    names = [f.name for f in dataclasses.fields(cls) if f.name not in values]
    return cls(**{name: getattr(args, name) for name in names}, **values)


def given(**values: object) -> dict[str, object]:
    """The values a user gave: flags left out (``None``) fall back to the settings or a saved plan."""
    return {key: value for key, value in values.items() if value is not None}
