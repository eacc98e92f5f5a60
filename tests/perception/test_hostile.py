"""Every bad input of issue 3 opened through ``open_log``: the typed error, nothing half-read, memory bounded."""

from __future__ import annotations

import os
import resource
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType
from mcap.writer import Writer as RawWriter
from mcap_protobuf.writer import Writer as ProtobufWriter

from perception.errors import (
    DecompressionBombError,
    InvalidLogError,
    InvalidPointCloudError,
    NoPointCloudTopicError,
    PerceptionError,
)
from perception.reader import open_log
from perception.rosmsg import pointcloud2_message
from tests.perception.mcap_fixtures import (
    T0_NS,
    cloud_columns,
    declared_bomb_bytes,
    foxglove_cloud,
    lying_chunk_bytes,
    ratio_bomb_bytes,
    straight_poses,
    truncate_file,
    write_log_without_clouds,
    write_pointcloud2_log,
)


def _read_all(path: Path, **kwargs: object) -> list[object]:
    with open_log(path, **kwargs) as reader:  # type: ignore[arg-type]
        return list(reader)


def test_empty_file(tmp_path: Path) -> None:
    path = tmp_path / "empty.mcap"
    path.write_bytes(b"")
    with pytest.raises(InvalidLogError, match="empty file"):
        open_log(path)


def test_random_bytes(tmp_path: Path) -> None:
    path = tmp_path / "noise.mcap"
    path.write_bytes(np.random.default_rng(0).bytes(10_000))
    with pytest.raises(InvalidLogError, match="not an MCAP file"):
        open_log(path)


def test_text_file_named_mcap(tmp_path: Path) -> None:
    path = tmp_path / "notes.mcap"
    path.write_text("these are my notes, not a drive log\n" * 50)
    with pytest.raises(InvalidLogError, match="bad magic"):
        open_log(path)


def test_magic_followed_by_garbage(tmp_path: Path) -> None:
    path = tmp_path / "garbage.mcap"
    path.write_bytes(b"\x89MCAP0\r\n" + np.random.default_rng(1).bytes(4096))
    with pytest.raises(InvalidLogError):
        open_log(path)


def test_directory_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        open_log(tmp_path / "absent.mcap")
    with pytest.raises(IsADirectoryError):
        open_log(tmp_path)


def test_truncated_log_yields_readable_frames_then_partial(tmp_path: Path) -> None:
    clouds = [cloud_columns(3000, seed) for seed in range(20)]
    path = write_pointcloud2_log(tmp_path / "cut.mcap", clouds, chunk_size=16_000)
    truncate_file(path, 0.55)
    with open_log(path) as reader:
        frames = list(reader)
        assert reader.truncated
        assert reader.status == "partial"
        assert reader.error is not None and "truncated" in reader.error
    # Frames up to the damage, each one intact and in order.
    assert 7 <= len(frames) < 20
    for frame, cloud in zip(frames, clouds, strict=False):
        np.testing.assert_array_equal(frame.points[:, 0], cloud["x"])
        np.testing.assert_array_equal(frame.labels, cloud["label"] & 0xFFFF)


def test_truncated_inside_first_chunk_yields_nothing_but_is_partial(tmp_path: Path) -> None:
    path = write_pointcloud2_log(tmp_path / "cut.mcap", [cloud_columns(50_000, 0)])
    truncate_file(path, 0.5)
    # The only chunk (and the channel records inside it) is cut: no topic can be known.
    with pytest.raises(NoPointCloudTopicError, match="truncated"):
        open_log(path)


def test_corrupt_chunk_is_skipped_and_reported(tmp_path: Path) -> None:
    clouds = [cloud_columns(3000, seed) for seed in range(10)]
    path = write_pointcloud2_log(tmp_path / "bad.mcap", clouds, chunk_size=16_000)
    data = bytearray(path.read_bytes())
    # Flip bytes deep inside the file (inside some chunk's compressed payload).
    middle = len(data) // 2
    data[middle : middle + 64] = bytes(64)
    path.write_bytes(bytes(data))
    with open_log(path) as reader:
        frames = list(reader)
        assert reader.status == "partial"
        assert reader.error is not None
    assert 0 < len(frames) < 10


def test_declared_bomb_refused_before_decompressing(tmp_path: Path) -> None:
    path = tmp_path / "bomb.mcap"
    path.write_bytes(declared_bomb_bytes(2**40))
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(DecompressionBombError, match="over the cap"):
        open_log(path)
    # Nothing near 1 TiB (or even 100 MiB) was allocated.
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 100 * 1024


def test_ratio_bomb_refused_before_decompressing(tmp_path: Path) -> None:
    path = tmp_path / "ratio.mcap"
    path.write_bytes(ratio_bomb_bytes(64 * 2**20))
    assert path.stat().st_size < 64 * 1024  # a few KB claiming 64 MiB: far beyond 1000:1
    with pytest.raises(DecompressionBombError, match="ratio"):
        open_log(path)


