"""Issue 20, item 2: a drive whose clouds carry per-point times that are no sweep (spanning 1000 s or more in any
unit, NaN, infinite, a point fired 1e12 before the rest) is refused by ``pwm ingest`` as a user runs it: exit code
2, one error line on stderr and no traceback or Python warning, nothing stored in the replay buffer.

The drives are the simulator's rolling-shutter drives (float32 ``t`` in seconds since the sweep start), read back
and re-written with the official ROS 2 reader and writer with only the ``t`` values (and, for one case, the
field's type) changed, so every other byte of the log is one the simulator wrote.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap_ros2.reader import read_ros2_messages
from mcap_ros2.writer import Writer
from numpy.typing import NDArray

from perception.grid import GridSpec
from perception.ingest import IngestConfig, ingest_log
from perception.pointfields import ROS_TYPES, sweep_times_s
from replay.buffer import ReplayBuffer
from service.settings import load_settings
from sim.log import POINTS_TOPIC, SimConfig, simulate_log
from tests.service.conftest import PWM

CONFIG = IngestConfig(grid=GridSpec(64, 48.0), odometry="log", past_m=5.0, future_m=5.0, stride_m=2.0)
ROS_CODES = {dtype: code for code, dtype in ROS_TYPES.items()}
LOG_RECORD = re.compile(r"^\d\d:\d\d:\d\d (INFO|WARNING|ERROR) +(.*)$")  # service.logging_setup's format
Times = Callable[[NDArray[np.float32]], NDArray[Any]]


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rolling") / "drive.mcap"
    simulate_log(path, SimConfig(seed=2, duration_s=2.0, beams=16, columns=360, rolling_shutter=True))
    return path


def _plain(value: Any) -> Any:
    """A decoded ROS 2 message as the dicts and lists the writer encodes."""
    if hasattr(type(value), "__slots__"):
        return {name: _plain(getattr(value, name)) for name in type(value).__slots__}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


def _retimed(cloud: dict[str, Any], times: Times) -> dict[str, Any]:
    """``cloud`` with its ``t`` field replaced by ``times(t)`` (the field's type becomes the result's)."""
    fields = cloud["fields"]
    layout = {f["name"]: (ROS_TYPES[f["datatype"]].newbyteorder("<"), f["offset"]) for f in fields}
    stored = np.dtype({"names": list(layout), "formats": [d for d, _ in layout.values()],
                       "offsets": [o for _, o in layout.values()], "itemsize": cloud["point_step"]})  # fmt: skip
    points = np.frombuffer(cloud["data"], dtype=stored, count=cloud["width"] * cloud["height"])
    new_t = np.asarray(times(points["t"].astype(np.float32)))
    names = [n for n in layout if n != "t"]
    offset = cloud["point_step"] - stored["t"].itemsize  # the simulator appends t last
    out_dtype = np.dtype({"names": [*names, "t"], "formats": [*(layout[n][0] for n in names), new_t.dtype],
                          "offsets": [*(layout[n][1] for n in names), offset],
                          "itemsize": offset + new_t.dtype.itemsize})  # fmt: skip
    out = np.zeros(len(points), dtype=out_dtype)
    for name in names:
        out[name] = points[name]
    out["t"] = new_t
    t_field = {"name": "t", "offset": offset, "datatype": ROS_CODES[new_t.dtype], "count": 1}
    return {
        **cloud,
        "fields": [f for f in fields if f["name"] != "t"] + [t_field],
        "point_step": out_dtype.itemsize,
        "row_step": out_dtype.itemsize * cloud["width"],
        "data": out.tobytes(),
    }


def rewrite_times(source: Path, target: Path, times: Times) -> Path:
    """``source`` message by message into ``target``, the clouds' per-point times replaced by ``times(t)``."""
    with target.open("wb") as stream:
        writer = Writer(stream)
        schemas: dict[str, Any] = {}
        for item in read_ros2_messages(str(source)):
            name = item.schema.name
            if name not in schemas:
                schemas[name] = writer.register_msgdef(name, item.schema.data.decode())
            message = _plain(item.ros_msg)
            if item.channel.topic == POINTS_TOPIC:
                message = _retimed(message, times)
            writer.write_message(
                item.channel.topic,
                schemas[name],
                message,
                log_time=item.log_time_ns,
                publish_time=item.publish_time_ns,
                sequence=item.sequence_count,
            )
        writer.finish()
    return target


def _spanning(t: NDArray[np.float32]) -> NDArray[np.float32]:
    out = t.copy()
    out[-1] = t.min() + 1e12  # one point 1e12 after the first, as stored: 1000 s even read as nanoseconds
    return out


def _nan(t: NDArray[np.float32]) -> NDArray[np.float32]:
    out = t.copy()
    out[::7] = np.nan
    return out


def _inf(t: NDArray[np.float32]) -> NDArray[np.float32]:
    out = t.copy()
    out[-1] = np.inf
    return out


def _fired_before(t: NDArray[np.float32]) -> NDArray[np.float32]:
    out = t.copy()
    out[0] = -1e12  # a negative duration of 1e12 before the sweep's other points
    return out


