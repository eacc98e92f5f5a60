"""Stage 2 through the service: a real replay buffer (SQLite file) feeds training; the checkpoint is published,
registered and promoted; evaluation and the CLI commands work on it end to end."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from cli import main
from perception.grid import N_CHANNELS, Channel
from perception.sample import BevSample, SampleMeta
from service.runtime import open_runtime
from service.settings import Settings, load_settings
from service.training import (
    ScoreRequest,
    TrainRequest,
    augmentation,
    evaluate_model,
    train_stage2,
    world_model_root,
)
from tests.worldmodel.roads import road_dataset

pytest.importorskip("replay.buffer")


def _config(data_dir: Path) -> dict[str, object]:
    return {
        "data_dir": str(data_dir),
        "replay": {"val_fraction": 0.5},
        "perception": {"grid_size": 64, "extent_m": 20.0},
        "worldmodel": {"preset": "tiny", "steps": 3, "batch_size": 2, "num_threads": 1, "device": "cpu"},
    }


@pytest.fixture
def settings(data_dir: Path) -> Settings:
    from replay.buffer import BufferConfig, ReplayBuffer

    config = _config(data_dir)
    (data_dir / "pwm.yaml").write_text(yaml.safe_dump(config))
    s = load_settings(data_dir / "pwm.yaml")
    buffer = ReplayBuffer(s.resolved_database_url, s.blob_dir, BufferConfig(val_fraction=0.5, seed=0))
    past, full, _ = road_dataset(12, seed=1)
    for k in range(6):
        record = buffer.register_log(hashlib.sha256(f"log{k}".encode()).hexdigest(), f"log{k}.mcap", 10)
        samples = [
            BevSample(
                past[i],
                full[i],
                np.zeros((2, 3), np.float32),
                SampleMeta(f"log{k}", i, i, (0.0, 0.0, 0.0), "labels", "log"),
            )
            for i in (2 * k, 2 * k + 1)
        ]
        buffer.add(record.id, samples)
    assert buffer.ids(split="train") and buffer.ids(split="val")
    buffer.close()
    return s


def test_train_stage2_publishes_registers_and_promotes_the_first_model(settings: Settings) -> None:
    with open_runtime(settings) as rt:
        first = train_stage2(rt)
        assert first["steps"] == 3 and first["registered"] and first["promoted"]
        published = Path(first["path"])
        assert published == world_model_root(settings) / first["version"]
        assert (published / "ema.safetensors").is_file()
        second = train_stage2(rt, TrainRequest(steps=2, init_from="current"))
        assert second["parent"] == first["version"] and second["registered"] and not second["promoted"]
        resumed = train_stage2(rt, TrainRequest(steps=4, resume=True))
        assert resumed["steps"] == 4 and resumed["steps_run"] == 2


def test_evaluate_model_gives_table3_on_the_validation_split(settings: Settings) -> None:
    with open_runtime(settings) as rt:
        trained = train_stage2(rt)
        result = evaluate_model(rt, ScoreRequest(n_samples=4, max_states=3))
    assert result["version"] == trained["version"] and result["states"] == 3
    table = result["table"]
    assert table["ns"] == [1, 2, 4]
    for n in range(3):
        mean, best = table["rows"]["mean_all"][n], table["rows"]["best_all"][n]
        assert mean is None or 0.0 <= mean <= best <= 100.0
    assert "Best (unob. only)" in result["text"]
    # Every state's label source gets its own table; here all states come from labelled simulated drives.
    assert set(result["by_label_source"]) == {"labels"}
    assert result["by_label_source"]["labels"]["rows"] == table["rows"]
    assert "by label source (labels: " in result["text"]


def test_cli_train_sample_evaluate(settings: Settings, data_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = ["--config", str(data_dir / "pwm.yaml")]
    assert main([*cfg, "train", "--stage", "world-model", "--steps", "2", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["promoted"] and summary["steps"] == 2

    past, _, _ = road_dataset(1, seed=7)
    np.save(data_dir / "state.npy", past[0])
    out, png = data_dir / "worlds.npy", data_dir / "worlds.png"
    args = ["sample", "--input", str(data_dir / "state.npy"), "-n", "5", "--out", str(out), "--png", str(png)]
    assert main([*cfg, *args, "--seed", "3"]) == 0
    worlds = np.load(out)
    assert worlds.shape == (5, 2, 64, 64) and worlds.dtype == np.float32
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    capsys.readouterr()

    assert main([*cfg, "evaluate", "-n", "2", "--max-states", "2"]) == 0
    text = capsys.readouterr().out
    assert "Mean (all regions)" in text and "#samples" in text

    bad = past[0].copy()
    bad[Channel.ROAD, 0, 0] = 2.0
    np.save(data_dir / "bad.npy", bad)
    assert main([*cfg, "sample", "--input", str(data_dir / "bad.npy"), "-n", "2", "--out", str(out)]) == 2
    assert "[0, 1]" in capsys.readouterr().err
    assert main([*cfg, *args, "-n", "100000"]) == 2
    assert "between 1" in capsys.readouterr().err


def test_service_augmentation_keeps_past_and_target_aligned_and_fills_unseen(settings: Settings) -> None:
    past, full, _ = road_dataset(1, seed=0)
    stack = np.concatenate([past[0], full[0]])  # how the replay source hands a pair over
    augment = augmentation(settings)
    assert augment is not None
    out = augment(stack, np.random.default_rng(3))
    assert out.shape == stack.shape
    # Whatever the transform, the past is still a sub-view of the full state: road agrees where both saw it.
    seen = (out[Channel.OBSERVED] > 0.5) & (out[N_CHANNELS + Channel.OBSERVED] > 0.5)
    assert seen.any()
    np.testing.assert_array_equal(out[Channel.ROAD][seen], out[N_CHANNELS + Channel.ROAD][seen])
    # Cells unseen in either state read exactly 0.5, in the target half too (each state is augmented as one).
    for offset in (0, N_CHANNELS):
        unseen = out[offset + Channel.OBSERVED] < 0.5
        assert np.all(out[offset + Channel.ROAD][unseen] == 0.5)