def test_bomb_cap_is_configurable(tmp_path: Path) -> None:
    path = tmp_path / "big.mcap"
    path.write_bytes(declared_bomb_bytes(8 * 2**20))
    with pytest.raises(DecompressionBombError, match="cap of 4194304"):
        open_log(path, max_chunk_bytes=4 * 2**20, max_ratio=1e9)


def test_chunk_lying_about_its_size_is_refused_while_inflating(tmp_path: Path) -> None:
    path = tmp_path / "liar.mcap"
    path.write_bytes(lying_chunk_bytes(real=1 << 20, declared=4096))
    with pytest.raises(DecompressionBombError, match="beyond its declared"):
        open_log(path)


def test_valid_log_without_point_clouds_lists_topics(tmp_path: Path) -> None:
    path = write_log_without_clouds(tmp_path / "diag.mcap")
    with pytest.raises(NoPointCloudTopicError) as info:
        open_log(path)
    assert "/diagnostics" in str(info.value)
    assert "/odom/ground_truth" in str(info.value)


def _bad_message(**changes: object) -> dict[str, object]:
    message = pointcloud2_message(cloud_columns(100, 0), T0_NS)
    message.update(changes)
    return message


def test_data_length_disagrees_with_width_times_point_step(tmp_path: Path) -> None:
    message = _bad_message()
    message["width"] = 150  # declares more points than the data holds
    message["row_step"] = 150 * int(message["point_step"])  # type: ignore[call-overload]
    path = write_pointcloud2_log(tmp_path / "len.mcap", [message])
    with pytest.raises(InvalidPointCloudError, match="data holds"):
        _read_all(path)


def test_cloud_without_xyz(tmp_path: Path) -> None:
    columns = cloud_columns(100, 0)
    no_z = {key: value for key, value in columns.items() if key != "z"}
    path = write_pointcloud2_log(tmp_path / "noz.mcap", [no_z])
    with pytest.raises(InvalidPointCloudError, match="no z field"):
        _read_all(path)


def test_point_step_smaller_than_its_fields(tmp_path: Path) -> None:
    message = _bad_message()
    data = bytes(message["data"])  # type: ignore[call-overload]
    message.update(point_step=8, row_step=8 * 200, width=200, data=data[: 8 * 200])
    path = write_pointcloud2_log(tmp_path / "step.mcap", [message])
    with pytest.raises(InvalidPointCloudError, match="smaller than its fields"):
        _read_all(path)


def test_unknown_field_datatype(tmp_path: Path) -> None:
    message = _bad_message()
    fields = [dict(f) for f in message["fields"]]  # type: ignore[attr-defined]
    fields[0]["datatype"] = 42
    message["fields"] = fields
    path = write_pointcloud2_log(tmp_path / "type.mcap", [message])
    with pytest.raises(InvalidPointCloudError, match="unknown datatype code 42"):
        _read_all(path)


def test_invalid_frames_can_be_skipped_and_counted(tmp_path: Path) -> None:
    good = [cloud_columns(100, seed) for seed in range(3)]
    bad = _bad_message(width=999)
    path = write_pointcloud2_log(tmp_path / "mixed.mcap", [good[0], bad, good[1], bad, good[2]])
    with open_log(path, skip_invalid_frames=True) as reader:
        frames = list(reader)
        assert reader.frames_skipped == {"invalid_point_cloud": 2}
        assert "smaller than width x point_step" in reader.skip_details["invalid_point_cloud"]
    assert len(frames) == 3
    np.testing.assert_array_equal(frames[2].points[:, 1], good[2]["y"])


def test_nan_inf_and_absurd_coordinates_dropped_and_counted(tmp_path: Path) -> None:
    columns = cloud_columns(1000, 3)
    columns["x"][:10] = np.nan
    columns["y"][10:15] = np.inf
    columns["z"][15:17] = -np.inf
    columns["x"][17:20] = 1e30
    path = write_pointcloud2_log(tmp_path / "nan.mcap", [columns])
    with open_log(path) as reader:
        (frame,) = list(reader)
        assert reader.dropped_points == 20
    assert frame.dropped_points == 20
    assert frame.points.shape == (980, 3)
    assert np.isfinite(frame.points).all()
    np.testing.assert_array_equal(frame.points[:, 0], columns["x"][20:])
    assert frame.intensity is not None and frame.intensity.shape == (980,)
    assert frame.labels is not None and frame.labels.shape == (980,)
    np.testing.assert_array_equal(frame.labels, columns["label"][20:] & 0xFFFF)


