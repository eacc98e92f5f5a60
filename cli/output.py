"""Shared output habits of the CLI: one summary line or one JSON object, and progress bars on a terminal."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any, TypeVar

from pydantic import BaseModel
from tqdm import tqdm

T = TypeVar("T")

# What each command module's ``register`` receives (generic only to the type checker).
if TYPE_CHECKING:
    Subparsers = argparse._SubParsersAction[argparse.ArgumentParser]
else:
    Subparsers = argparse._SubParsersAction


def emit(result: BaseModel | dict[str, Any], as_json: bool, line: str) -> None:
    """Print ``line`` for people, or the result as one JSON object for scripts."""
    if as_json:
        data = result.model_dump(mode="json") if isinstance(result, BaseModel) else result
        print(json.dumps(data, sort_keys=True))
    else:
        print(line)


def progress(items: Iterable[T], total: int | None, desc: str, unit: str = "it") -> Iterator[T]:
    """A tqdm bar on stderr when it is a terminal; silent otherwise (logs and pipes stay clean)."""
    yield from tqdm(items, total=total, desc=desc, unit=unit, disable=not sys.stderr.isatty(), leave=False)


def progress_bar(total: float | None, desc: str, unit: str = "it") -> tqdm:
    """A manual tqdm bar (call ``update``) with the same terminal-only rule."""
    return tqdm(total=total, desc=desc, unit=unit, disable=not sys.stderr.isatty(), leave=False)


def advance(bar: tqdm, done: float, total: float | None, desc: str | None = None) -> None:
    """Move a manual bar to ``done`` of ``total`` (``desc``: its new label), redrawn once."""
    if desc is not None:
        bar.set_description(desc, refresh=False)
    bar.total, bar.n = total, done
    bar.refresh()


@contextmanager
def progress_to(desc: str, unit: str = "it") -> Iterator[Callable[[int, int | None], None]]:
    """A ``progress_bar`` and the ``(done, total)`` callback that moves it, for the service functions that report
    progress that way; the bar closes when the block ends, also on an error."""
    with progress_bar(None, desc, unit) as bar:
        yield lambda done, total: advance(bar, done, total)
