"""``pwm predict``: a model's predictions along a simulated drive, written as an MCAP of Foxglove (protobuf) and
ROS 2 (CDR) messages, read back with the official ``mcap`` reader and its decoders, and placed against the
simulator's true road map."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory
from numpy.typing import NDArray

from cli import main
from service.predict_log import topic_names
from service.runtime import open_runtime
from sim.truth import WorldTruth, read_truth
from tests.service.test_evaluate_log import Service, _sim_log, trained  # noqa: F401  (the promoted tiny model fixture)

N, SHOW = 4, 2
LAYOUT = Path(__file__).resolve().parents[2] / "docs" / "foxglove-layout.json"


@dataclass
class Decoded:
    schemas: dict[str, str]  # topic -> schema name
    messages: dict[str, list[Any]]  # topic -> decoded messages in log order
    counts: dict[str, int]  # topic -> the summary's message count


def _read(path: Path) -> Decoded:
    with path.open("rb") as stream:
        reader = make_reader(
            stream, validate_crcs=True, decoder_factories=[ProtobufDecoderFactory(), Ros2DecoderFactory()]
        )
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        schemas = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
        counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
        messages: dict[str, list[Any]] = {topic: [] for topic in schemas}
        for _, channel, _, decoded in reader.iter_decoded_messages(log_time_order=True):
            messages[channel.topic].append(decoded)
    return Decoded(schemas, messages, counts)


def _yaw(q: Any) -> float:
    return float(2.0 * np.arctan2(q.z, q.w))


def _cell_world(x0: float, y0: float, yaw: float, cell: float, cols: NDArray[Any], rows: NDArray[Any]) -> Any:
    """World (x, y) of cell centres (column i along the grid's x, row j along its y), as both message types define
    them: origin pose, then (i + 0.5, j + 0.5) cells."""
    gx, gy = (cols + 0.5) * cell, (rows + 0.5) * cell
    c, s = np.cos(yaw), np.sin(yaw)
    return x0 + c * gx - s * gy, y0 + s * gx + c * gy


def _grid_fields(msg: Any) -> tuple[dict[str, NDArray[np.float32]], tuple[float, float, float, float]]:
    """A foxglove.Grid's fields as (rows, cols) arrays, and its (x0, y0, yaw, cell)."""
    assert msg.cell_size.x == msg.cell_size.y and msg.frame_id == "world"
    cols = msg.column_count
    rows = len(msg.data) // msg.row_stride
    raw = np.frombuffer(msg.data, np.uint8).reshape(rows, msg.row_stride)
    fields = {}
    for field in msg.fields:
        assert field.type == field.FLOAT32
        at = np.arange(cols) * msg.cell_stride + field.offset
        fields[field.name] = np.stack([raw[:, a : a + 4] for a in at], axis=1).copy().view("<f4")[..., 0]
    p = msg.pose.position
    return fields, (p.x, p.y, _yaw(msg.pose.orientation), msg.cell_size.x)


def _road_agreement(truth: WorldTruth, mask: NDArray[np.bool_], place: tuple[float, float, float, float]) -> float:
    rows, cols = np.nonzero(mask)
    wx, wy = _cell_world(*place, cols, rows)
    return float(truth.road_at(wx, wy).mean())


@pytest.fixture(scope="module")
def config_file(trained: Service) -> Path:  # noqa: F811
    """The promoted tiny model's config file, for ``pwm --config``."""
    return trained.config_file


@pytest.fixture(scope="module")
def predicted(
    config_file: Path,
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("predict")
    log = _sim_log(root / "drive.mcap", duration_s=7.0)
    out = root / "pred.mcap"
    args = ["--config", str(config_file), "predict", str(log), "--out", str(out), "--n", str(N), "--show", str(SHOW)]
    assert main([*args, "--every-m", "4", "--json"]) == 0
    return log, out


def test_the_mcap_decodes_with_one_message_per_state_on_every_topic(
    predicted: tuple[Path, Path],
) -> None:
    _, out = predicted
    decoded = _read(out)
    assert set(decoded.schemas) == set(topic_names(SHOW))
    assert decoded.schemas["/pwm/tf"] == "foxglove.FrameTransform"
    for name in ("x_past", "mean", "std", "sample_0", "sample_1"):
        assert decoded.schemas[f"/pwm/grid/{name}"] == "foxglove.Grid"
        assert decoded.schemas[f"/pwm/map/{name}"] == "nav_msgs/msg/OccupancyGrid"
    states = len(decoded.messages["/pwm/tf"])
    assert states >= 3
    assert {len(m) for m in decoded.messages.values()} == {states}
    assert decoded.counts == dict.fromkeys(decoded.schemas, states)
    # One timestamp per state, shared by its transform and its grids.
    tf_times = [m.timestamp.ToNanoseconds() for m in decoded.messages["/pwm/tf"]]
    assert tf_times == sorted(tf_times) and len(set(tf_times)) == states
    assert [m.timestamp.ToNanoseconds() for m in decoded.messages["/pwm/grid/mean"]] == tf_times
    ros_times = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in decoded.messages["/pwm/map/std"]]
    assert ros_times == tf_times
    assert decoded.schemas["/tf"] == "tf2_msgs/msg/TFMessage"
    for msg, ros in zip(decoded.messages["/pwm/tf"], decoded.messages["/tf"], strict=True):
        assert (msg.parent_frame_id, msg.child_frame_id) == ("world", "base_link")
        [stamped] = ros.transforms
        assert (stamped.header.frame_id, stamped.child_frame_id) == ("world", "base_link")
        assert stamped.header.stamp.sec * 10**9 + stamped.header.stamp.nanosec == msg.timestamp.ToNanoseconds()
        t, r = stamped.transform.translation, stamped.transform.rotation
        assert (t.x, t.y, t.z) == (msg.translation.x, msg.translation.y, msg.translation.z)
        assert (r.x, r.y, r.z, r.w) == (msg.rotation.x, msg.rotation.y, msg.rotation.z, msg.rotation.w)


def test_the_grids_put_the_road_where_the_true_road_map_has_it(predicted: tuple[Path, Path]) -> None:
    log, out = predicted
    truth = read_truth(log)
    assert truth is not None
    decoded = _read(out)
    for tf, past, mean, occ in zip(
        decoded.messages["/pwm/tf"],
        decoded.messages["/pwm/grid/x_past"],
        decoded.messages["/pwm/grid/mean"],
        decoded.messages["/pwm/map/x_past"],
        strict=True,
    ):
        fields, place = _grid_fields(past)
        size = past.column_count
        observed = fields["observed"] > 0.5
        road = observed & (fields["road"] > 0.5)
        assert road.sum() > 50 and (observed & ~road).sum() > 50
        # The observed road lies on the true road; the observed non-road mostly off it. A mirrored or rotated
        # placement fails both (the grid then shows the road on the other side of the drive).
        assert _road_agreement(truth, road, place) > 0.9
        assert _road_agreement(truth, observed & ~road, place) < 0.3
        mirrored = (place[0], place[1], place[2] + np.pi / 2, place[3])
        assert _road_agreement(truth, road, mirrored) < 0.8

        # The mean grid's cell 4 m ahead of the grid centre is 4 m ahead of the ego transform, and on the road.
        _, mplace = _grid_fields(mean)
        assert mplace == place and mean.column_count == size
        ahead = np.array([size // 2 + int(4.0 / mplace[3])]), np.array([size // 2])
        wx, wy = _cell_world(*mplace, *ahead)
        yaw = _yaw(tf.rotation)
        ex = tf.translation.x + 4.0 * np.cos(yaw)
        ey = tf.translation.y + 4.0 * np.sin(yaw)
        assert np.hypot(wx[0] - ex, wy[0] - ey) < 1.5 * mplace[3]
        assert bool(truth.road_at(wx, wy)[0])

        # The ROS grid: same origin and resolution, 0-100 where observed, -1 where not.
        info = occ.info
        assert (info.width, info.height) == (size, size) and occ.header.frame_id == "world"
        assert info.resolution == pytest.approx(place[3])
        o = info.origin
        assert (o.position.x, o.position.y) == pytest.approx(place[:2]) and _yaw(o.orientation) == pytest.approx(
            place[2]
        )
        values = np.asarray(occ.data, np.int8).reshape(size, size)
        assert np.array_equal(values == -1, ~observed)
        assert values.max() <= 100 and values[observed].min() >= 0
        assert _road_agreement(truth, values >= 50, place) > 0.9


def test_mean_std_and_samples_are_probabilities_and_the_summary_counts_them(
    config_file: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    log = _sim_log(tmp_path / "short.mcap", duration_s=5.0, seed=4)
    out = tmp_path / "p.mcap"
    assert main(["--config", str(config_file), "predict", str(log), "--out", str(out), "-n", "3", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    decoded = _read(out)
    assert result["states"] == len(decoded.messages["/pwm/tf"]) >= 1
    # States need no future window: they run on to the drive's end, one every 5 m after the first 20 m of past
    # (with a 20 m future window, as ingestion for training has, the last 20 m would have none).
    assert result["states"] >= int((result["path_length_m"] - 20.0) / 5.0)
    assert result["shown_samples"] == 3 and result["n_samples"] == 3
    assert result["topics"] == dict.fromkeys(topic_names(3), result["states"])
    for mean, std, sample in zip(
        decoded.messages["/pwm/grid/mean"],
        decoded.messages["/pwm/grid/std"],
        decoded.messages["/pwm/grid/sample_2"],
        strict=True,
    ):
        m, s, k = _grid_fields(mean)[0], _grid_fields(std)[0], _grid_fields(sample)[0]
        assert 0.0 <= m["road"].min() and m["road"].max() <= 1.0
        assert 0.0 <= s["road_std"].min() and s["road_std"].max() <= 0.5 + 1e-6
        assert 0.0 <= k["road"].min() and k["road"].max() <= 1.0
    for occ in decoded.messages["/pwm/map/mean"]:
        assert 0 <= min(occ.data) and max(occ.data) <= 100  # a prediction covers every cell: no -1

    # The shipped Foxglove layout references only topics a default run writes, and each with its own schema's
    # settings (grid colour fields that the grids carry).
    layout = json.loads(LAYOUT.read_text())
    panels = layout["configById"]
    assert set(_layout_leaves(layout["layout"])) == set(panels)
    for panel in panels.values():
        assert panel["followTf"] == "base_link"
        for topic, settings in panel["topics"].items():
            assert topic in decoded.schemas, topic
            if decoded.schemas[topic] == "foxglove.Grid":
                names = {f.name for f in decoded.messages[topic][0].fields}
                assert settings["colorField"] in names, (topic, settings["colorField"])


def test_entropy_and_calibrated_probability_follow_the_samples_mean(predicted: tuple[Path, Path]) -> None:
    from worldmodel.uncertainty import binary_entropy

    decoded = _read(predicted[1])
    for name in ("entropy", "probability"):
        assert decoded.schemas[f"/pwm/grid/{name}"] == "foxglove.Grid"
        assert decoded.schemas[f"/pwm/map/{name}"] == "nav_msgs/msg/OccupancyGrid"
    uncertain = 0
    for mean, std, entropy, probability in zip(
        *(decoded.messages[f"/pwm/grid/{n}"] for n in ("mean", "std", "entropy", "probability")), strict=True
    ):
        m = _grid_fields(mean)[0]["road"]
        s = _grid_fields(std)[0]["road_std"]
        h = _grid_fields(entropy)[0]["road_entropy"]
        p = _grid_fields(probability)[0]["road_probability"]
        assert 0.0 <= h.min() and h.max() <= 1.0
        np.testing.assert_allclose(h, binary_entropy(m), atol=1e-4)
        # The tiny model records no fitted temperature: the calibrated probability is the mean itself.
        np.testing.assert_allclose(p, m, atol=1e-5)
        # Where the samples differ, the mean is neither 0 nor 1 and its entropy is positive.
        assert np.all(h[s > 1e-3] > 0.0)
        uncertain += int((h > 0.1).sum())
    assert uncertain > 0


def _layout_leaves(node: Any) -> list[str]:
    if isinstance(node, str):
        return [node]
    return [*_layout_leaves(node["first"]), *_layout_leaves(node["second"])]


def _one_line_error(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    assert err and len(err.splitlines()) == 1, err
    return err


def test_bad_input_is_one_line_and_exit_code_2(
    config_file: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = tmp_path / "never.mcap"
    # WARNING: the model's INFO line on loading would be a second stderr line; the error must be the only one.
    base = ["--config", str(config_file), "--log-level", "WARNING", "predict"]

    assert main([*base, str(tmp_path / "missing.mcap"), "--out", str(out)]) == 2
    assert "no such log file" in _one_line_error(capsys)

    log = tmp_path / "drive.mcap"
    log.write_bytes(b"not an mcap")
    for bad in (["--n", "0"], ["--n", "many"], ["--every-m", "-1"]):
        with pytest.raises(SystemExit) as exit_info:
            main([*base, str(log), "--out", str(out), *bad])
        assert exit_info.value.code == 2
        assert bad[0] in _one_line_error(capsys)

    # Too many worlds for the model: refused before reading the log.
    assert main([*base, str(log), "--out", str(out), "--n", "100000"]) == 2
    assert "--n must be at most" in _one_line_error(capsys)

    # No promoted model in an empty data folder.
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["--data-dir", str(empty), "--log-level", "WARNING", "predict", str(log), "--out", str(out)]) == 2
    assert "no promoted world model" in _one_line_error(capsys)

    # A file that is no MCAP: a perception error, one line; nothing written.
    assert main([*base, str(log), "--out", str(out)]) == 2
    _one_line_error(capsys)
    assert not out.exists() and not list(tmp_path.glob(".never.mcap*"))

    # A drive too short for one state (20 m of past): one line naming why; nothing written.
    short = _sim_log(tmp_path / "short.mcap", duration_s=1.0)
    assert main([*base, str(short), "--out", str(out)]) == 2
    assert "too short to make one state" in _one_line_error(capsys)
    assert not out.exists() and not list(tmp_path.glob(".never.mcap*"))


# -- the live view (Foxglove WebSocket) and the clouds passed through ------------------------------------------------


@dataclass
class LiveCapture:
    advertised: dict[str, dict[str, Any]]  # topic -> the server's channel advertisement
    payloads: dict[str, list[bytes]]  # topic -> message bytes in the order received
    log_times: dict[str, list[int]]


def _watch(url: str, capture: LiveCapture) -> None:
    """A Foxglove WebSocket client (``foxglove.sdk.v1`` subprotocol): subscribe to every advertised channel, keep
    each message until the server closes the connection at the end of the run."""
    import struct

    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect
    from websockets.typing import Subprotocol

    with connect(url, subprotocols=[Subprotocol("foxglove.sdk.v1")], open_timeout=10) as ws:
        by_sub: dict[int, str] = {}
        while True:
            try:
                frame = ws.recv(timeout=60)
            except ConnectionClosed:
                return
            if isinstance(frame, str):
                op = json.loads(frame)
                if op["op"] == "advertise":
                    subs = []
                    for channel in op["channels"]:
                        sub_id = len(by_sub) + 1
                        by_sub[sub_id] = channel["topic"]
                        capture.advertised[channel["topic"]] = channel
                        subs.append({"id": sub_id, "channelId": channel["id"]})
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            assert frame[0] == 1  # opcode 1: a message on a subscription
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            topic = by_sub[sub_id]
            capture.payloads.setdefault(topic, []).append(bytes(frame[13:]))
            capture.log_times.setdefault(topic, []).append(log_time)


def _raw_messages(path: Path) -> tuple[dict[str, list[bytes]], dict[str, list[int]]]:
    payloads: dict[str, list[bytes]] = {}
    times: dict[str, list[int]] = {}
    with path.open("rb") as stream:
        for _, channel, message in make_reader(stream, validate_crcs=True).iter_messages(log_time_order=False):
            payloads.setdefault(channel.topic, []).append(bytes(message.data))
            times.setdefault(channel.topic, []).append(message.log_time)
    return payloads, times


def test_the_live_view_publishes_the_files_messages_to_a_foxglove_websocket_client(
    trained: Service,  # noqa: F811
    tmp_path: Path,
) -> None:
    """One run writes the MCAP and serves it live: a WebSocket client that subscribed before the start receives
    every message of every topic, byte for byte and in the order the file has them, with the same schemas."""
    import base64
    import queue
    import threading

    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from google.protobuf.descriptor_pb2 import FileDescriptorSet

    from service.predict_log import LiveOptions, PredictionSummary, PredictOptions, predict_log

    settings = trained.settings
    log = _sim_log(tmp_path / "drive.mcap", duration_s=6.0, seed=5)
    out = tmp_path / "pred.mcap"
    urls: queue.Queue[str] = queue.Queue()
    result: list[PredictionSummary | BaseException] = []

    def run() -> None:
        try:
            live = LiveOptions(port=0, speed=0.0, wait_s=60.0)
            with open_runtime(settings, with_buffer=False) as rt:
                options = PredictOptions(n_samples=N, shown_samples=SHOW, clouds=True, live=live)
                result.append(predict_log(settings, log, out, options, registry=rt.registry, on_live=urls.put))
        except BaseException as exc:  # noqa: BLE001 (handed to the test thread)
            result.append(exc)
            urls.put("")

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    url = urls.get(timeout=120)
    assert url.startswith("ws://127.0.0.1:"), result
    capture = LiveCapture({}, {}, {})
    _watch(url, capture)
    worker.join(timeout=120)
    [summary] = result
    assert isinstance(summary, PredictionSummary), summary
    assert summary.live_url == url and summary.out == str(out)

    file_payloads, file_times = _raw_messages(out)
    names = topic_names(SHOW, clouds=True)
    assert set(capture.advertised) == set(names) == set(file_payloads)
    assert capture.payloads == file_payloads  # the same bytes, topic by topic, in order
    assert capture.log_times == file_times
    assert summary.topics == {t: len(p) for t, p in file_payloads.items()}
    assert {summary.topics[t] for t in names if t != "/pwm/cloud"} == {summary.states}
    assert summary.clouds == summary.topics["/pwm/cloud"] > summary.states

    # The advertised schemas are the file's: the Grid channel's FileDescriptorSet names foxglove.Grid.
    decoded = _read(out)
    grid = capture.advertised["/pwm/grid/mean"]
    assert (grid["encoding"], grid["schemaName"], grid["schemaEncoding"]) == ("protobuf", "foxglove.Grid", "protobuf")
    fds = FileDescriptorSet.FromString(base64.b64decode(grid["schema"]))
    assert any(m.name == "Grid" for f in fds.file for m in f.message_type)
    occupancy = capture.advertised["/pwm/map/x_past"]
    assert (occupancy["encoding"], occupancy["schemaEncoding"]) == ("cdr", "ros2msg")
    assert occupancy["schemaName"] == decoded.schemas["/pwm/map/x_past"] == "nav_msgs/msg/OccupancyGrid"

    # Each state's present sweep is among the clouds, placed at the state's own pose; points are x, y, z,
    # intensity float32 in the vehicle frame (the simulated lidar sits above the ground, so z is mostly < 0).
    clouds = {c.timestamp.ToNanoseconds(): c for c in (PointCloud.FromString(b) for b in file_payloads["/pwm/cloud"])}
    for tf in decoded.messages["/pwm/tf"]:
        cloud = clouds[tf.timestamp.ToNanoseconds()]
        assert cloud.frame_id == "world" and cloud.point_stride == 16
        assert [f.name for f in cloud.fields] == ["x", "y", "z", "intensity"]
        p = cloud.pose.position
        assert (p.x, p.y) == pytest.approx((tf.translation.x, tf.translation.y), abs=1e-9)
        # The cloud's pose is the full 3D one (a little roll and pitch), the transform its planar yaw.
        assert abs(np.angle(np.exp(1j * (_yaw(cloud.pose.orientation) - _yaw(tf.rotation))))) < 1e-3
        points = np.frombuffer(cloud.data, "<f4").reshape(-1, 4)
        assert len(points) > 1000 and np.isfinite(points).all()
        assert np.median(np.hypot(points[:, 0], points[:, 1])) < 60.0


def test_live_view_errors_are_one_line_and_a_run_without_a_viewer_still_ends(
    config_file: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    import socket

    base = ["--config", str(config_file), "--log-level", "WARNING", "predict"]
    log = _sim_log(tmp_path / "drive.mcap", duration_s=5.0, seed=6)

    # Neither --out nor --live: nothing to do.
    assert main([*base, str(log)]) == 2
    assert "--live" in _one_line_error(capsys)
    for bad in (["--port", "70000"], ["--speed", "-1"], ["--wait", "nan"], ["--hold", "inf"]):
        with pytest.raises(SystemExit) as exit_info:
            main([*base, str(log), "--live", *bad])
        assert exit_info.value.code == 2
        assert bad[0] in _one_line_error(capsys)

    # The port is taken: one line naming it, and no file left behind.
    out = tmp_path / "p.mcap"
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main([*base, str(log), "--out", str(out), "--live", "--port", str(port)]) == 2
        assert f"127.0.0.1:{port}" in _one_line_error(capsys)
        assert not out.exists()

    # --wait 0: the run does not wait for a viewer, publishes to nobody and ends with its summary.
    assert main([*base, str(log), "--live", "--port", "0", "--wait", "0", "--speed", "0", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["out"] is None and summary["bytes"] is None and summary["states"] >= 1
    assert summary["live_url"].startswith("ws://127.0.0.1:")
