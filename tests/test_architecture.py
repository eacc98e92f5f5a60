"""The layering as a test: ``lint-imports`` checks the contracts in pyproject.toml ([tool.importlinter]), so an
import that points up a layer (``service`` importing ``api``, a library importing ``service``...) fails here."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _contract_names() -> list[str]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    return [contract["name"] for contract in config["contracts"]]


def test_the_import_contracts_are_kept() -> None:
    names = _contract_names()
    lint_imports = Path(sys.executable).with_name("lint-imports")
    result = subprocess.run(
        [str(lint_imports), "--no-cache"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
        env={**os.environ, "COLUMNS": "200"},  # no wrapped contract names
    )
    assert result.returncode == 0, result.stdout + result.stderr
    for name in names:
        assert f"{name} KEPT" in result.stdout
    assert f"Contracts: {len(names)} kept, 0 broken." in result.stdout


def test_the_contracts_name_every_top_level_package() -> None:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    packages = {p.parent.name for p in ROOT.glob("*/__init__.py")} - {"tests", "benchmarks"}
    assert set(config["root_packages"]) == packages
    layers = next(c for c in config["contracts"] if c["type"] == "layers")["layers"]
    assert layers[:3] == ["cli", "api", "service"]  # the CLI on top; service never reaches up into api
