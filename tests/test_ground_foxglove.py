"""`quadd ground --foxglove`: a WebSocket client speaking the Foxglove protocol subscribes to
the scan and map channels during a short `quadd sim` flight and decodes what it receives with
the schemas the server advertised."""

from __future__ import annotations

import asyncio
import base64
import json
import struct
import sys

import pytest

pytest.importorskip("foxglove", reason="the foxglove extra is not installed")
aiohttp = pytest.importorskip("aiohttp", reason="aiohttp (the ground extra) is not installed")
descriptor_pb2 = pytest.importorskip("google.protobuf.descriptor_pb2",
                                     reason="protobuf is not installed")
from google.protobuf import descriptor_pool, message_factory  # noqa: E402

from quadd.config.estimation import McleConfig  # noqa: E402
from quadd.gridmap import load_map  # noqa: E402
from quadd.ground.runner import Ground, GroundOptions  # noqa: E402
from tests.test_link_helpers import reaped  # noqa: E402

#: The Foxglove WebSocket protocol's sub-protocol names (the SDK's, the original spec's) and
#: its binary message-data opcode.
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
MESSAGE_DATA = 0x01
SCANS_WANTED = 5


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


async def test_foxglove_client_receives_scans_during_a_sim_flight(tmp_path):
    ground = Ground(GroundOptions(listen_host="127.0.0.1", listen_port=0, http_port=None,
                                  foxglove=("127.0.0.1", 0)), load_map(), McleConfig(seed=1))
    run = asyncio.create_task(ground.run())
    scans: list = []
    maps: list = []
    advertised: dict = {}
    try:
        async with asyncio.timeout(20):
            await ground.started.wait()
        assert ground.foxglove_url.startswith("ws://127.0.0.1:")
        client = asyncio.create_task(_client(ground.foxglove_url, scans, maps, advertised))
        sim = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "quadd", "--log-level", "warning", "sim", "--duration", "3",
            "--speed", "0", "--out", str(tmp_path / "run"), "--no-status",
            "--telemetry", f"127.0.0.1:{ground.listen_port}",
            stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.DEVNULL)
        async with reaped(sim), asyncio.timeout(90):
            await client
    finally:
        run.cancel()
        await asyncio.gather(run, return_exceptions=True)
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
