"""`quadd keygen`, `quadd log info|dump|export`, `quadd listen`."""

from __future__ import annotations

import asyncio
import json
import os
import sys

import pytest

from quadd.bus import Bus
from quadd.cli import main
from quadd.clock import SimClock
from quadd.config import Config, as_table
from quadd.config.link import LinkConfig, LogConfig
from quadd.daemon import Daemon
from quadd.link.auth import load_key
from quadd.link.flightlog import FlightLogWriter
from quadd.link.telemetry import Telemetry
from quadd.logsetup import configure
from quadd.topics import TOPICS
from tests.test_link_helpers import FakeVehicle, free_udp_port


@pytest.fixture(autouse=True)
def _restore_logging():
    """`main()` points structlog at the (captured) stderr of the test: point it back after."""
    yield
    configure(level="info", fmt="console", stream=sys.__stderr__)


def test_keygen(tmp_path, capsys):
    p = tmp_path / "quadd.key"
    assert main(["keygen", str(p)]) == 0
    assert os.stat(p).st_mode & 0o777 == 0o600 and len(load_key(p)) == 32
    assert main(["keygen", str(p)]) == 1
    assert "exists" in capsys.readouterr().err
    assert main(["keygen", "--force", str(p)]) == 0


def test_inbound_with_open_key_file_refuses_to_start(tmp_path, capsys):
    key = tmp_path / "k"
    main(["keygen", str(key)])
    os.chmod(key, 0o644)
    cfg = tmp_path / "q.toml"
    cfg.write_text(f'[link]\ninbound_port = 47001\nkey_file = "{key}"\n')
    assert main(["run", "--config", str(cfg)]) == 2
    assert "link.key_file" in capsys.readouterr().err


async def _make_log(path) -> None:
    veh = FakeVehicle()
    d = Daemon([FlightLogWriter(LogConfig(), str(path), as_table(Config())), veh], Bus(TOPICS),
               SimClock(speed=5.0), handle_signals=False)
    async with asyncio.timeout(20):
        run = asyncio.create_task(d.run())
        while veh.ticks < 150:
            await veh.ticked.wait()
        d.request_stop()
        assert await run == 0


async def test_log_info_dump_export(tmp_path, capsys):
    path = tmp_path / "f.qlog"
    await _make_log(path)
    assert main(["log", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "config:      yes" in out and "state.height" in out and "laser.scan" in out
    assert main(["log", "dump", str(path), "--topic", "state.height", "--limit", "3"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [x["seq"] for x in lines] == [0, 1, 2] and lines[0]["topic"] == "state.height"
    assert main(["log", "dump", str(path), "--topic", "laser.scan", "--limit", "1"]) == 0
    scan = json.loads(capsys.readouterr().out)
    assert scan["fields"]["ranges_m"] == {"dtype": "<f4", "shape": [1081]}
    out_dir = tmp_path / "exp"
    assert main(["log", "export", str(path), "--out", str(out_dir)]) == 0
    rows = (out_dir / "state.height.csv").read_text().splitlines()
    assert rows[0].startswith("stamp,seq,z_m,vz_mps") and len(rows) >= 151
    imu = (out_dir / "imu.sample.csv").read_text().splitlines()[0]
    assert "acc_mps2_2" in imu and "yaw_rad" in imu
    assert "ranges_m" not in (out_dir / "laser.scan.csv").read_text().splitlines()[0]


async def test_log_info_counts_damage_and_reads_version_1(tmp_path, capsys):
    from quadd.link.logread import FRAME_OVERHEAD, MAGIC, read_records
    path = tmp_path / "f.qlog"
    await _make_log(path)
    data = bytearray(path.read_bytes())
    offsets = [r.offset for r in read_records(path)]
    data[offsets[10] + 20] ^= 0xFF  # one flipped byte inside record 10
    bad = tmp_path / "bad.qlog"
    bad.write_bytes(bytes(data))
    assert main(["log", "info", str(bad)]) == 0
    out = capsys.readouterr().out
    assert "format:      version 2" in out
    assert f"records:     {len(offsets) - 1} (0 bad skipped)" in out
    assert "damage:      1 frames failed their CRC-32, " in out
    # the same records unframed: a version-1 log
    ends = [*offsets[1:], len(data)]
    v1 = b"".join(path.read_bytes()[a + 8:b - 4] for a, b in zip(offsets, ends, strict=True))
    assert len(v1) == len(data) - len(MAGIC) - FRAME_OVERHEAD * len(offsets)
    old = tmp_path / "v1.qlog"
    old.write_bytes(v1)
    assert main(["log", "info", str(old)]) == 0
    out = capsys.readouterr().out
    assert "format:      version 1" in out and f"records:     {len(offsets)} (0 bad" in out
    assert main(["log", "dump", str(old), "--topic", "state.height", "--limit", "2"]) == 0
    assert [json.loads(x)["seq"] for x in capsys.readouterr().out.splitlines()] == [0, 1]


def test_log_on_missing_file(tmp_path, capsys):
    assert main(["log", "info", str(tmp_path / "nope.qlog")]) == 1
    assert "nope.qlog" in capsys.readouterr().err


async def test_listen_prints_live_values():
    port = free_udp_port()
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "quadd", "listen", "--port", str(port), "--count", "8",
        "--topic", "state.height", "--topic", "imu.sample", "--hz", "20",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    tele = Telemetry(LinkConfig(), extra_peers=[f"127.0.0.1:{port}"])
    d = Daemon([FakeVehicle(), tele], Bus(TOPICS), SimClock(speed=2.0), handle_signals=False)
    async with asyncio.timeout(30):
        run = asyncio.create_task(d.run())
        out, err = await proc.communicate()
        d.request_stop()
        assert await run == 0
    lines = out.decode().splitlines()
    assert proc.returncode == 0, err
    assert lines[0].startswith("listening on")
    body = lines[1:]
    assert len(body) == 8
    assert any(x.startswith("state.height") and "z_m=" in x for x in body)
    assert any(x.startswith("imu.sample") and "yaw=" in x for x in body)
