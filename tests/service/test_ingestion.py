"""Ingestion into the real replay buffer (SQLite and PostgreSQL), resumption, and the ingest / preview CLI."""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import numpy as np
import pytest

from cli import main
from replay.buffer import ReplayBuffer
from service.ingestion import ingest_into_buffer
from service.settings import Settings, load_settings
from tests.perception.test_ingest import write_drive

WINDOWS = {"past_m": 10.0, "future_m": 10.0, "stride_m": 3.0, "grid_size": 64, "poses": "log"}


@pytest.fixture(scope="module")
def drive_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path, _, _ = write_drive(tmp_path_factory.mktemp("logs") / "street.mcap", n_frames=40)
    return path


def _settings(data_dir: Path, url: str | None = None) -> Settings:
    return load_settings(data_dir=data_dir, database_url=url, perception=WINDOWS)


def test_ingest_stores_samples_and_records_the_log(drive_log: Path, db_url: str, data_dir: Path) -> None:
    settings = _settings(data_dir, db_url)
    with ReplayBuffer(db_url, settings.blob_dir) as buffer:
        report = ingest_into_buffer(drive_log, buffer, settings)
        assert report.status == "ok" and report.samples > 0
        ids = buffer.ids()
        assert len(ids) == report.samples
        (record,) = buffer.logs()
        assert record.status == "ok" and record.frames == 40 and record.original_name == "street.mcap"
        assert record.path_length_m == pytest.approx(report.path_length_m)
        assert record.info["samples"] == report.samples
        batch = buffer.get(ids)
        assert batch.x_past.shape == (len(ids), 6, 64, 64)
        assert sorted(m.frame_index for m in batch.metas) == sorted(buffer.frame_indices(record.id))

        again = ingest_into_buffer(drive_log, buffer, settings)  # idempotent, and cheaper: nothing recomposed
        assert again.samples == 0 and again.samples_existing == report.samples
        assert buffer.ids() == ids and len(buffer.logs()) == 1


def test_killed_ingestion_keeps_committed_batches_and_resumes(
    drive_log: Path, sqlite_url: str, data_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    settings = _settings(data_dir, sqlite_url).model_copy(deep=True)
    settings.replay.insert_batch = 1

    def kill(frames: int, expected: int | None) -> None:
        if frames == 30:
            raise KeyboardInterrupt  # as a Ctrl-C or a killed worker would, mid-log

    with ReplayBuffer(sqlite_url, settings.blob_dir) as buffer:
        with pytest.raises(KeyboardInterrupt):
            ingest_into_buffer(drive_log, buffer, settings, on_progress=kill)
        kept = buffer.ids()
        assert kept  # committed batches survive
        report = ingest_into_buffer(drive_log, buffer, settings)
        assert report.samples_existing == len(kept) and report.samples > 0
        assert set(kept) < set(buffer.ids())
        assert buffer.logs()[0].status == "ok"


def test_unreadable_log_marks_the_log_failed(tmp_path: Path, sqlite_url: str, data_dir: Path) -> None:
    from perception.errors import InvalidLogError

    bad = tmp_path / "notes.mcap"
    bad.write_text("this is not a drive log\n")
    settings = _settings(data_dir, sqlite_url)
    with ReplayBuffer(sqlite_url, settings.blob_dir) as buffer:
        with pytest.raises(InvalidLogError):
            ingest_into_buffer(bad, buffer, settings)
        (record,) = buffer.logs()
        assert record.status == "failed" and "InvalidLogError" in (record.error or "")
        assert buffer.ids() == []


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    idat = data.index(b"IDAT")
    length = int.from_bytes(data[idat - 4 : idat], "big")
    raw = zlib.decompress(data[idat + 4 : idat + 4 + length])
    assert len(raw) == height * (1 + 3 * width)
    return width, height


def test_cli_ingest_to_folder_and_preview(drive_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "samples"
    base = ["--data-dir", str(tmp_path / "var"), "ingest", str(drive_log), "--out-dir", str(out)]
    code = main(
        [*base, "--grid", "64", "--past-m", "10", "--future-m", "10", "--stride-m", "3", "--poses", "log", "--json"]
    )
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    for key in (
        "frames_read",
        "frames_skipped",
        "samples",
        "path_length_m",
        "odometry",
        "labels",
        "seconds",
        "frames_per_s",
        "status",
        "error",
    ):
        assert key in report
    files = sorted(out.glob("*.npz"))
    assert report["samples"] == len(files) > 0 and not list(out.glob("*.tmp"))
    with np.load(files[0]) as data:
        assert data["x_past"].shape == (6, 64, 64)
        assert json.loads(str(data["meta"]))["log_name"] == "street.mcap"
    png = tmp_path / "preview.png"
    assert main(["--data-dir", str(tmp_path / "var"), "preview", str(files[0]), "--png", str(png)]) == 0
    assert _png_size(png) == (2 * 256 + 4, 256)


def test_cli_ingest_into_buffer_then_preview_by_id(
    drive_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    var = str(tmp_path / "var")
    args = [
        "--data-dir",
        var,
        "ingest",
        str(drive_log),
        "--grid",
        "64",
        "--past-m",
        "10",
        "--future-m",
        "10",
        "--poses",
        "log",
    ]
    assert main(args) == 0
    line = capsys.readouterr().out
    assert "street.mcap: ok" in line and "replay buffer" in line
    png = tmp_path / "p.png"
    assert main(["--data-dir", var, "preview", "1", "--png", str(png), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["grid_size"] == 64
    assert main(["--data-dir", var, "preview", "999", "--png", str(png)]) == 2


def test_cli_bad_log_is_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "random.mcap"
    bad.write_bytes(np.random.default_rng(0).bytes(4096))
    out = tmp_path / "samples"
    assert main(["--data-dir", str(tmp_path / "var"), "ingest", str(bad), "--out-dir", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("pwm ingest: error:") and "\n" not in err
    assert not out.exists() or not list(out.iterdir())
