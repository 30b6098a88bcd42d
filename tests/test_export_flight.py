"""The flight in Foxglove and ROS, on one short `quadd sim` flight that sends its telemetry to
`quadd ground --foxglove`:

* live: a WebSocket client speaking the Foxglove protocol subscribes to the scan and map
  channels during the flight and decodes what it receives with the advertised schemas;
* `quadd log export --format mcap|rosbag2|rosbag1` of the flight's log, read back with the
  `mcap` reader (Foxglove's protobuf schemas) and with `rosbags`: schemas, counts and values
  against the flight log."""

from __future__ import annotations

import asyncio
import base64
import json
import math
import struct
import sys
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("foxglove", reason="the foxglove extra is not installed")
pytest.importorskip("rosbags", reason="the ros extra is not installed")
mcap_reader = pytest.importorskip("mcap.reader", reason="the mcap reader is not installed")
mcap_protobuf = pytest.importorskip("mcap_protobuf.decoder",
                                    reason="mcap-protobuf-support is not installed")
aiohttp = pytest.importorskip("aiohttp", reason="aiohttp (the ground extra) is not installed")
descriptor_pb2 = pytest.importorskip("google.protobuf.descriptor_pb2",
                                     reason="protobuf is not installed")
from google.protobuf import descriptor_pool, message_factory  # noqa: E402

from quadd.cli import main  # noqa: E402
from quadd.config.estimation import MclConfig  # noqa: E402
from quadd.estimation.transforms import se2_compose  # noqa: E402
from quadd.estimation.transforms import yaw_of_quaternion as yaw_of  # noqa: E402
from quadd.export import flight_map  # noqa: E402
from quadd.export.frames import quat_zyx, stamp_ns  # noqa: E402
from quadd.export.fxg import SCHEMAS, json_topic  # noqa: E402
from quadd.gridmap import load_map  # noqa: E402
from quadd.ground.runner import Ground, GroundOptions  # noqa: E402
from quadd.link.flightlog import read_config, read_messages  # noqa: E402
from tests.test_link_helpers import reaped  # noqa: E402

SAMPLE = 7  # every 7th message of a topic is compared field by field


class JsonDecoders(mcap_reader.DecoderFactory):
    """The mcap reader's decoder for the JSON channels."""

    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


#: The Foxglove WebSocket protocol's sub-protocol names (the SDK's, the original spec's) and
#: its binary message-data opcode.
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
MESSAGE_DATA = 0x01
SCANS_WANTED = 5  # of ≈ 8: `laser.scan` streams at its 2 Hz display rate


def message_class(channel: dict):
    """The protobuf class of an advertised channel (its schema: a FileDescriptorSet)."""
    assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf"
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


async def _client(url: str, scans: list, maps: list, advertised: dict) -> None:
    async with aiohttp.ClientSession() as session, \
            session.ws_connect(url, protocols=SUBPROTOCOLS) as ws:
        assert ws.protocol in SUBPROTOCOLS
        subs: dict[int, str] = {}
        async for frame in ws:
            if frame.type == aiohttp.WSMsgType.TEXT:
                op = json.loads(frame.data)
                if op["op"] != "advertise":
                    continue
                for ch in op["channels"]:
                    advertised[ch["topic"]] = ch
                    if ch["topic"] in ("/scan", "/map"):
                        sub_id = len(subs) + 1
                        subs[sub_id] = ch["topic"]
                        await ws.send_str(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": sub_id, "channelId": ch["id"]}]}))
            elif frame.type == aiohttp.WSMsgType.BINARY:
                data = frame.data
                if data[0] != MESSAGE_DATA:
                    continue
                sub_id, log_time = struct.unpack_from("<IQ", data, 1)
                topic = subs[sub_id]
                decoded = message_class(advertised[topic]).FromString(data[13:])
                (scans if topic == "/scan" else maps).append((log_time, decoded))
                if len(scans) >= SCANS_WANTED and maps:
                    return
            else:
                return


async def _live_flight(out: Path) -> dict:
    """Fly 4 s of `quadd sim` (paper scenario: MCL on board, particles, truth) with telemetry
    to a `quadd ground --foxglove` peer and a Foxglove client on it."""
    ground = Ground(GroundOptions(listen_host="127.0.0.1", listen_port=0, http_port=None,
                                  foxglove=("127.0.0.1", 0)), load_map(), MclConfig(seed=1))
    run = asyncio.create_task(ground.run())
    live: dict = {"scans": [], "maps": [], "advertised": {}}
    try:
        async with asyncio.timeout(20):
            await ground.started.wait()
        live["url"] = ground.foxglove_url
        client = asyncio.create_task(_client(ground.foxglove_url, live["scans"], live["maps"],
                                             live["advertised"]))
        sim = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "quadd", "--log-level", "warning", "sim", "--duration", "4",
            "--speed", "0", "--out", str(out), "--no-status",
            "--telemetry", f"127.0.0.1:{ground.listen_port}",
            stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.DEVNULL)
        async with reaped(sim), asyncio.timeout(90):
            await client
            async with asyncio.timeout(60):
                await sim.wait()
        live["sim_rc"] = sim.returncode
    finally:
        run.cancel()
        await asyncio.gather(run, return_exceptions=True)
    return live


