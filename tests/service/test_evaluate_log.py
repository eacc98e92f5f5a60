"""``pwm evaluate --log``: a held-out drive is ingested into a throw-away buffer and scored in the Table 3 layout
beside the "past only" and "nearest observed cell" baselines; the training buffer stays as it was."""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml

from cli import main
from perception.sample import BevSample, SampleMeta
from replay.db import make_engine, session_factory
from service.evaluation import evaluate_log, held_out_states, log_ingest_config, score_held_out
from service.registry import WORLD_MODEL, ModelRegistry, resolve_checkpoint
from service.runtime import open_runtime
from service.settings import Settings, load_settings
from service.training import ScoreRequest
from sim.log import SimConfig, simulate_log
from tests.perception.test_ingest import write_drive
from tests.worldmodel.roads import road_dataset
from worldmodel.metrics import observed_agreement
from worldmodel.model import WorldModel
from worldmodel.sources import ArrayBatchSource
from worldmodel.train import TrainConfig, train_world_model

ROWS = ("mean_all", "best_all", "mean_unobserved", "best_unobserved")
# Ground-truth poses (no KISS-ICP) and short windows keep the ingestion of a held-out drive to a few seconds.
PERCEPTION = {"grid_size": 64, "extent_m": 40.0, "past_m": 20.0, "future_m": 20.0, "stride_m": 4.0, "poses": "log"}


def _sim_log(path: Path, duration_s: float, seed: int = 3) -> Path:
    config = SimConfig(
        seed=seed, world="grid", duration_s=duration_s, beams=16, columns=720, moving_cars=2, size_m=300.0
    )
    simulate_log(path, config)
    return path


@dataclass(frozen=True)
class Service:
    """A config file (the CLI reads it with --config) and its settings."""

    config_file: Path
    settings: Settings

    def evaluate(self, log: Path, *flags: str) -> int:
        """The exit code of ``pwm --config <config file> evaluate --log <log> <flags>``."""
        return main(["--config", str(self.config_file), "evaluate", "--log", str(log), *flags])

    def buffer_fingerprint(self) -> tuple[int, list[int], list[str]]:
        from replay.buffer import ReplayBuffer

        with ReplayBuffer(self.settings.resolved_database_url, self.settings.blob_dir) as buffer:
            ids = buffer.ids()
            names = [log.original_name for log in buffer.logs()]
        blobs = sorted(p.name for p in self.settings.blob_dir.rglob("*") if p.is_file())
        return len(ids), ids, [*names, *blobs]


def _tiny_service(data_dir: Path, config_file: Path) -> Service:
    """A config file for the tiny preset on CPU over ``data_dir``, and its settings."""
    config = {
        "data_dir": str(data_dir),
        "perception": PERCEPTION,
        "worldmodel": {"preset": "tiny", "num_threads": 1, "device": "cpu"},
    }
    config_file.write_text(yaml.safe_dump(config))
    return Service(config_file, load_settings(config_file))


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Service:
    """A service whose training buffer holds a few hand-made states and a promoted tiny model trained on them."""
    from replay.buffer import BufferConfig, ReplayBuffer

    data_dir = tmp_path_factory.mktemp("evaluate-log")
    service = _tiny_service(data_dir, data_dir / "pwm.yaml")
    settings = service.settings
    past, full, _ = road_dataset(4, seed=1)
    with ReplayBuffer(settings.resolved_database_url, settings.blob_dir, BufferConfig(val_fraction=0.0)) as buffer:
        record = buffer.register_log(hashlib.sha256(b"train").hexdigest(), "train.mcap", 10)
        meta = [SampleMeta("train", i, i, (0.0, 0.0, 0.0), "labels", "log") for i in range(4)]
        buffer.add(record.id, [BevSample(past[i], full[i], np.zeros((2, 3), np.float32), meta[i]) for i in range(4)])
    # The library trainer, then the registry (the first world model registered is promoted): this fixture needs a
    # real promoted tiny model, not the service's training recipe.
    config = TrainConfig(preset="tiny", steps=2, batch_size=2, warmup_steps=1, device="cpu", num_threads=1)
    result = train_world_model(ArrayBatchSource(past, full), config, data_dir / "run")
    assert result.checkpoint is not None and result.version is not None
    registry = ModelRegistry(session_factory(make_engine(settings.resolved_database_url)))
    assert registry.register("world-model", result.version, result.checkpoint, "tiny").status == "promoted"
    return service


def _check_tables(result: dict[str, object]) -> None:
    for table in (result["table"], *result["baselines"].values()):  # type: ignore[attr-defined]
        assert table["ns"] == [1, 2, 4, 8]
        for row in ROWS:
            values = table["rows"][row]
            assert len(values) == 4 and any(v is not None for v in values), row
            assert all(v is None or 0.0 <= v <= 100.0 for v in values), (row, values)