def test_one_point_and_empty_frames(tmp_path: Path) -> None:
    one = cloud_columns(1, 4)
    empty = cloud_columns(0, 5)
    path = write_pointcloud2_log(tmp_path / "tiny.mcap", [one, empty, one])
    with open_log(path) as reader:
        frames = list(reader)
        assert reader.status == "ok"
    assert [f.points.shape for f in frames] == [(1, 3), (0, 3), (1, 3)]
    assert frames[0].points[0, 0] == pytest.approx(float(one["x"][0]))


def test_all_errors_are_perception_errors() -> None:
    for error in (InvalidLogError, DecompressionBombError, NoPointCloudTopicError, InvalidPointCloudError):
        assert issubclass(error, PerceptionError)


def test_reader_closes_its_file_on_error(tmp_path: Path) -> None:
    path = tmp_path / "bomb.mcap"
    path.write_bytes(declared_bomb_bytes())
    fd_dir = Path(f"/proc/{os.getpid()}/fd")
    before = len(list(fd_dir.iterdir()))
    for _ in range(5):
        with pytest.raises(DecompressionBombError):
            open_log(path)
    assert len(list(fd_dir.iterdir())) == before


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
def test_mutated_logs_raise_only_typed_errors(
    tmp_path: Path, compression: CompressionType, capfd: pytest.CaptureFixture[str]
) -> None:
    """Random byte flips, overwritten spans and cuts of a valid log: every outcome is frames or a PerceptionError."""
    clouds = [cloud_columns(150, seed) for seed in range(5)]
    base = write_pointcloud2_log(
        tmp_path / "base.mcap", clouds, poses=straight_poses(5), chunk_size=2500, compression=compression
    ).read_bytes()
    rng = np.random.default_rng(7)
    outcomes = {"frames": 0, "typed_error": 0}
    path = tmp_path / "mutant.mcap"
    for trial in range(120):
        data = bytearray(base)
        if trial % 3 == 0:
            for _ in range(int(rng.integers(1, 6))):
                data[int(rng.integers(0, len(data)))] = int(rng.integers(0, 256))
        elif trial % 3 == 1:
            start = int(rng.integers(8, len(data) - 16))
            data[start : start + 16] = rng.bytes(16)
        else:
            del data[int(rng.integers(0, len(data))) :]
        path.write_bytes(bytes(data))
        try:
            with open_log(path, skip_invalid_frames=bool(trial % 2)) as reader:
                frames = list(reader)
            assert all(np.isfinite(f.points).all() for f in frames)
            outcomes["frames"] += 1
        except PerceptionError:
            outcomes["typed_error"] += 1
    capfd.readouterr()  # the ROS message-definition parser prints what it cannot parse
    assert outcomes["frames"] > 10 and outcomes["typed_error"] > 10


def test_undecodable_cdr_messages(tmp_path: Path) -> None:
    """A cloud message and a pose message whose CDR bytes are cut: the cloud is an error (or skipped and
    counted), the pose is ignored and counted; the good frames around them are read."""
    source = write_pointcloud2_log(
        tmp_path / "good.mcap", [cloud_columns(20, s) for s in range(3)], poses=straight_poses(3)
    )
    out = tmp_path / "cut_messages.mcap"
    with source.open("rb") as stream, out.open("wb") as sink:
        writer = RawWriter(sink)
        writer.start(profile="ros2", library="pwm-tests")
        ids: dict[int, int] = {}
        for index, (schema, channel, message) in enumerate(make_reader(stream).iter_messages()):
            if channel.id not in ids:
                assert schema is not None
                schema_id = writer.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, schema_id)
            data = message.data[:12] if index in (2, 5) else message.data  # 2: second cloud, 5: third pose
            writer.add_message(ids[channel.id], message.log_time, data, message.publish_time)
        writer.finish()
    with pytest.raises(InvalidPointCloudError, match="cannot be decoded"):
        _read_all(out)
    with open_log(out, skip_invalid_frames=True) as reader:
        frames = list(reader)
        assert reader.frames_skipped == {"undecodable_message": 1}
        assert reader.bad_pose_messages == 1
    assert len(frames) == 2
    assert frames[0].gt_pose is not None and frames[0].gt_pose[0, 3] == 0.0


@pytest.mark.parametrize(
    ("stride", "problem"),
    [
        (7, "not a multiple of point_stride 7"),  # 10 points of 20 bytes are not a whole number of 7-byte points
        (8, "smaller than its fields"),  # 200 bytes hold 25 points of 8 bytes, but z at offset 8 is outside them
    ],
)
def test_foxglove_cloud_with_bad_stride(tmp_path: Path, stride: int, problem: str) -> None:
    path = tmp_path / "fox.mcap"
    message = foxglove_cloud(cloud_columns(10, 0), T0_NS)
    message.point_stride = stride
    with path.open("wb") as stream:
        writer = ProtobufWriter(stream)
        writer.write_message("/velodyne", message, log_time=T0_NS)
        writer.finish()
    with pytest.raises(InvalidPointCloudError, match=problem):
        _read_all(path)
