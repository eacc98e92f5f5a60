"""Converting a folder of lidar scans into a ROS 2 MCAP drive log that ``pwm ingest`` reads.

Formats: ``kitti-bin`` (KITTI velodyne ``.bin``, float32 x/y/z/reflectance per point, with optional SemanticKITTI
``.label`` files, uint32 per point) and ``pcd`` (Point Cloud Library files: ``ascii``, ``binary`` and
``binary_compressed``). Each scan becomes one ``sensor_msgs/msg/PointCloud2`` on ``/lidar/points``, ``1/hz``
seconds apart, written with the official ``mcap_ros2`` writer. The log is written to a temporary file next to the
target and renamed into place at the end, so a failed conversion leaves nothing half-written behind.

Example::

    report = convert_folder(Path("sequences/00/velodyne"), Path("seq00.mcap"), "kitti-bin",
                            labels_dir=Path("sequences/00/labels"))
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np
from mcap_ros2.writer import Writer
from numpy.typing import NDArray
from pydantic import BaseModel

from durable.atomic import atomic_output
from perception.decompress import CorruptChunkError, lzf_decompress
from perception.errors import ConversionError
from perception.rosmsg import POINTCLOUD2, POINTCLOUD2_MSGDEF, pointcloud2_message

log = logging.getLogger(__name__)

ConvertFormat = Literal["kitti-bin", "pcd"]
FORMATS: tuple[ConvertFormat, ...] = ("kitti-bin", "pcd")
SUFFIXES: dict[ConvertFormat, str] = {"kitti-bin": ".bin", "pcd": ".pcd"}
DEFAULT_TOPIC = "/lidar/points"
# One scan is at most this many points (an HDL-64 sweep has ~120k; a corrupt header may claim billions).
MAX_POINTS_PER_SCAN = 10_000_000
_PCD_HEADER_MAX_BYTES = 64 * 1024
# A scan's decoded data is at most this large (10 M points of 16 float64 fields is 1.3 GB: no real sensor).
MAX_SCAN_BYTES = 1 << 30
_LZF_MAX_RATIO = 90
_PCD_TYPES = {("F", 4): np.float32, ("F", 8): np.float64, ("I", 1): np.int8, ("I", 2): np.int16,
              ("I", 4): np.int32, ("I", 8): np.int64, ("U", 1): np.uint8, ("U", 2): np.uint16,
              ("U", 4): np.uint32, ("U", 8): np.uint64}  # fmt: skip
_LABEL_NAMES = ("label", "semantic", "class")

Columns = dict[str, NDArray[Any]]


class ConvertReport(BaseModel):
    """What a conversion wrote."""

    out: str
    format: ConvertFormat
    frames: int
    points: int
    labels: bool
    topic: str
    hz: float
    bytes: int
    seconds: float


def check_output(out: Path, overwrite: bool) -> None:
    """Refuse an output path that is a folder, or an existing file unless ``overwrite``; create its folder."""
    if out.is_dir():
        raise ConversionError(f"{out} is a folder, not a log file")
    if out.exists() and not overwrite:
        raise ConversionError(f"{out} already exists (pass overwrite / --force to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)


def convert_folder(
    source_dir: Path,
    out: Path,
    fmt: ConvertFormat,
    labels_dir: Path | None = None,
    hz: float = 10.0,
    topic: str = DEFAULT_TOPIC,
    start_ns: int = 0,
    overwrite: bool = False,
    on_progress: Callable[[int, int], None] | None = None,
) -> ConvertReport:
    """Convert every scan of ``source_dir`` (sorted by name, numbers compared as numbers) into ``out``.

    Raises ``ConversionError`` for a missing folder, no scans, an unreadable scan, a label file that is missing or
    does not match its scan, or an existing ``out`` without ``overwrite``.
    """
    started = time.perf_counter()
    if fmt not in FORMATS:
        raise ConversionError(f"unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if not hz > 0 or not np.isfinite(hz):
        raise ConversionError(f"--hz must be a positive rate, got {hz}")
    scans = list_scans(source_dir, fmt)
    if labels_dir is not None and not labels_dir.is_dir():
        raise ConversionError(f"label folder {labels_dir} does not exist")
    check_output(out, overwrite)
    total_points = 0
    has_labels = False
    with atomic_output(out) as stream:
        writer = Writer(stream)
        schema = writer.register_msgdef(POINTCLOUD2, POINTCLOUD2_MSGDEF)
        for i, scan in enumerate(scans):
            columns = read_scan(scan, fmt)
            if labels_dir is not None:
                columns["label"] = read_semantic_labels(labels_dir / f"{scan.stem}.label", len(columns["x"]))
            has_labels = has_labels or "label" in columns
            t = start_ns + round(i * 1e9 / hz)
            message = pointcloud2_message(columns, t)
            writer.write_message(topic, schema, message, log_time=t, publish_time=t, sequence=i)
            total_points += len(columns["x"])
            if on_progress is not None:
                on_progress(i + 1, len(scans))
        writer.finish()
    report = ConvertReport(
        out=str(out),
        format=fmt,
        frames=len(scans),
        points=total_points,
        labels=has_labels,
        topic=topic,
        hz=hz,
        bytes=out.stat().st_size,
        seconds=round(time.perf_counter() - started, 3),
    )
    log.info("converted %d %s scans (%d points) into %s", report.frames, fmt, report.points, out)
    return report


def list_scans(source_dir: Path, fmt: ConvertFormat) -> list[Path]:
    """The scan files of a folder in frame order; ``ConversionError`` when there are none."""
    if not source_dir.is_dir():
        raise ConversionError(f"{source_dir} is not a folder")
    suffix = SUFFIXES[fmt]
    scans = sorted((p for p in source_dir.iterdir() if p.suffix.lower() == suffix and p.is_file()), key=_natural)
    if not scans:
        raise ConversionError(f"no {suffix} files in {source_dir} (format {fmt})")
    return scans


def read_scan(path: Path, fmt: ConvertFormat) -> Columns:
    """x, y, z (float32), intensity and label where the file has them, as equally long 1-D columns."""
    return read_kitti_bin(path) if fmt == "kitti-bin" else read_pcd(path)


def read_kitti_bin(path: Path) -> Columns:
    """A KITTI velodyne scan: float32 x, y, z, reflectance per point, little-endian, no header."""
    size = path.stat().st_size
    if size % 16:
        raise ConversionError(f"{path.name}: {size} bytes is not a whole number of 16-byte KITTI points")
    if size // 16 > MAX_POINTS_PER_SCAN:
        raise ConversionError(f"{path.name}: {size // 16} points, more than the cap of {MAX_POINTS_PER_SCAN}")
    raw = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    return {"x": raw[:, 0].copy(), "y": raw[:, 1].copy(), "z": raw[:, 2].copy(), "intensity": raw[:, 3].copy()}


def read_semantic_labels(path: Path, n_points: int) -> NDArray[np.uint32]:
    """A SemanticKITTI ``.label`` file: one uint32 per point (semantic id low 16 bits, instance id high 16)."""
    if not path.is_file():
        raise ConversionError(f"label file {path} is missing")
    size = path.stat().st_size
    if size != 4 * n_points:
        raise ConversionError(f"{path.name}: {size // 4} labels for a scan of {n_points} points")
    return np.fromfile(path, dtype="<u4")


# -- PCD ------------------------------------------------------------------------------------------------------------


class _PcdHeader(BaseModel):
    fields: list[str]
    sizes: list[int]
    types: list[str]
    counts: list[int]
    width: int
    height: int
    points: int
    data: Literal["ascii", "binary", "binary_compressed"]
    data_offset: int


def read_pcd(path: Path) -> Columns:
    """A PCD v0.5–0.7 file (``DATA ascii``, ``binary`` or ``binary_compressed``) as columns; a field with COUNT > 1
    contributes its first element; a ``rgb``-like or padding field ``_`` is skipped."""
    with path.open("rb") as stream:
        head = stream.read(_PCD_HEADER_MAX_BYTES)
        header = _parse_pcd_header(head, path.name)
        stream.seek(header.data_offset)
        body = stream.read()
    dtypes = [_pcd_dtype(header, k, path.name) for k in range(len(header.fields))]
    if header.data == "ascii":
        table = _pcd_ascii(body, header, path.name)
        columns = {name: table[:, k].astype(dtypes[k]) for name, k in _pcd_columns(header)}
    else:
        point_size = sum(s * c for s, c in zip(header.sizes, header.counts, strict=True))
        expected = point_size * header.points
        if expected > MAX_SCAN_BYTES:
            raise ConversionError(f"{path.name}: header describes {expected} bytes of points, over {MAX_SCAN_BYTES}")
        if header.data == "binary_compressed":
            body = _pcd_inflate(body, expected, path.name)
            columns = _pcd_column_major(body, header, dtypes)
        else:
            if len(body) < expected:
                raise ConversionError(f"{path.name}: {len(body)} data bytes, {header.points} points need {expected}")
            # Trailing bytes (some writers pad the file) are ignored.
            record = np.dtype(
                [(f"f{k}", dtypes[k].newbyteorder("<"), (header.counts[k],)) for k in range(len(header.fields))]
            )
            packed = np.frombuffer(body, dtype=record, count=header.points)
            columns = {name: packed[f"f{k}"][:, 0].astype(dtypes[k]) for name, k in _pcd_columns(header)}
    return _pcd_roles(columns, path.name)


def _parse_pcd_header(head: bytes, name: str) -> _PcdHeader:
    values: dict[str, list[str]] = {}
    offset = 0
    for raw_line in head.split(b"\n"):
        line_end = offset + len(raw_line) + 1
        try:
            line = raw_line.decode("ascii").strip()
        except UnicodeDecodeError as exc:
            raise ConversionError(f"{name}: not a PCD file (binary bytes in the header)") from exc
        offset = line_end
        if not line or line.startswith("#"):
            continue
        key, *rest = line.split()
        values[key.upper()] = rest
        if key.upper() == "DATA":
            break
    else:
        raise ConversionError(f"{name}: not a PCD file (no DATA line in the first {_PCD_HEADER_MAX_BYTES} bytes)")
    try:
        fields = values["FIELDS"]
        n = len(fields)
        sizes = [int(v) for v in values["SIZE"]]
        types = [v.upper() for v in values["TYPE"]]
        counts = [int(v) for v in values.get("COUNT", ["1"] * n)]
        width = int(values["WIDTH"][0])
        height = int(values.get("HEIGHT", ["1"])[0])
        points = int(values.get("POINTS", [str(width * height)])[0])
        data = values["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as exc:
        raise ConversionError(f"{name}: PCD header is incomplete or malformed ({exc})") from exc
    if not (len(sizes) == len(types) == len(counts) == n) or n == 0:
        raise ConversionError(f"{name}: PCD header FIELDS/SIZE/TYPE/COUNT disagree")
    if points != width * height or points < 0:
        raise ConversionError(f"{name}: POINTS {points} is not WIDTH x HEIGHT ({width} x {height})")
    if points > MAX_POINTS_PER_SCAN:
        raise ConversionError(f"{name}: {points} points, more than the cap of {MAX_POINTS_PER_SCAN}")
    if any(c < 1 for c in counts):
        raise ConversionError(f"{name}: PCD COUNT must be at least 1")
    if data not in ("ascii", "binary", "binary_compressed"):
        raise ConversionError(f"{name}: unsupported PCD DATA {data!r} (ascii, binary, binary_compressed)")
    return _PcdHeader(
        fields=fields, sizes=sizes, types=types, counts=counts, width=width, height=height, points=points,
        data=data, data_offset=offset,
    )  # fmt: skip


def _pcd_dtype(header: _PcdHeader, k: int, name: str) -> np.dtype[Any]:
    key = (header.types[k], header.sizes[k])
    if key not in _PCD_TYPES:
        raise ConversionError(f"{name}: field {header.fields[k]!r} has unsupported TYPE/SIZE {key}")
    return np.dtype(_PCD_TYPES[key])


def _pcd_columns(header: _PcdHeader) -> Iterator[tuple[str, int]]:
    """(name, field index) of the fields kept: padding fields named ``_`` are skipped."""
    for k, name in enumerate(header.fields):
        if name != "_":
            yield name, k


def _pcd_ascii(body: bytes, header: _PcdHeader, name: str) -> NDArray[np.float64]:
    """One row per point; only the first element of a multi-count field is kept (column positions shift)."""
    width = sum(header.counts)
    try:
        flat = np.array(body.split(), dtype=np.float64)
    except ValueError as exc:
        raise ConversionError(f"{name}: PCD ascii data holds a non-number") from exc
    if flat.size != width * header.points:
        raise ConversionError(f"{name}: {flat.size} ascii values, {header.points} points need {width * header.points}")
    table = flat.reshape(header.points, width)
    starts = np.concatenate([[0], np.cumsum(header.counts)[:-1]]).astype(int)
    return table[:, starts]


def _pcd_inflate(body: bytes, expected: int, name: str) -> bytes:
    if len(body) < 8:
        raise ConversionError(f"{name}: binary_compressed data has no size header")
    compressed, uncompressed = np.frombuffer(body[:8], dtype="<u4")
    if int(uncompressed) != expected:
        raise ConversionError(f"{name}: binary_compressed declares {uncompressed} bytes, the header needs {expected}")
    if int(compressed) > len(body) - 8:
        raise ConversionError(f"{name}: binary_compressed payload is cut short")
    # LZF cannot expand more than ~88:1 (a 3-byte reference copies at most 264 bytes): more is a lie or a bomb.
    if expected > _LZF_MAX_RATIO * int(compressed) + 64:
        raise ConversionError(
            f"{name}: binary_compressed claims {expected} bytes from {int(compressed)}; impossible for LZF, refused"
        )
    try:
        return lzf_decompress(body[8 : 8 + int(compressed)], expected, where=name)
    except CorruptChunkError as exc:
        raise ConversionError(str(exc)) from exc


def _pcd_column_major(body: bytes, header: _PcdHeader, dtypes: list[np.dtype[Any]]) -> Columns:
    """binary_compressed stores each field's values contiguously, field after field."""
    columns: Columns = {}
    start = 0
    for k, field_name in enumerate(header.fields):
        size = header.sizes[k] * header.counts[k] * header.points
        if field_name != "_":
            values = np.frombuffer(body, dtype=dtypes[k].newbyteorder("<"), count=header.points * header.counts[k],
                                   offset=start)  # fmt: skip
            columns[field_name] = values.reshape(header.points, header.counts[k])[:, 0].astype(dtypes[k])
        start += size
    return columns


def _pcd_roles(columns: Columns, name: str) -> Columns:
    """x/y/z as float32, intensity (float32) and label (uint32) under the names the reader recognises."""
    lowered = {key.lower(): key for key in columns}
    missing = [axis for axis in ("x", "y", "z") if axis not in lowered]
    if missing:
        raise ConversionError(f"{name}: PCD has no {'/'.join(missing)} field (fields: {sorted(columns)})")
    out: Columns = {axis: np.ascontiguousarray(columns[lowered[axis]], dtype=np.float32) for axis in ("x", "y", "z")}
    for candidate in ("intensity", "i", "reflectance", "reflectivity"):
        if candidate in lowered:
            out["intensity"] = np.ascontiguousarray(columns[lowered[candidate]], dtype=np.float32)
            break
    for candidate in _LABEL_NAMES:
        if candidate in lowered:
            out["label"] = np.ascontiguousarray(columns[lowered[candidate]]).astype(np.uint32)
            break
    return out


def _natural(path: Path) -> list[Any]:
    """Sort key comparing digit runs as numbers, so scan2 precedes scan10."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]