@pytest.fixture(scope="module")
def live(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("flight")
    result = asyncio.run(_live_flight(out))
    result["log"] = out / "flight.qlog"
    return result


@pytest.fixture(scope="module")
def flight(live) -> Path:
    assert live["sim_rc"] == 0
    return live["log"]


@pytest.fixture(scope="module")
def by_topic(flight) -> dict[str, list]:
    out = defaultdict(list)
    for topic, msg in read_messages(flight):
        out[topic].append(msg)
    return out


def _no_echo_nan(r) -> np.ndarray:
    r = np.asarray(r, dtype=np.float64)
    return np.where((r > 0) & np.isfinite(r), r, np.nan)


def test_foxglove_client_receives_scans_during_the_flight(live):
    scans, maps, advertised = live["scans"], live["maps"], live["advertised"]
    assert live["url"].startswith("ws://127.0.0.1:")
    assert advertised["/scan"]["schemaName"] == "foxglove.LaserScan"
    assert advertised["/map"]["schemaName"] == "foxglove.Grid"
    assert len(scans) >= SCANS_WANTED
    for log_time, scan in scans:
        assert scan.frame_id == "laser" and len(scan.ranges) > 500
        assert scan.timestamp.ToNanoseconds() == log_time
        assert -2.5 < scan.start_angle < scan.end_angle < 2.5
    stamps = [t for t, _ in scans]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    grid = load_map()
    g = maps[0][1]
    assert g.column_count == grid.shape[1] and len(g.data) == grid.occupancy.size
    assert {"/tf", "/odom", "/truth"} <= set(advertised)


def test_mcap_channels_schemas_counts_values(flight, by_topic, tmp_path, capsys):
    out = tmp_path / "f.mcap"
    assert main(["log", "export", str(flight), "--format", "mcap", "--out", str(out),
                 "--layout"]) == 0
    assert "/scan" in capsys.readouterr().out
    layout = json.loads((tmp_path / "f.layout.json").read_text())
    assert layout["content"]["type"] == "split"

    got = defaultdict(list)
    with open(out, "rb") as f:
        reader = mcap_reader.make_reader(f, decoder_factories=[mcap_protobuf.DecoderFactory(),
                                                                  JsonDecoders()])
        summary = reader.get_summary()
        schema_of = {ch.topic: (summary.schemas[ch.schema_id].name,
                                summary.schemas[ch.schema_id].encoding, ch.message_encoding)
                     for ch in summary.channels.values()}
        for _, ch, m, dec in reader.iter_decoded_messages(log_time_order=False):
            got[ch.topic].append((m.log_time, dec))
    for topic, name in SCHEMAS.items():
        assert schema_of[topic] == (name, "protobuf", "protobuf"), topic
    for topic in ("state.height", "control.status", "health", "imu.sample"):
        assert schema_of[json_topic(topic)][1:] == ("jsonschema", "json")

    n = {t: len(v) for t, v in by_topic.items()}
    assert len(got["/scan"]) == n["laser.scan"] > 0
    assert len(got["/pose"]) == n["state.pose"] > 0
    assert len(got["/odom"]) == n["state.odometry"] > 0
    assert len(got["/truth"]) == n["sim.truth"] > 0
    assert len(got["/particles"]) == n["mcl.particles"] > 0
    assert len(got["/map"]) == 1
    for topic in ("state.height", "control.status", "health", "imu.sample", "fc.rc"):
        assert len(got[json_topic(topic)]) == n[topic], topic
    # one static mount, then odom → base_link per odometry, map → odom per pose, truth
    assert len(got["/tf"]) == 1 + n["state.odometry"] + n["state.pose"] + n["sim.truth"]

    for msg, (t, dec) in list(zip(by_topic["laser.scan"], got["/scan"], strict=True))[::SAMPLE]:
        assert t == stamp_ns(msg.stamp) and dec.frame_id == "laser"
        assert dec.timestamp.ToNanoseconds() == t
        np.testing.assert_array_equal(np.array(dec.ranges), _no_echo_nan(msg.ranges_m))
        assert dec.start_angle == msg.angles_rad[0] and dec.end_angle == msg.angles_rad[-1]
    for msg, (t, dec) in zip(by_topic["state.pose"], got["/pose"], strict=True):
        p, q = dec.pose.position, dec.pose.orientation
        assert t == stamp_ns(msg.stamp) and dec.frame_id == "map"
        assert (p.x, p.y) == (msg.x_m, msg.y_m)
        assert yaw_of(q.x, q.y, q.z, q.w) == pytest.approx(msg.yaw_rad, abs=1e-12)
    for msg, (_, dec) in zip(by_topic["mcl.particles"], got["/particles"], strict=True):
        xy = np.array([(p.position.x, p.position.y) for p in dec.poses])
        np.testing.assert_array_equal(xy, np.asarray(msg.poses[:, :2], dtype=np.float64))
    for msg, (_, dec) in list(zip(by_topic["state.height"], got["/state/height"],
                                  strict=True))[::SAMPLE]:
        assert dec["z_m"] == msg.z_m and dec["stamp"] == msg.stamp

    grid = flight_map(read_config(flight))
    g = got["/map"][0][1]
    assert g.column_count == grid.shape[1] and g.cell_size.x == grid.resolution_m
    np.testing.assert_array_equal(np.frombuffer(g.data, np.int8).reshape(grid.shape),
                                  grid.occupancy)

    # the tree map → odom → base_link puts the body at the estimate
    tf = [d for _, d in got["/tf"]]
    assert (tf[0].parent_frame_id, tf[0].child_frame_id) == ("base_link", "laser")
    odom_tf = {d.timestamp.ToNanoseconds(): d for d in tf if d.parent_frame_id == "odom"}
    map_tf = [d for d in tf if d.parent_frame_id == "map" and d.child_frame_id == "odom"]
    odom_by_seq = {o.seq: o for o in by_topic["state.odometry"]}
    assert len(map_tf) == n["state.pose"]
    for msg, d in zip(by_topic["state.pose"], map_tf, strict=True):
        o = odom_tf[stamp_ns(odom_by_seq[msg.odom_seq].stamp)]
        chain = se2_compose(_planar(d), _planar(o))
        assert chain[:2] == pytest.approx((msg.x_m, msg.y_m), abs=1e-9)
        assert math.remainder(chain[2] - msg.yaw_rad, math.tau) == pytest.approx(0, abs=1e-9)


def _planar(d) -> tuple[float, float, float]:
    q = d.rotation
    return d.translation.x, d.translation.y, yaw_of(q.x, q.y, q.z, q.w)


def _read_bag(path: Path) -> tuple[dict[str, str], dict[str, list]]:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    types, msgs = {}, defaultdict(list)
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for c in reader.connections:
            types[c.topic] = c.msgtype
        for c, t, raw in reader.messages():
            msgs[c.topic].append((t, reader.deserialize(raw, c.msgtype)))
    return types, msgs


def _ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def test_rosbag2_and_rosbag1_types_frames_stamps_values(flight, by_topic, tmp_path):
    out = tmp_path / "bag2"
    assert main(["log", "export", str(flight), "--format", "rosbag2", "--out", str(out)]) == 0
    assert main(["log", "export", str(flight), "--format", "rosbag2", "--out", str(out)]) == 1
    types, got = _read_bag(out)
    assert types == {
        "/scan": "sensor_msgs/msg/LaserScan", "/imu": "sensor_msgs/msg/Imu",
        "/odom": "nav_msgs/msg/Odometry", "/ground_truth": "nav_msgs/msg/Odometry",
        "/amcl_pose": "geometry_msgs/msg/PoseWithCovarianceStamped",
        "/particlecloud": "geometry_msgs/msg/PoseArray", "/map": "nav_msgs/msg/OccupancyGrid",
        "/tf": "tf2_msgs/msg/TFMessage", "/tf_static": "tf2_msgs/msg/TFMessage"}
    n = {t: len(v) for t, v in by_topic.items()}
    assert len(got["/map"]) == len(got["/tf_static"]) == 1
    assert got["/map"][0][0] == min(t for v in got.values() for t, _ in v)  # first
    for topic, bag in (("laser.scan", "/scan"), ("imu.sample", "/imu"),
                       ("state.odometry", "/odom"), ("state.pose", "/amcl_pose"),
                       ("sim.truth", "/ground_truth"), ("mcl.particles", "/particlecloud")):
        assert len(got[bag]) == n[topic] > 0, bag
        for msg, (t, ros) in zip(by_topic[topic], got[bag], strict=True):
            assert t == _ns(ros.header) == stamp_ns(msg.stamp), bag

    for msg, (_, s) in list(zip(by_topic["laser.scan"], got["/scan"], strict=True))[::SAMPLE]:
        assert s.header.frame_id == "laser"
        np.testing.assert_array_equal(s.ranges, _no_echo_nan(msg.ranges_m).astype(np.float32))
        assert s.angle_min == np.float32(msg.angles_rad[0])
        beams = s.angle_min + np.arange(len(s.ranges)) * np.float64(s.angle_increment)
        np.testing.assert_allclose(beams, msg.angles_rad, atol=1e-5)
        assert (s.range_min, s.range_max) == pytest.approx((msg.range_min_m, msg.range_max_m))
        assert s.scan_time == pytest.approx(msg.scan_time_s)
    for msg, (_, m) in list(zip(by_topic["imu.sample"], got["/imu"], strict=True))[::SAMPLE]:
        assert m.header.frame_id == "base_link"
        o = m.orientation
        assert (o.x, o.y, o.z, o.w) == quat_zyx(msg.roll_rad, msg.pitch_rad, msg.yaw_rad)
        av, la = m.angular_velocity, m.linear_acceleration
        assert (av.x, av.y, av.z) == tuple(msg.gyro_radps)
        assert (la.x, la.y, la.z) == tuple(msg.acc_mps2)
    for msg, (_, m) in zip(by_topic["state.odometry"], got["/odom"], strict=True):
        assert (m.header.frame_id, m.child_frame_id) == ("odom", "base_link")
        assert (m.pose.pose.position.x, m.pose.pose.position.y) == (msg.x_m, msg.y_m)
    for msg, (_, m) in zip(by_topic["state.pose"], got["/amcl_pose"], strict=True):
        assert m.header.frame_id == "map"
        cov = m.pose.covariance.reshape(6, 6)
        np.testing.assert_array_equal(cov[np.ix_((0, 1, 5), (0, 1, 5))], msg.covariance)
        assert cov[2, 2] == cov[3, 3] == cov[4, 4] == 0.0
    truth = by_topic["sim.truth"][-1]
    gt = got["/ground_truth"][-1][1]
    assert (gt.header.frame_id, gt.child_frame_id) == ("map", "base_link_truth")
    assert gt.pose.pose.position.z == truth.z_m

    grid = flight_map(read_config(flight))
    m = got["/map"][0][1]
    assert (m.info.width, m.info.height) == (grid.shape[1], grid.shape[0])
    assert m.info.resolution == np.float32(grid.resolution_m) and m.header.frame_id == "map"
    np.testing.assert_array_equal(m.data.reshape(grid.shape), grid.occupancy)
    static = got["/tf_static"][0][1].transforms
    assert [(s.header.frame_id, s.child_frame_id) for s in static] == [("base_link", "laser")]
    edges = Counter((tr.header.frame_id, tr.child_frame_id)
                    for _, m in got["/tf"] for tr in m.transforms)
    assert edges == {("odom", "base_link"): n["state.odometry"],
                     ("map", "odom"): n["state.pose"],
                     ("map", "base_link_truth"): n["sim.truth"]}

    # ROS 1: the same topics and counts, readable by rosbags
    bag1 = tmp_path / "f.bag"
    assert main(["log", "export", str(flight), "--format", "rosbag1", "--out", str(bag1)]) == 0
    types1, got1 = _read_bag(bag1)
    assert types1 == types
    assert {t: len(v) for t, v in got1.items()} == {t: len(v) for t, v in got.items()}
    s1, s2 = got1["/scan"][3][1], got["/scan"][3][1]
    assert s1.header.seq == 3 and _ns(s1.header) == _ns(s2.header)
    np.testing.assert_array_equal(s1.ranges, s2.ranges)
