"""Every module, class or function that docs/interfaces.md and docs/architecture.md name as a backticked dotted path
(``service.ingestion.get_ingest_config(settings)``, ``replay.queries``) exists: the longest importable prefix is
imported and the rest looked up attribute by attribute. A rename that forgets the contract document fails here."""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"
PACKAGES = ("cli", "api", "service", "replay", "worldmodel", "perception", "sim", "durable")
# A backticked span that starts with a package and a dot; the dotted name is what precedes any call or space.
NAME = re.compile(r"`((?:" + "|".join(PACKAGES) + r")(?:\.[A-Za-z_][A-Za-z0-9_]*)+)[^`]*`")


def dotted_names(text: str) -> set[str]:
    return set(NAME.findall(text))


def resolve(name: str) -> object:
    """The object ``name`` denotes; raises ImportError or AttributeError saying which part is missing."""
    parts = name.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj: object = importlib.import_module(".".join(parts[:cut]))
        except ModuleNotFoundError as exc:
            if exc.name is not None and not name.startswith(exc.name):
                raise  # the module exists but one of its own imports is missing: a real failure, not a name
            continue
        for attr in parts[cut:]:
            if not hasattr(obj, attr):
                raise AttributeError(f"{'.'.join(parts[:cut])} has no {'.'.join(parts[cut:])}")
            obj = getattr(obj, attr)
        return obj
    raise ImportError(f"no module {parts[0]}")


def test_the_pattern_finds_dotted_names_and_resolve_refuses_a_missing_one() -> None:
    text = "`service.ingestion.get_ingest_config(settings, **overrides)` and `replay.queries`, not `config.json`"
    assert dotted_names(text) == {"service.ingestion.get_ingest_config", "replay.queries"}
    assert callable(resolve("service.ingestion.get_ingest_config"))
    with pytest.raises(AttributeError, match="service.ingestion has no ingest_config"):
        resolve("service.ingestion.ingest_config")
    with pytest.raises(AttributeError, match="replay has no no_such_module"):
        resolve("replay.no_such_module")


@pytest.mark.parametrize("doc", ["interfaces.md", "architecture.md"])
def test_every_dotted_name_in_the_doc_exists(doc: str) -> None:
    names = dotted_names((DOCS / doc).read_text())
    assert names, f"{doc} names no dotted module path any more: the pattern is stale"
    missing = []
    for name in sorted(names):
        try:
            resolve(name)
        except (ImportError, AttributeError) as exc:
            missing.append(f"{name}: {exc}")
    assert not missing, f"{doc} names what does not exist:\n" + "\n".join(missing)