def _float64_extremes(t: NDArray[np.float32]) -> NDArray[np.float64]:
    out = t.astype(np.float64)
    out[0], out[-1] = -np.finfo(np.float64).max, np.finfo(np.float64).max  # their difference overflows float64
    return out


ABSURD: dict[str, tuple[Times, str]] = {
    "spanning 1e12": (_spanning, "spans 1e+12 (as stored)"),
    "NaN": (_nan, "holds NaN or infinite values"),
    "infinite": (_inf, "holds NaN or infinite values"),
    "fired 1e12 before": (_fired_before, "spans 1e+12 (as stored)"),
    "float64 extremes": (_float64_extremes, "spans inf (as stored)"),
}


def test_the_rewritten_drive_is_the_simulators_and_ingests_with_its_times(drive: Path, tmp_path: Path) -> None:
    """The control: re-written with its own times, the drive loses no frame, and each sweep's times are the
    simulator's 0.1 s sweep."""
    copy = rewrite_times(drive, tmp_path / "copy.mcap", lambda t: t)
    run = ingest_log(copy, CONFIG)
    list(run)
    assert run.report.frames_read == 20 and run.report.frames_skipped == {} and run.report.status != "refused"
    (item,) = [m for m in read_ros2_messages(str(copy), topics=[POINTS_TOPIC]) if m.sequence_count == 3]
    cloud = _plain(item.ros_msg)
    assert [f["name"] for f in cloud["fields"]][-1] == "t" and cloud["point_step"] == 24
    times = np.frombuffer(cloud["data"], np.float32).reshape(-1, 6)[:, 5]
    decoded = sweep_times_s(times, "t")
    assert decoded is not None and 0.09 < decoded.max() <= 0.1 and decoded.min() == 0.0


@pytest.mark.parametrize("case", list(ABSURD))
def test_pwm_ingest_refuses_absurd_per_point_times_and_stores_nothing(
    case: str, drive: Path, tmp_path: Path, data_dir: Path
) -> None:
    times, reason = ABSURD[case]
    log = rewrite_times(drive, tmp_path / "absurd.mcap", times)
    config = data_dir / "pwm.yaml"
    perception = {"poses": "log", "grid_size": 64, "past_m": 5.0, "future_m": 5.0, "stride_m": 2.0}
    config.write_text(json.dumps({"data_dir": str(data_dir), "perception": perception}))
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [str(PWM), "--config", str(config), "ingest", str(log)], env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 2 and done.stdout == ""
    lines = done.stderr.splitlines()
    assert "Traceback" not in done.stderr and "Warning:" not in done.stderr
    (error,) = [line for line in lines if line.startswith("pwm ingest: error:")]
    assert error.startswith("pwm ingest: error: absurd.mcap refused: no valid point cloud in 20 frames (skipped: ")
    assert f"invalid_point_cloud 20); last invalid_point_cloud: per-point time field 't' {reason}" in error
    # Everything else on stderr is pwm's log (settings' level INFO): records of the migration and the log's
    # registration, and one warning per skipped cloud naming the same reason; no record of ERROR level.
    records = [LOG_RECORD.match(line) for line in lines if line != error]
    assert all(records), lines
    warnings = [m.group(2) for m in records if m and m.group(1) == "WARNING"]
    assert len(warnings) == 20 and {m.group(1) for m in records if m} == {"INFO", "WARNING"}
    assert all(w.startswith("perception.reader: absurd.mcap: skipping a message on /lidar/points") for w in warnings)
    assert all(reason in w for w in warnings)
    with ReplayBuffer(load_settings(config).resolved_database_url, data_dir / "blobs") as buffer:
        assert buffer.ids() == []
        (record,) = buffer.logs()  # the refusal is recorded, with its reason, and no sample
        assert record.status == "refused" and record.info["stored"] == 0 and record.info["samples"] == 0
    assert [p for p in (data_dir / "blobs").rglob("*") if p.is_file()] == []


@pytest.mark.parametrize(
    ("values", "spread"),
    [
        (np.array([0, 2**64 - 1], dtype=np.uint64), 2.0**64 - 1),  # the all-ones sentinel beside a real time
        (np.array([5, 2**63 + 100], dtype=np.uint64), 2.0**63 + 95),
        (np.array([-(2**63), 2**63 - 1], dtype=np.int64), 2.0**64 - 1),
    ],
)
def test_64_bit_integer_times_spanning_more_than_int64_are_refused_not_wrapped(
    values: NDArray[Any], spread: float
) -> None:
    """Direct callers may pass 64-bit integer times (no PointField type has them): a spread beyond int64 must not
    wrap round to a small or negative one and pass for a sweep, or for no times at all."""
    from perception.errors import InvalidPointCloudError

    with pytest.raises(InvalidPointCloudError, match=re.escape(f"spans {spread:g} (as stored)")):
        sweep_times_s(values, "t")
    # Integer times close together still subtract exactly, however large they are.
    near = np.array([2**64 - 1, 2**64 - 1 - 100_000_000], dtype=np.uint64)
    np.testing.assert_allclose(sweep_times_s(near, "t"), [0.1, 0.0])  # type: ignore[arg-type]
