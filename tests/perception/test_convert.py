"""Converters: KITTI .bin (+ SemanticKITTI .label) and PCD folders into ROS 2 MCAP logs, through the library and
``pwm convert``; read back with the real reader. The real HDL-64 scans are converted when present."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from cli import main
from perception.convert import convert_folder, read_pcd
from perception.errors import ConversionError
from perception.reader import open_log
from tests.perception.mcap_fixtures import cloud_columns
from tests.perception.test_decompress import lzf_compress


def _write_kitti(folder: Path, n_scans: int, labels: Path | None = None) -> list[dict[str, NDArray[Any]]]:
    folder.mkdir(parents=True, exist_ok=True)
    clouds = []
    for i in range(n_scans):
        cloud = cloud_columns(200 + 10 * i, i)
        raw = np.stack([cloud["x"], cloud["y"], cloud["z"], cloud["intensity"]], axis=1).astype("<f4")
        raw.tofile(folder / f"{i:06d}.bin")
        if labels is not None:
            labels.mkdir(parents=True, exist_ok=True)
            cloud["label"].astype("<u4").tofile(labels / f"{i:06d}.label")
        clouds.append(cloud)
    return clouds


def _pcd_header(n: int, data: str, fields: str = "x y z intensity label", sizes: str = "4 4 4 4 4",
                types: str = "F F F F U", counts: str = "1 1 1 1 1") -> bytes:  # fmt: skip
    return (
        f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\nSIZE {sizes}\nTYPE {types}\n"
        f"COUNT {counts}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    ).encode()


def _pcd_record(cloud: dict[str, NDArray[Any]]) -> NDArray[Any]:
    record = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("label", "<u4")])
    packed = np.empty(len(cloud["x"]), dtype=record)
    for name in record.names or ():
        packed[name] = cloud[name]
    return packed


def test_kitti_bin_with_labels_round_trip(tmp_path: Path) -> None:
    clouds = _write_kitti(tmp_path / "velodyne", 4, labels=tmp_path / "labels")
    out = tmp_path / "seq.mcap"
    seen: list[tuple[int, int]] = []
    report = convert_folder(
        tmp_path / "velodyne", out, "kitti-bin", labels_dir=tmp_path / "labels", hz=5,
        on_progress=lambda done, total: seen.append((done, total)),
    )  # fmt: skip
    assert report.frames == 4 and report.labels
    assert report.points == sum(len(c["x"]) for c in clouds)
    assert seen == [(1, 4), (2, 4), (3, 4), (4, 4)]
    with open_log(out) as reader:
        frames = list(reader)
        assert reader.status == "ok"
    assert [f.timestamp_ns for f in frames] == [0, 200_000_000, 400_000_000, 600_000_000]
    for frame, cloud in zip(frames, clouds, strict=True):
        np.testing.assert_array_equal(frame.points[:, 1], cloud["y"])
        np.testing.assert_array_equal(frame.intensity, cloud["intensity"])
        np.testing.assert_array_equal(frame.labels, cloud["label"] & 0xFFFF)


def test_scans_are_ordered_numerically(tmp_path: Path) -> None:
    folder = tmp_path / "scans"
    folder.mkdir()
    for i in (10, 2, 1):
        np.full((i, 4), i, dtype="<f4").tofile(folder / f"scan{i}.bin")
    out = tmp_path / "o.mcap"
    convert_folder(folder, out, "kitti-bin")
    with open_log(out) as reader:
        assert [len(f.points) for f in reader] == [1, 2, 10]


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_pcd_formats(tmp_path: Path, data: str) -> None:
    cloud = cloud_columns(300, 11)
    packed = _pcd_record(cloud)
    path = tmp_path / "scan.pcd"
    if data == "ascii":
        # repr of a float32 widened to float64 is exact, so the ascii values round-trip bit for bit.
        rows = "\n".join(" ".join(repr(value) for value in row) for row in packed.tolist())
        path.write_bytes(_pcd_header(300, data) + rows.encode() + b"\n")
    elif data == "binary":
        path.write_bytes(_pcd_header(300, data) + packed.tobytes() + bytes(4000))  # trailing padding ignored
    else:
        column_major = b"".join(packed[name].tobytes() for name in packed.dtype.names or ())
        body = lzf_compress(column_major)
        sizes = np.array([len(body), len(column_major)], dtype="<u4").tobytes()
        path.write_bytes(_pcd_header(300, data) + sizes + body)
    columns = read_pcd(path)
    np.testing.assert_allclose(columns["x"], cloud["x"], rtol=1e-6)
    np.testing.assert_allclose(columns["intensity"], cloud["intensity"], rtol=1e-6)
    np.testing.assert_array_equal(columns["label"], cloud["label"])


def test_pcd_multi_count_and_padding_fields(tmp_path: Path) -> None:
    record = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("_", "u1", (4,)), ("normal", "<f4", (3,))])
    packed = np.zeros(5, dtype=record)
    packed["x"] = np.arange(5)
    packed["normal"] = 7.0
    header = _pcd_header(5, "binary", "x y z _ normal", "4 4 4 1 4", "F F F U F", "1 1 1 4 3")
    path = tmp_path / "n.pcd"
    path.write_bytes(header + packed.tobytes())
    columns = read_pcd(path)
    np.testing.assert_array_equal(columns["x"], np.arange(5))
    assert set(columns) == {"x", "y", "z"}


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b"hello\nworld\n", "no DATA line"),
        (b"\x89\xff\x00binary junk DATA\n", "not a PCD file"),
        (_pcd_header(10, "binary") + bytes(30), "data bytes"),
        (_pcd_header(10, "binary_compressed") + bytes(4), "no size header"),
        (_pcd_header(2, "ascii") + b"1 2 3 4 5\n", "ascii values"),
        (_pcd_header(1, "ascii") + b"1 2 three 4 5\n", "non-number"),
        (_pcd_header(1, "lzma"), "unsupported PCD DATA"),
        (_pcd_header(1, "ascii", "a b c", "4 4 4", "F F F", "1 1 1") + b"1 2 3\n", "no x/y/z"),
        (_pcd_header(1, "ascii", "x y z", "4 4 4", "F F X", "1 1 1") + b"1 2 3\n", "unsupported TYPE"),
        (_pcd_header(1, "ascii", "x y z", "4 4", "F F F", "1 1 1") + b"1 2 3\n", "disagree"),
    ],
)
def test_bad_pcd_files(tmp_path: Path, content: bytes, match: str) -> None:
    path = tmp_path / "bad.pcd"
    path.write_bytes(content)
    with pytest.raises(ConversionError, match=match):
        read_pcd(path)


def test_binary_compressed_lying_about_its_size(tmp_path: Path) -> None:
    header = _pcd_header(10, "binary_compressed")
    path = tmp_path / "lie.pcd"
    path.write_bytes(header + np.array([10, 2**31], dtype="<u4").tobytes() + bytes(10))
    with pytest.raises(ConversionError, match="declares 2147483648 bytes"):
        read_pcd(path)
    # The right size, but from 10 bytes: no LZF stream expands 20000:1.
    header = _pcd_header(10_000, "binary_compressed")
    path.write_bytes(header + np.array([10, 10_000 * 20], dtype="<u4").tobytes() + bytes(10))
    with pytest.raises(ConversionError, match="impossible for LZF"):
        read_pcd(path)
    huge = _pcd_header(9_000_000, "binary", "x y z a b c d e f g h i j k l m", " ".join(["8"] * 16),
                       " ".join(["F"] * 16), " ".join(["1"] * 16))  # fmt: skip
    path.write_bytes(huge)
    with pytest.raises(ConversionError, match="bytes of points"):
        read_pcd(path)


def test_conversion_errors_leave_nothing_behind(tmp_path: Path) -> None:
    folder = tmp_path / "velodyne"
    _write_kitti(folder, 3, labels=tmp_path / "labels")
    out = tmp_path / "out" / "seq.mcap"
    # A scan whose size is not whole points, third in order: the first two were already written to the log.
    (folder / "000002.bin").write_bytes(bytes(18))
    with pytest.raises(ConversionError, match="16-byte"):
        convert_folder(folder, out, "kitti-bin")
    assert not out.exists()
    assert list(out.parent.iterdir()) == []
    (folder / "000002.bin").unlink()
    (tmp_path / "labels" / "000001.label").write_bytes(bytes(8))
    with pytest.raises(ConversionError, match="2 labels for a scan of 210 points"):
        convert_folder(folder, out, "kitti-bin", labels_dir=tmp_path / "labels")
    (tmp_path / "labels" / "000001.label").unlink()
    with pytest.raises(ConversionError, match="missing"):
        convert_folder(folder, out, "kitti-bin", labels_dir=tmp_path / "labels")
    assert list(out.parent.iterdir()) == []


def test_conversion_refuses_bad_arguments(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ConversionError, match="no .pcd files"):
        convert_folder(empty, tmp_path / "a.mcap", "pcd")
    with pytest.raises(ConversionError, match="not a folder"):
        convert_folder(tmp_path / "absent", tmp_path / "a.mcap", "pcd")
    _write_kitti(tmp_path / "v", 1)
    with pytest.raises(ConversionError, match="positive rate"):
        convert_folder(tmp_path / "v", tmp_path / "a.mcap", "kitti-bin", hz=0)
    with pytest.raises(ConversionError, match="label folder"):
        convert_folder(tmp_path / "v", tmp_path / "a.mcap", "kitti-bin", labels_dir=tmp_path / "nolabels")
    existing = tmp_path / "exists.mcap"
    existing.write_bytes(b"keep me")
    with pytest.raises(ConversionError, match="already exists"):
        convert_folder(tmp_path / "v", existing, "kitti-bin")
    assert existing.read_bytes() == b"keep me"
    convert_folder(tmp_path / "v", existing, "kitti-bin", overwrite=True)
    assert existing.read_bytes()[:8] == b"\x89MCAP0\r\n"


def test_cli_convert_json_and_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _write_kitti(tmp_path / "v", 2)
    out = tmp_path / "cli.mcap"
    args = ["--data-dir", str(tmp_path / "var"), "convert", str(tmp_path / "v"), "--format", "kitti-bin"]
    assert main([*args, "--out", str(out), "--hz", "20", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["frames"] == 2 and result["hz"] == 20 and result["labels"] is False
    assert result["out"] == str(out) and result["bytes"] == out.stat().st_size
    assert main([*args, "--out", str(out)]) == 2  # exists, no --force
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "already exists" in err[0]


def test_real_hdl64_scans_convert_and_read(tmp_path: Path, kitti_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "kitti22.mcap"
    code = main(["--data-dir", str(tmp_path / "var"), "convert", str(kitti_dir), "--format", "pcd",
                 "--out", str(out), "--json"])  # fmt: skip
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    assert result["frames"] == 22
    first = read_pcd(kitti_dir / "0000000000.pcd")
    with open_log(out) as reader:
        frames = list(reader)
        assert reader.status == "ok" and reader.expected_frames == 22
    assert len(frames) == 22
    assert all(110_000 <= len(f.points) <= 125_000 for f in frames)
    assert sum(len(f.points) + f.dropped_points for f in frames) == result["points"]
    np.testing.assert_array_equal(frames[0].points[:, 0], first["x"])
    assert frames[21].timestamp_ns == 2_100_000_000
    # A real HDL-64 on a car: ranges up to ~80 m, the road about 1.73 m below the sensor.
    ranges = np.linalg.norm(frames[0].points[:, :2], axis=1)
    assert 60 < ranges.max() < 130
    near = frames[0].points[(ranges > 5) & (ranges < 15)]
    assert -2.1 < float(np.percentile(near[:, 2], 20)) < -1.4
    assert frames[0].intensity is not None and 0 <= frames[0].intensity.min() and frames[0].intensity.max() <= 1.0
