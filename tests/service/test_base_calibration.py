"""The fitted road temperature travels with the shipped base world model: stored without touching the weights
(same version, manifest still verifies), carried into the materialised checkpoint, read when the model loads;
a base folder without one loads with temperature 1.0."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from service.base_models import (
    WORLD_MODEL,
    default_base_dir,
    materialise,
    read_manifest,
    store_base_calibration,
    verify_files,
)
from service.ingestion import file_sha256
from service.settings import Settings
from worldmodel.model import WorldModel


def _copy_base(tmp_path: Path) -> Path:
    base = tmp_path / "base"
    shutil.copytree(default_base_dir(), base, ignore=shutil.ignore_patterns("road-labeller", "pseudo-gt"))
    return base


def test_a_stored_temperature_is_read_when_the_base_loads(tmp_path: Path) -> None:
    base = _copy_base(tmp_path)
    before = read_manifest(base).entry(WORLD_MODEL)
    assert before is not None
    store_base_calibration(base, {"temperature": 1.25, "fitted_on": ["grid-1"]})
    entry = read_manifest(base).entry(WORLD_MODEL)
    assert entry is not None and entry.version == before.version
    verify_files(base, entry)  # the manifest names the new state.json
    folder = materialise(base, entry, Settings.model_validate({"data_dir": tmp_path / "var"}))
    model = WorldModel.load(folder, device="cpu")
    assert model.version == before.version and model.road_temperature == 1.25


def test_a_base_without_a_temperature_loads_with_one(tmp_path: Path) -> None:
    base = _copy_base(tmp_path)
    state_path = base / WORLD_MODEL / "state.json"
    state = json.loads(state_path.read_text())
    state.pop("calibration", None)
    state_path.write_text(json.dumps(state, indent=2))
    # An older base folder: its manifest names this state.json without a calibration.
    manifest_path = base / "manifest.json"
    manifest = read_manifest(base)
    entry = manifest.entry(WORLD_MODEL)
    assert entry is not None
    for f in entry.files:
        if f.path.endswith("state.json"):
            f.sha256, f.bytes = file_sha256(state_path), state_path.stat().st_size
    manifest_path.write_text(manifest.model_dump_json(indent=1) + "\n")
    folder = materialise(base, entry, Settings.model_validate({"data_dir": tmp_path / "var"}))
    assert WorldModel.load(folder, device="cpu").road_temperature == 1.0
