"""docker/compose.yaml as compose reads it: its services, and its variable interpolation for the forms it uses."""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

COMPOSE = Path(__file__).resolve().parents[2] / "docker" / "compose.yaml"
_VARIABLE = re.compile(r"\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:\?|:-)(?P<arg>[^}]*))?\}")


class MissingVariableError(Exception):
    """A ``${NAME:?message}`` whose variable is unset or empty: compose refuses the whole file."""


def interpolate(value: str, env: Mapping[str, str]) -> str:
    """Compose's variable interpolation for the forms the file uses: ``${NAME}``, ``${NAME:-default}`` and
    ``${NAME:?message}``."""

    def one(match: re.Match[str]) -> str:
        name, op, arg = match.group("name"), match.group("op"), match.group("arg")
        got = env.get(name, "")
        if op == ":?" and not got:
            raise MissingVariableError(f"{name}: {arg}")
        return got or (arg if op == ":-" else "")

    return _VARIABLE.sub(one, value)


def services() -> dict[str, Any]:
    """The file's services, YAML merge keys (``<<: *anchor``) resolved."""
    return dict(yaml.safe_load(COMPOSE.read_text())["services"])
