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
from tests.replay.helpers import corrupt_blob, fake_sha, make_sample, stored_key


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


def test_check_quarantine_handles_what_it_found_as_a_read_would(
    db_url: str, data_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Issue 31: a corrupt pseudo ground truth stayed a problem of every `pwm replay check` until some read came
    # across it; --quarantine handles what the check found at once.
    with ReplayBuffer(db_url, data_dir / "blobs") as buf:
        log = buf.register_log(fake_sha("q"), "drive.mcap", 1)
        ids = buf.add(log.id, [make_sample(i) for i in range(4)])
        batch = buf.get(ids)
        buf.set_pseudo_gt(ids[1], batch.x_full[1], "stage1-a")
        corrupt_blob(buf, str(stored_key(buf, ids[0])))
        corrupt_blob(buf, str(stored_key(buf, ids[1], "x_star_key")))
    code, out, _ = _pwm(capsys, data_dir, db_url, "replay", "check")
    assert code == 1 and "2 problems" in out
    code, out, _ = _pwm(capsys, data_dir, db_url, "replay", "check", "--quarantine", "--json")
    result = json.loads(out)
    assert code == 0 and result["ok"] is True, result
    assert result["quarantine"] == {"blobs": 2, "samples_quarantined": 1, "x_star_dropped": 1}
    assert len(result["quarantined"]) == 1 and result["quarantined"][0].startswith(f"sample {ids[0]}: quarantined")
    code, out, _ = _pwm(capsys, data_dir, db_url, "replay", "check")
    assert code == 0 and "1 quarantined samples" in out
    with ReplayBuffer(db_url, data_dir / "blobs") as buf:
        assert ids[1] in buf.stale_ids("stage1-a")  # its pseudo ground truth is regenerated next time
        assert buf.get([ids[1], ids[2], ids[3]]).x_full.shape[0] == 3  # the sound samples read as before