def test_evaluate_log_prints_table3_and_both_baselines_and_leaves_the_training_buffer_alone(
    trained: Service, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = _sim_log(tmp_path / "held-out.mcap", duration_s=8.0)
    before = trained.buffer_fingerprint()

    assert trained.evaluate(log, "--n", "8", "--json") == 0
    result = json.loads(capsys.readouterr().out)
    assert result["labels"] == "labels" and result["grid_size"] == 64 and result["extent_m"] == 40.0
    # The drive's own labels: no warning, and no learned labeller is promoted, so nothing to set beside them.
    assert result["label_source"] == "labels" and result["label_warning"] is None
    assert result["against_learned"] is None
    assert result["states"] >= 2 and result["states"] == result["samples_in_log"]
    assert set(result["baselines"]) == {"past_only", "nearest_observed"}
    _check_tables(result)
    # Deterministic baselines: one prediction per state, so mean = best in every column; past only never finds
    # road the past did not see.
    for baseline in result["baselines"].values():
        assert baseline["rows"]["mean_unobserved"] == baseline["rows"]["best_unobserved"]
    assert result["baselines"]["past_only"]["rows"]["mean_unobserved"][0] == 0.0
    nearest = result["baselines"]["nearest_observed"]["rows"]["mean_unobserved"][0]
    assert nearest > 0.0
    # Observed agreement: a percentage of the past's observed cells, measured on the samples the table scored.
    assert isinstance(result["observed_agreement"], float) and 0.0 <= result["observed_agreement"] <= 100.0
    assert trained.buffer_fingerprint() == before

    assert trained.evaluate(log, "-n", "2", "--max-states", "2") == 0
    text = capsys.readouterr().out
    assert "label source: labels (semantic labels from the log)" in text and "2 of " in text
    assert "warning" not in text
    assert "Best (unob. only)" in text and "nearest observed cell" in text and "past only" in text
    assert "% of the cells observed in the past (mean over 2 samples and 2 states)" in text
    assert trained.buffer_fingerprint() == before


def test_evaluate_log_on_an_unlabelled_drive_uses_the_geometric_road(
    trained: Service, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log, _, _ = write_drive(tmp_path / "plain.mcap", n_frames=50, labels=False)
    assert trained.evaluate(log, "--n", "8", "--json") == 0
    result = json.loads(capsys.readouterr().out)
    assert result["labels"] == "geometric" and result["states"] >= 1
    assert result["label_source"] == "geometric"
    assert "pwm's own pipeline made (geometric" in result["label_warning"]
    _check_tables(result)
    assert trained.evaluate(log, "--n", "2") == 0
    text = capsys.readouterr().out
    assert "label source: geometric (geometric road classifier" in text
    assert "warning: scored against road labels pwm's own pipeline made (geometric" in text


def test_a_log_too_short_for_one_state_is_one_line_and_exit_code_2(
    trained: Service, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = _sim_log(tmp_path / "short.mcap", duration_s=1.0)
    before = trained.buffer_fingerprint()
    assert trained.evaluate(log) == 2
    # (Only the error line: log records of earlier tests may reach this test's stderr too.)
    [err] = [line for line in capsys.readouterr().err.splitlines() if line.startswith("pwm evaluate: error:")]
    assert "short.mcap is too short to make one state" in err and "20 m of past and 20 m of future" in err
    assert trained.buffer_fingerprint() == before


def test_a_missing_log_is_one_line_and_exit_code_2(
    trained: Service, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert trained.evaluate(tmp_path / "nope.mcap") == 2
    assert "no such log file" in capsys.readouterr().err


def test_a_checkpoint_that_records_its_geometry_is_evaluated_on_states_of_that_geometry(
    trained: Service, tmp_path: Path
) -> None:
    settings = trained.settings
    with open_runtime(settings, with_buffer=False) as rt:
        promoted, _ = resolve_checkpoint(rt.registry, WORLD_MODEL, None)
    checkpoint = shutil.copytree(promoted, tmp_path / "checkpoint")
    config_json = json.loads((checkpoint / "config.json").read_text())
    # Without a record (checkpoints from before geometry was recorded): the settings' windows on the model's grid.
    config_json["train"]["geometry"] = None
    (checkpoint / "config.json").write_text(json.dumps(config_json))
    config, source = log_ingest_config(settings, checkpoint, 64)
    assert source == "settings"
    assert (config.grid.size, config.grid.extent_m, config.past_m, config.future_m) == (64, 40.0, 20.0, 20.0)
    config_json["train"]["geometry"] = {"grid_size": 64, "extent_m": 48.0, "past_m": 10.0, "future_m": 25.0}
    (checkpoint / "config.json").write_text(json.dumps(config_json))
    config, source = log_ingest_config(settings, checkpoint, 64)
    assert source == "checkpoint"
    assert (config.grid.size, config.grid.extent_m, config.past_m, config.future_m) == (64, 48.0, 10.0, 25.0)


def test_states_ingested_once_score_like_pwm_evaluate_and_agreement_is_over_the_scored_samples(
    trained: Service, tmp_path: Path
) -> None:
    """A learning curve ingests the held-out drive once and scores every new model on those states: the same
    figures as `pwm evaluate --log`, and the observed agreement is the mean over the very samples scored."""
    settings = trained.settings
    log = _sim_log(tmp_path / "held-out.mcap", duration_s=8.0)
    with open_runtime(settings, with_buffer=False) as rt:
        once = evaluate_log(settings, log, ScoreRequest(n_samples=4, max_states=3, seed=5), registry=rt.registry)
        model_dir, version = resolve_checkpoint(rt.registry, WORLD_MODEL, None)
    model = WorldModel.load(model_dir, device="cpu")
    with held_out_states(settings, log, model_dir, model.grid_size, max_states=3) as held:
        first = score_held_out(model, held, 4, version=version, model_dir=model_dir, seed=5)
        again = score_held_out(model, held, 4, version=version, model_dir=model_dir, seed=5)
        batch = held.buffer.get(held.ids)
        expected = [
            observed_agreement(model.sample(np.asarray(past, np.float32), 4, seed=5 + i), np.asarray(past))
            for i, past in enumerate(batch.x_past)
        ]
    for result in (first, again):
        assert result.table == once.table and result.baselines == once.baselines
        assert result.observed_agreement == once.observed_agreement
    assert once.states == 3
    agreements = [a for a in expected if a is not None]
    assert once.observed_agreement == pytest.approx(100.0 * float(np.mean(agreements)))


def test_a_labelled_drive_is_also_scored_against_the_promoted_learned_labeller_side_by_side(
    trained: Service, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """With the shipped road labeller promoted, a drive with labels of its own is scored against them and against
    the labeller's road (named by its version, with the warning); an unlabelled one only against the labeller."""
    from service.base_models import ROAD_LABELLER, register_base_models

    settings = trained.settings
    other = _tiny_service(tmp_path / "var", tmp_path / "pwm.yaml")
    own = other.settings
    with open_runtime(settings, with_buffer=False) as rt:
        model_dir, _ = resolve_checkpoint(rt.registry, WORLD_MODEL, None)
    with open_runtime(own, with_buffer=False) as rt:
        # The tiny model first, so the shipped base fills in only the kinds without a version: the labeller.
        model = WorldModel.load(model_dir, device="cpu")
        rt.registry.register(WORLD_MODEL, model.version, model_dir, "tiny")
        # (The suite turns the base models off in its environment; here they are the point.)
        shipped = own.model_copy(update={"base_models": own.base_models.model_copy(update={"enabled": True})})
        labeller = register_base_models(shipped, rt.registry)[ROAD_LABELLER]
    assert labeller is not None

    log = _sim_log(tmp_path / "held-out.mcap", duration_s=8.0)
    flags = ("-n", "2", "--max-states", "3")
    assert other.evaluate(log, *flags, "--json") == 0
    result = json.loads(capsys.readouterr().out)
    assert result["label_source"] == "labels" and result["label_warning"] is None
    beside = result["against_learned"]
    assert beside["label_source"] == f"learned:{labeller}" and beside["states"] == result["states"] == 3
    assert f"learned:{labeller}: the learned road labeller" in beside["label_warning"]
    for table in (beside["table"], *beside["baselines"].values()):
        assert table["ns"] == [1, 2] and table["n_states"] == 3
        assert all(v is None or 0.0 <= v <= 100.0 for row in table["rows"].values() for v in row)
    # The same states, labelled differently: the "past only" fill never finds unseen road either way, and at least
    # one figure differs (the two labellings are not the same road).
    assert beside["baselines"]["past_only"]["rows"]["mean_unobserved"][0] == 0.0
    assert (beside["table"], beside["baselines"]) != (result["table"], result["baselines"])

    assert other.evaluate(log, *flags) == 0
    text = capsys.readouterr().out
    assert "against its own labels and against the learned labeller's road" in text
    assert f"labels  learned:{labeller}" in text and "warning (right column)" in text

    unlabelled, _, _ = write_drive(tmp_path / "plain.mcap", n_frames=50, labels=False)
    assert other.evaluate(unlabelled, "-n", "2", "--json") == 0
    result = json.loads(capsys.readouterr().out)
    assert result["label_source"] == f"learned:{labeller}" and result["against_learned"] is None
    assert "the learned road labeller" in result["label_warning"]
