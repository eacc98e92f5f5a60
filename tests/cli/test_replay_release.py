"""``pwm replay release`` through the real CLI entry point: exit 0 when nothing is quarantined or everything was
released, 1 with the samples still quarantined named, 2 with one line on bad usage. SQLite and PostgreSQL."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select

from cli import main
from replay.buffer import ReplayBuffer
from replay.schema import SampleRow
from tests.replay.helpers import fake_sha, make_sample


def _pwm(capsys: pytest.CaptureFixture[str], data_dir: Path, url: str, *args: str) -> tuple[int, str, str]:
    code = main(["--data-dir", str(data_dir), "--database-url", url, *args])
    out, err = capsys.readouterr()
    return code, out, err


def test_replay_release_exit_codes_and_report(db_url: str, data_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with ReplayBuffer(db_url, data_dir / "blobs") as buf:  # data_dir/blobs is where the settings put blobs
        log = buf.register_log(fake_sha("a"), "drive.mcap", 1, split="train")
        ids = buf.add(log.id, [make_sample(i) for i in range(5)])
        with buf.engine.connect() as conn:
            key = conn.execute(select(SampleRow.blob_key).where(SampleRow.id == ids[1])).scalar_one()
        path = buf.blobs.path(key)
    code, out, _ = _pwm(capsys, data_dir, db_url, "replay", "release")
    assert code == 0 and out.startswith("ok: 0 of 0 quarantined samples released")

    sound = path.read_bytes()
    path.write_bytes(sound[:-1] + bytes([sound[-1] ^ 0xFF]))
    with ReplayBuffer(db_url, data_dir / "blobs") as buf:
        buf.sample(64, rng=np.random.default_rng(0))  # a training draw meets it: quarantined
        assert buf.stats().quarantined == 1
    code, out, _ = _pwm(capsys, data_dir, db_url, "replay", "release")
    assert code == 1
    assert out.splitlines() == [
        out.splitlines()[0],
        f"sample {ids[1]}: blob {key[:12]} sha256 mismatch",
    ] and out.startswith("STILL QUARANTINED: 0 of 1 quarantined samples released, 1 still quarantined")

    path.write_bytes(sound)  # restored from a backup
    code, out, _ = _pwm(capsys, data_dir, db_url, "replay", "release", "--json")
    report = json.loads(out)
    assert code == 0 and report["ok"] is True and report["released"] == [ids[1]] and report["remaining"] == []
    code, out, _ = _pwm(capsys, data_dir, db_url, "replay", "stats", "--json")
    assert json.loads(out)["quarantined"] == 0


def test_replay_release_bad_usage_is_one_line_exit_2(data_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exited:
        main(["--data-dir", str(data_dir), "replay", "release", "--all"])
    _, err = capsys.readouterr()
    assert exited.value.code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0] == "pwm: error: unrecognized arguments: --all"
