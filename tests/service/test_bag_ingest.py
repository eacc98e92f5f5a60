"""ROS bags straight into ``pwm ingest`` (and ``pwm evaluate --log`` / ``pwm predict``): the bag is converted once
into ``<data_dir>/converted/<content key>/`` and ingested as its MCAP recording would be.

The drive is a ROS 2 MCAP written with ``mcap_ros2``'s writer (``tests.perception.test_ingest.write_drive``); the
bags are written from its decoded messages by ``rosbags``' own ROS 1 and ROS 2 writers, with the helpers of
``tests.perception.test_bag_inputs``.
"""

from __future__ import annotations

import io
import json
import shutil
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin

from cli import main
from replay.records import LogRecord, SampleBatch
from service.drive_inputs import CONVERTED, bag_sha256, drive_log
from service.ingestion import file_sha256
from service.runtime import open_runtime
from service.settings import load_settings
from tests.perception.test_bag_inputs import _write_ros1_bag, _write_ros2_bag
from tests.perception.test_ingest import write_drive

WINDOWS = ["--grid", "64", "--past-m", "10", "--future-m", "10", "--stride-m", "3", "--poses", "log"]


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("bag-ingest")
    drive, _, _ = write_drive(root / "drive.mcap", n_frames=40)
    return {
        "mcap": drive,
        "ros1": _write_ros1_bag(drive, root / "drive.bag"),
        "ros2": _write_ros2_bag(drive, root / "drive-ros2", StoragePlugin.SQLITE3),
    }


def _ingest(var: Path, log: Path, capsys: pytest.CaptureFixture[str]) -> dict[str, object]:
    assert main(["--data-dir", str(var), "ingest", str(log), *WINDOWS, "--json"]) == 0
    report: dict[str, object] = json.loads(capsys.readouterr().out)
    return report


def _stored(var: Path) -> tuple[list[LogRecord], SampleBatch]:
    with open_runtime(load_settings(data_dir=var)) as rt:
        return rt.buffer.logs(), rt.buffer.get(sorted(rt.buffer.ids()))


def _cache(var: Path) -> dict[str, int]:
    """Every entry under the conversion cache, with its inode (a file written again gets a new one)."""
    root = var / CONVERTED
    return {str(p.relative_to(root)): p.stat().st_ino for p in sorted(root.rglob("*"))} if root.exists() else {}


@pytest.fixture(scope="module")
def reference(recordings: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> SampleBatch:
    """The samples ``pwm ingest`` stores from the MCAP recording itself."""
    var = tmp_path_factory.mktemp("reference") / "var"
    with redirect_stdout(io.StringIO()) as out:  # capsys is per test; this module fixture keeps its own line
        assert main(["--data-dir", str(var), "ingest", str(recordings["mcap"]), *WINDOWS]) == 0
    assert "drive.mcap: ok" in out.getvalue()
    assert not (var / CONVERTED).exists()  # an MCAP is read where it is
    _, batch = _stored(var)
    assert len(batch) >= 3
    return batch


def _assert_same_samples(batch: SampleBatch, reference: SampleBatch) -> None:
    assert len(batch) == len(reference)
    assert [m.frame_index for m in batch.metas] == [m.frame_index for m in reference.metas]
    assert [m.timestamp_ns for m in batch.metas] == [m.timestamp_ns for m in reference.metas]
    assert np.array_equal(batch.x_past, reference.x_past) and np.array_equal(batch.x_full, reference.x_full)
    for a, b in zip(batch.trajectories, reference.trajectories, strict=True):
        assert np.array_equal(a, b)
    for meta, ref in zip(batch.metas, reference.metas, strict=True):
        assert np.allclose(meta.pose_xy_yaw, ref.pose_xy_yaw, rtol=0, atol=1e-9)


def test_a_ros1_bag_is_ingested_as_its_mcap_recording_and_converted_once(
    recordings: dict[str, Path], reference: SampleBatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    var = tmp_path / "var"
    report = _ingest(var, recordings["ros1"], capsys)
    assert report["status"] == "ok" and report["samples"] == len(reference)
    converted = var / CONVERTED / file_sha256(recordings["ros1"]) / "drive.mcap"
    assert _cache(var).keys() == {converted.parent.name, f"{converted.parent.name}/drive.mcap"}
    (record,), batch = _stored(var)
    # The buffer points at the kept conversion: the road labeller reads logs again from their recorded path.
    assert record.path == str(converted.resolve()) and record.original_name == "drive.mcap"
    assert record.sha256 == file_sha256(converted)
    _assert_same_samples(batch, reference)

    cache = _cache(var)
    again = _ingest(var, recordings["ros1"], capsys)
    assert _cache(var) == cache  # the same entries, the same file: not converted again
    assert (again["samples"], again["samples_existing"]) == (0, len(reference))
    records, batch_again = _stored(var)
    assert len(records) == 1 and batch_again.ids == batch.ids


def test_a_ros2_bag_folder_is_ingested_and_a_changed_one_converted_again(
    recordings: dict[str, Path], reference: SampleBatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    var = tmp_path / "var"
    report = _ingest(var, recordings["ros2"], capsys)
    assert report["status"] == "ok"
    _, batch = _stored(var)
    _assert_same_samples(batch, reference)
    settings = load_settings(data_dir=var)
    first = drive_log(recordings["ros2"], settings)
    assert first == var / CONVERTED / bag_sha256(recordings["ros2"]) / "drive-ros2.mcap" and first.is_file()

    # The same folder edited in place (a comment in its metadata.yaml) is another bag: another key, converted anew.
    changed = tmp_path / "drive-ros2"
    shutil.copytree(recordings["ros2"], changed)
    with (changed / "metadata.yaml").open("a") as stream:
        stream.write("# edited\n")
    second = drive_log(changed, settings)
    assert second.name == first.name and second.parent != first.parent and second.is_file()
    assert len(_cache(var)) == 4  # two key folders, one log in each


def test_a_truncated_bag_is_one_line_exit_2_and_leaves_buffer_and_cache_empty(
    recordings: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "truncated.bag"
    data = recordings["ros1"].read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    var = tmp_path / "var"
    assert main(["--data-dir", str(var), "ingest", str(bad), *WINDOWS]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert err.startswith("pwm ingest: error: bag") and len(err.splitlines()) == 1 and captured.out == ""
    assert _cache(var) == {}
    with open_runtime(load_settings(data_dir=var)) as rt:
        assert rt.buffer.logs() == [] and rt.buffer.ids() == []


@pytest.mark.parametrize("command", [["evaluate", "-n", "1", "--log"], ["predict", "--out", "pred.mcap"]])
def test_evaluate_and_predict_convert_a_bag_before_reading_it(
    command: list[str], recordings: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    var = tmp_path / "var"
    code = main(["--data-dir", str(var), *command, str(recordings["ros1"])])
    # No model is trained here, so both stop there; the bag was converted first, into the cache.
    assert code == 2 and "no promoted world model" in capsys.readouterr().err
    key = file_sha256(recordings["ros1"])
    assert set(_cache(var)) == {key, f"{key}/drive.mcap"}
