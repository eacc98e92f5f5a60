"""The CLI and API tables (docs/cli.md and docs/api.md, which the README links) against the code: every command,
flag and route they name exists, every command is listed, and the bad inputs they promise to refuse are one line on
stderr with exit code 2."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from cli import build_parser, main

DOCS = Path(__file__).resolve().parents[2] / "docs"
CLI_DOC = DOCS / "cli.md"
API_DOC = DOCS / "api.md"


def _section(doc: Path, title: str) -> str:
    text = doc.read_text()
    start = text.index(f"## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start : end if end > 0 else len(text)]


def _table_first_cells(doc: Path, title: str) -> list[str]:
    rows = [line for line in _section(doc, title).splitlines() if line.startswith("| `")]
    return [re.split(r"(?<!\\)\|", row)[1] for row in rows]


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _options(parser: argparse.ArgumentParser) -> set[str]:
    """Every option string of ``parser`` and of its sub-actions (``pwm replay stats --json`` ...)."""
    found = {opt for action in parser._actions for opt in action.option_strings}
    for child in _subparsers(parser).values():
        found |= _options(child)
    return found


def _cli_rows() -> list[tuple[str, list[str], str]]:
    """(command, its sub-actions named in the row, the row's text) for each `pwm ...` in the CLI table."""
    rows = []
    for cell in _table_first_cells(CLI_DOC, "CLI"):
        for usage in re.findall(r"`pwm ([^`]+)`", cell):
            words = usage.replace("\\|", "|").split()
            actions = words[1].split("|") if len(words) > 1 and re.fullmatch(r"[a-z][a-z|-]*", words[1]) else []
            rows.append((words[0], actions, usage))
    return rows


def test_every_command_and_flag_in_the_cli_table_exists_and_every_command_is_listed() -> None:
    commands = _subparsers(build_parser())
    listed = set()
    for command, actions, usage in _cli_rows():
        assert command in commands, f"docs/cli.md names `pwm {command}`, which does not exist"
        listed.add(command)
        sub = _subparsers(commands[command])
        for action in actions:
            assert not sub or action in sub, f"`pwm {usage}`: no action {action!r}"
        options = _options(commands[command])
        for flag in re.findall(r"(?<![\w-])(--?[a-z][a-z-]*)", usage):
            assert flag in options, f"`pwm {usage}`: `pwm {command}` has no {flag}"
    assert listed == set(commands), f"commands missing from the CLI table of docs/cli.md: {set(commands) - listed}"


def test_every_route_in_the_api_table_exists(data_dir: Path) -> None:
    from api.app import create_app
    from service.settings import load_settings

    # The OpenAPI document lists what the app routes (``/docs`` shows the same).
    paths = create_app(load_settings(data_dir=data_dir)).openapi()["paths"]
    known = {(method.upper(), re.sub(r"\{[^}]+\}", "{}", path)) for path, ops in paths.items() for method in ops}
    for cell in _table_first_cells(API_DOC, "API"):
        for method, named in re.findall(r"`(GET|POST|PUT|DELETE) ([^`]+)`", cell):
            # `/v1/logs[/{id}]` names both paths.
            optional = re.fullmatch(r"(.*)\[(.*)\]", named)
            for path in [optional.group(1), optional.group(1) + optional.group(2)] if optional else [named]:
                path = re.sub(r"\{[^}]+\}", "{}", path)
                assert (method, path) in known, f"docs/api.md names {method} {path}, which the app does not route"


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["train", "--steps", "0"], "--steps must be positive"),
        (["train", "--stage", "pseudo-gt", "--preset", "tiny"], "--preset applies to --stage world-model only"),
        (["evaluate", "--topic", "/lidar/points"], "--topic needs --log"),
    ],
)
def test_bad_options_are_one_line_and_exit_code_2(
    argv: list[str], message: str, data_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["--data-dir", str(data_dir), *argv]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("pwm ")]
    assert len(errors) == 1 and message in errors[0]
