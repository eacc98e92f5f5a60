"""``pwm replay stats|check|vacuum`` and ``pwm db upgrade|current`` through the real CLI entry point."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from sqlalchemy import select

from cli import main
from replay.buffer import ReplayBuffer
from replay.migrate import head_revision
from replay.schema import SampleRow
from tests.replay.helpers import fake_sha, make_sample


def _pwm(capsys: pytest.CaptureFixture[str], data_dir: Path, url: str, *args: str) -> tuple[int, str, str]:
    code = main(["--data-dir", str(data_dir), "--database-url", url, *args])
    out, err = capsys.readouterr()
    return code, out, err


def test_db_upgrade_then_current(db_url: str, data_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _pwm(capsys, data_dir, db_url, "db", "upgrade", "--json")
    assert code == 0
    result = json.loads(out)
    assert (result["from"], result["to"], result["changed"]) == (None, head_revision(), True)
    code, out, _ = _pwm(capsys, data_dir, db_url, "db", "upgrade", "--json")
    assert json.loads(out)["changed"] is False
    code, out, _ = _pwm(capsys, data_dir, db_url, "db", "current", "--json")
    assert json.loads(out)["up_to_date"] is True


def test_replay_stats_check_vacuum(db_url: str, data_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with ReplayBuffer(db_url, data_dir / "blobs") as buf:  # data_dir/blobs is where the settings put blobs
        log = buf.register_log(fake_sha("a"), "first drive.mcap", 1)
        ids = buf.add(log.id, [make_sample(i) for i in range(5)])
        with buf.engine.connect() as conn:
            key = conn.execute(select(SampleRow.blob_key).where(SampleRow.id == ids[2])).scalar_one()
        buf.blobs.put(b"an orphan")
        blob_path = buf.blobs.path(key)
    code, out, _ = _pwm(capsys, data_dir, db_url, "replay", "stats", "--json")
    assert code == 0
    stats = json.loads(out)
    assert stats["samples"] == 5 and stats["per_log"][0]["original_name"] == "first drive.mcap"
    code, out, _ = _pwm(capsys, data_dir, db_url, "replay", "stats", "--logs")
    assert code == 0 and out.startswith("5 samples from 1 logs") and "first drive.mcap" in out
    code, out, _ = _pwm(capsys, data_dir, db_url, "replay", "check")
    assert code == 0 and out.startswith("ok:") and "1 orphan blobs" in out
    blob_path.unlink()
    code, out, _ = _pwm(capsys, data_dir, db_url, "replay", "check")
    assert code == 1
    assert out.startswith("PROBLEMS") and f"sample {ids[2]}: blob {key[:12]} missing" in out
    code, out, _ = _pwm(capsys, data_dir, db_url, "replay", "check", "--json")
    assert code == 1 and json.loads(out)["problems"] == [f"sample {ids[2]}: blob {key[:12]} missing"]
    code, out, _ = _pwm(capsys, data_dir, db_url, "replay", "vacuum", "--json")
    assert code == 0 and json.loads(out)["orphans_removed"] == 1


def test_unreachable_database_is_one_line_exit_2(data_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    url = "postgresql+psycopg://robot:hunter2@127.0.0.1:1/pwm"
    code, out, err = _pwm(capsys, data_dir, url, "replay", "stats")
    assert code == 2 and out == ""
    assert "127.0.0.1:1/pwm" in err and "hunter2" not in err and len(err.strip().splitlines()) == 1
