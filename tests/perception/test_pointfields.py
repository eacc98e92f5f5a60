"""Field decoding through numpy structured dtypes: offsets, types, point_step, row_step, endianness, roles."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from perception.errors import InvalidPointCloudError
from perception.pointfields import (
    FOXGLOVE_TYPES,
    ROS_TYPES,
    DecodedCloud,
    FieldSpec,
    decode_packed,
    drop_bad_points,
    fields_from_codes,
)

F32 = np.dtype(np.float32)


def _xyz_fields(offset: int = 0) -> list[FieldSpec]:
    return [FieldSpec("x", offset, F32), FieldSpec("y", offset + 4, F32), FieldSpec("z", offset + 8, F32)]


def test_ros_and_foxglove_type_codes_differ() -> None:
    assert ROS_TYPES[1] == np.int8 and FOXGLOVE_TYPES[1] == np.uint8
    assert ROS_TYPES[5] == np.int32 and FOXGLOVE_TYPES[5] == np.uint32
    assert ROS_TYPES[7] == FOXGLOVE_TYPES[7] == np.float32
    raw = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("ring", 12, 4, 1)]
    assert fields_from_codes(raw, ROS_TYPES, "ros")[3].dtype == np.uint16
    assert fields_from_codes(raw, FOXGLOVE_TYPES, "fox")[3].dtype == np.int16
    raw[3] = ("ring", 12, 3, 1)
    assert fields_from_codes(raw, ROS_TYPES, "ros")[3].dtype == np.int16
    assert fields_from_codes(raw, FOXGLOVE_TYPES, "fox")[3].dtype == np.uint16


def test_offsets_padding_and_row_step() -> None:
    """Two rows of three 20-byte points (4 pad bytes, x after a 4-byte ring), rows padded to 64 bytes."""
    point_step, row_step, width, height = 20, 64, 3, 2
    data = bytearray(row_step * height)
    expected = []
    for r in range(height):
        for c in range(width):
            x, y, z, i = 10.0 * r + c, -1.0 * c, 0.5 * r, 0.1 * (r * width + c)
            struct.pack_into("<Hxxfffxxxx", data, r * row_step + c * point_step, 7, x, y, z)
            struct.pack_into("<e", data, r * row_step + c * point_step + 16, i)
            expected.append((x, y, z, i))
    fields = [FieldSpec("ring", 0, np.dtype(np.uint16)), *_xyz_fields(4), FieldSpec("intensity", 16, np.dtype("f2"))]
    cloud = decode_packed(bytes(data), fields, point_step, width, height, row_step)
    truth = np.array(expected)
    np.testing.assert_allclose(cloud.points, truth[:, :3])
    assert cloud.intensity is not None and cloud.intensity.dtype == np.float32
    np.testing.assert_allclose(cloud.intensity, truth[:, 3], atol=1e-3)


def test_big_endian_and_float64() -> None:
    values = np.array([(1.5, -2.25, 3.0), (4.0, 5.0, -6.5)])
    data = values.astype(">f8").tobytes()
    fields = [FieldSpec(a, 8 * k, np.dtype(np.float64)) for k, a in enumerate("xyz")]
    cloud = decode_packed(data, fields, 24, 2, big_endian=True)
    np.testing.assert_array_equal(cloud.points, values)
    little = decode_packed(data, fields, 24, 2, big_endian=False)
    assert not np.allclose(little.points, values)


def test_multi_count_field_uses_first_element_and_label_roles() -> None:
    record = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u1", (4,)), ("class", "<u4")])
    packed = np.zeros(4, dtype=record)
    packed["x"] = [1, 2, 3, 4]
    packed["class"] = [40 | (7 << 16), 44, 10 | (65535 << 16), 60]
    fields = [*_xyz_fields(), FieldSpec("rgb", 12, np.dtype(np.uint8), 4), FieldSpec("class", 16, np.dtype("u4"))]
    cloud = decode_packed(packed.tobytes(), fields, record.itemsize, 4)
    assert cloud.labels is not None
    np.testing.assert_array_equal(cloud.labels, [40, 44, 10, 60])
    np.testing.assert_array_equal(cloud.points[:, 0], [1, 2, 3, 4])
    assert cloud.intensity is None


def test_float_label_field_with_nan_reads_as_zero() -> None:
    record = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("semantic", "<f4")])
    packed = np.zeros(3, dtype=record)
    packed["semantic"] = [40.0, np.nan, 10.0]
    fields = [*_xyz_fields(), FieldSpec("semantic", 12, F32)]
    cloud = decode_packed(packed.tobytes(), fields, 16, 3)
    assert cloud.labels is not None
    np.testing.assert_array_equal(cloud.labels, [40, 0, 10])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"point_step": 8}, "smaller than its fields"),
        ({"point_step": 0}, "must be positive"),
        ({"width": 5}, "data holds"),
        ({"row_step": 10}, "row_step 10 is smaller"),
        ({"max_points": 2}, "more than the cap"),
        ({"height": -1}, "negative"),
    ],
)
def test_inconsistent_sizes_are_refused(kwargs: dict[str, int], match: str) -> None:
    args = {"point_step": 12, "width": 4, "height": 1, "row_step": None, "max_points": 1000}
    args.update(kwargs)
    with pytest.raises(InvalidPointCloudError, match=match):
        decode_packed(bytes(48), _xyz_fields(), **args)  # type: ignore[arg-type]


def test_bad_field_tables_are_refused() -> None:
    with pytest.raises(InvalidPointCloudError, match="no y/z field"):
        decode_packed(bytes(16), [FieldSpec("x", 0, F32)], 4, 4)
    with pytest.raises(InvalidPointCloudError, match="appears twice"):
        fields_from_codes([("x", 0, 7, 1), ("x", 4, 7, 1)], ROS_TYPES, "ros")
    with pytest.raises(InvalidPointCloudError, match="count 0"):
        fields_from_codes([("x", 0, 7, 0)], ROS_TYPES, "ros")
    with pytest.raises(InvalidPointCloudError, match="negative offset"):
        fields_from_codes([("x", -4, 7, 1)], ROS_TYPES, "ros")
    with pytest.raises(InvalidPointCloudError, match="unknown datatype code 0"):
        fields_from_codes([("x", 0, 0, 1)], FOXGLOVE_TYPES, "fox")


def test_drop_bad_points_keeps_columns_aligned() -> None:
    points = np.array([[1.0, 2.0, 3.0], [np.nan, 0, 0], [0, np.inf, 0], [2e4, 0, 0], [4.0, 5.0, 6.0]])
    cloud = DecodedCloud(
        points=points,
        intensity=np.arange(5, dtype=np.float32),
        labels=np.array([40, 44, 10, 60, 70]),
        times=np.linspace(0, 1, 5),
        stamp_ns=123,
    )
    kept, dropped = drop_bad_points(cloud, max_abs_coordinate_m=1e4)
    assert dropped == 3
    np.testing.assert_array_equal(kept.points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(kept.intensity, [0, 4])
    np.testing.assert_array_equal(kept.labels, [40, 70])
    np.testing.assert_array_equal(kept.times, [0, 1])
    assert kept.stamp_ns == 123
    same, none = drop_bad_points(kept, 1e4)
    assert none == 0 and same is kept
