"""Flight log: config first, every message at full rate, truncated tail, rotation."""

from __future__ import annotations

import asyncio
import struct
import zlib

import msgpack
import pytest

from quadd.bus import Bus
from quadd.clock import SimClock
from quadd.config import Config, as_table
from quadd.config.link import LogConfig
from quadd.daemon import Daemon
from quadd.link.codec import encode
from quadd.link.flightlog import (
    FlightLogError,
    FlightLogWriter,
    ReadStats,
    log_parts,
    read_config,
    read_messages,
    read_records,
)
from quadd.msg.state import Height
from quadd.topics import TOPICS


class HeightPublisher:
    """Publishes ``n`` state.height messages at ``rate_hz`` (sim time), then sets ``done``."""

    name, critical, required, stage = "pub", False, False, "main"

    def __init__(self, n: int, rate_hz: float) -> None:
        self.n, self.period, self.done = n, 1.0 / rate_hz, asyncio.Event()

    async def run(self, ctx) -> None:
        t0 = ctx.clock.now()
        for i in range(self.n):
            await ctx.clock.sleep_until(t0 + i * self.period)
            ctx.bus.publish("state.height", Height(stamp=ctx.clock.now(), seq=i, z_m=i * 0.01,
                                                   vz_mps=0.0, variance_m2=1e-4))
        self.done.set()
        await asyncio.Event().wait()


async def fly(path, n=200, rate_hz=100.0, cfg: LogConfig | None = None,
              publisher: type[HeightPublisher] = HeightPublisher) -> FlightLogWriter:
    clock = SimClock(speed=10.0)
    bus = Bus(TOPICS)
    pub = publisher(n, rate_hz)
    cfg = cfg or LogConfig()
    writer = FlightLogWriter(cfg, str(path), as_table(Config(log=cfg)))
    d = Daemon([writer, pub], bus, clock, handle_signals=False)
    async with asyncio.timeout(20):
        task = asyncio.create_task(d.run())
        await pub.done.wait()
        d.request_stop()
        assert await task == 0
    return writer


async def test_writes_config_then_every_message(tmp_path):
    path = tmp_path / "f.qlog"
    await fly(path)
    cfg = read_config(path)
    assert cfg["log"]["flush_interval_s"] == 0.25 and cfg["link"]["max_datagram"] == 1472
    heights = [m for t, m in read_messages(path) if t == "state.height"]
    assert [m.seq for m in heights] == list(range(200))
    # the same records with the layout of docs/telemetry.md, struct, zlib and msgpack only
    plain = list(plain_v2_records(path.read_bytes()))
    assert plain[0]["topic"] == "_config"
    assert [r["seq"] for r in plain[1:] if r["topic"] == "state.height"] == list(range(200))


def test_docs_reader_reads_the_log(tmp_path):
    """docs/telemetry.md's plain-Python reader of version 2, run as printed."""
    import asyncio as _asyncio
    import re
    from pathlib import Path
    doc = (Path(__file__).parents[1] / "docs" / "telemetry.md").read_text()
    code = next(b for b in re.findall(r"```python\n(.*?)```", doc, re.S) if "qlog_records" in b)
    ns: dict = {}
    exec(code, ns)
    path = tmp_path / "f.qlog"
    _asyncio.run(fly(path, n=40))
    recs = list(ns["qlog_records"](path))
    assert recs[0]["topic"] == "_config" and [r["seq"] for r in recs[1:]] == list(range(40))


def plain_v2_records(data: bytes):
    """A version-2 reader written from docs/telemetry.md alone."""
    assert data[:8] == b"\x89QLOG\r\n\x02"
    pos = 8
    while pos + 12 <= len(data):
        sync, length = struct.unpack_from("<4sI", data, pos)
        end = pos + 12 + length
        if sync == b"\xa5QLR" and end <= len(data) and \
                zlib.crc32(data[pos + 4:end - 4]) == struct.unpack_from("<I", data, end - 4)[0]:
            yield msgpack.unpackb(data[pos + 8:end - 4])
            pos = end
        else:  # damage: look for the next sync marker one byte on
            nxt = data.find(b"\xa5QLR", pos + 1)
            if nxt < 0:
                return
            pos = nxt


async def test_a_new_flight_never_appends_to_an_old_log(tmp_path):
    path = tmp_path / "f.qlog"
    await fly(path, n=50)
    before = path.read_bytes()
    second = await fly(path, n=30)  # the same --flight-log again (a restart, a re-used --out)
    assert path.read_bytes() == before  # the first flight untouched
    assert second.path == tmp_path / "f-1.qlog" and second.requested_path == path
    assert [m.seq for t, m in read_messages(second.path) if t == "state.height"] == \
        list(range(30))
    assert (await fly(path, n=5)).path == tmp_path / "f-2.qlog"


async def test_what_is_published_is_on_disk_within_half_a_second_without_a_stop(tmp_path):
    # a SIGKILL loses at most the last flush period (≤ 0.5 s): the records are written while
    # the daemon runs, not only at its stop
    path = tmp_path / "k.qlog"
    clock = SimClock(speed=10.0)
    bus = Bus(TOPICS)
    pub = HeightPublisher(150, 100.0)  # 1.5 s of sim time, more than ENCODE_SLICE a flush
    cfg = LogConfig(flush_interval_s=0.25)
    writer = FlightLogWriter(cfg, str(path), as_table(Config(log=cfg)))
    d = Daemon([writer, pub], bus, clock, handle_signals=False)
    async with asyncio.timeout(20):
        task = asyncio.create_task(d.run())
        await pub.done.wait()
        t_done = clock.now()
        await clock.sleep(0.5)
        on_disk = [m.seq for t, m in read_messages(path) if t == "state.height"]
        d.request_stop()
        assert await task == 0
    assert on_disk == list(range(150)), (t_done, on_disk[-3:])
    assert writer._pending == []


async def test_a_full_backlog_drops_new_messages_and_counts_them(tmp_path, monkeypatch):
    from quadd.link import flightlog

    monkeypatch.setattr(flightlog, "MAX_PENDING", 20)
    path = tmp_path / "d.qlog"
    w = await fly(path, n=200, rate_hz=100.0, cfg=LogConfig(flush_interval_s=0.5))
    written = list(read_messages(path))
    seqs = [m.seq for t, m in written if t == "state.height"]
    assert 0 < len(seqs) < 200 and seqs == sorted(seqs)
    assert w._ctx is not None
    counters = w._ctx.counters  # (the daemon's health messages are logged too)
    assert counters["records"] == len(written) and counters["dropped"] >= 200 - len(seqs)


async def test_a_backlog_past_its_size_drops_new_messages_and_counts_them(tmp_path,
                                                                         monkeypatch):
    from quadd.link import flightlog

    # room for 20 records of the first guess's size; once encoded, a height is ≈ 60 bytes
    monkeypatch.setattr(flightlog, "MAX_PENDING_BYTES", 20 * flightlog.FIRST_RECORD_GUESS)
    path = tmp_path / "b.qlog"
    w = await fly(path, n=200, rate_hz=100.0, cfg=LogConfig(flush_interval_s=0.5))
    seqs = [m.seq for t, m in read_messages(path) if t == "state.height"]
    assert 20 <= len(seqs) < 200 and seqs == sorted(seqs)
    assert w._ctx is not None and w._ctx.counters["dropped"] >= 200 - len(seqs)


class OnePoisonedPublisher(HeightPublisher):
    """As HeightPublisher, but message 50's seq is too large for msgpack (OverflowError)."""

    async def run(self, ctx) -> None:
        t0 = ctx.clock.now()
        for i in range(self.n):
            await ctx.clock.sleep_until(t0 + i * self.period)
            ctx.bus.publish("state.height", Height(
                stamp=ctx.clock.now(), seq=2**70 if i == 50 else i, z_m=0.0, vz_mps=0.0,
                variance_m2=1e-4))
        self.done.set()
        await asyncio.Event().wait()


async def test_a_message_msgpack_cannot_pack_costs_only_its_record(tmp_path):
    path = tmp_path / "p.qlog"
    writer = await fly(path, publisher=OnePoisonedPublisher)
    seqs = [m.seq for t, m in read_messages(path) if t == "state.height"]
    assert seqs == [i for i in range(200) if i != 50]
    assert writer._ctx is not None and writer._ctx.counters["encode_errors"] == 1


async def test_a_stop_in_the_middle_of_a_batch_still_writes_every_message(tmp_path,
                                                                          monkeypatch):
    from quadd.link import flightlog
    from quadd.link.logread import frame

    class Counting:
        def __init__(self) -> None:
            self.counters: dict[str, float] = {}

        def count(self, key: str, n: float = 1) -> None:
            self.counters[key] = self.counters.get(key, 0) + n

    monkeypatch.setattr(flightlog, "ENCODE_SLICE", 10)
    w = FlightLogWriter(LogConfig(), str(tmp_path / "s.qlog"), {})
    w._ctx = Counting()  # type: ignore[assignment]
    msgs = [Height(stamp=i * 0.01, seq=i, z_m=0.5, vz_mps=0.0, variance_m2=1e-4)
            for i in range(100)]
    for m in msgs:
        w._tap("state.height", m)
    task = asyncio.create_task(w._encode_pending())
    for _ in range(3):  # a few slices, then the stop
        await asyncio.sleep(0)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    rest = w._encode_rest()
    assert rest == b"".join(frame(encode("state.height", m)) for m in msgs)
    assert w._ctx.counters == {"records": 100}


async def test_truncated_tail_is_tolerated(tmp_path):
    path = tmp_path / "f.qlog"
    await fly(path, n=50)
    data = path.read_bytes()
    cut = tmp_path / "cut.qlog"
    cut.write_bytes(data[:-7])
    stats = ReadStats()
    got = [m.seq for t, m in read_messages(cut, stats) if t == "state.height"]
    assert got == list(range(49))
    assert stats.crc_errors == 0 and stats.corrupt_bytes == 0  # a cut tail is not damage
    assert 0 < stats.unreadable_bytes < len(encode("state.height", Height(
        stamp=0.0, seq=49, z_m=0.0, vz_mps=0.0, variance_m2=0.0))) + 8


async def test_corrupt_byte_in_the_middle_costs_only_its_record(tmp_path):
    path = tmp_path / "f.qlog"
    await fly(path, n=50)
    clean = [(t, m.seq) for t, m in read_messages(path)]
    data = bytearray(path.read_bytes())
    offsets = [r.offset for r in read_records(path)]
    data[offsets[25]] = 0xC1  # the one byte msgpack never uses, at the start of a record
    data[offsets[40] + 1] = 0xC1  # and one inside another record's header
    bad = tmp_path / "bad.qlog"
    bad.write_bytes(bytes(data))
    stats = ReadStats()
    got = [(t, m.seq) for t, m in read_messages(bad, stats)]
    # record 0 is the config (not a message): records 25 and 40 are messages 24 and 39
    assert got == [x for i, x in enumerate(clean) if i not in (24, 39)]
    assert stats.corrupt_bytes > 0 and stats.unreadable_bytes == 0


def test_not_a_flight_log(tmp_path):
    p = tmp_path / "x.qlog"
    p.write_bytes(encode("state.height", Height(stamp=0.0, seq=0, z_m=0.0, vz_mps=0.0,
                                                variance_m2=0.0)))
    with pytest.raises(FlightLogError):
        read_config(p)
    assert len(list(read_records(p))) == 1


async def test_rotation_by_size(tmp_path):
    path = tmp_path / "r.qlog"
    cfg = LogConfig(rotate_mb=0.002, flush_interval_s=0.05)  # 2 kB per file
    w = await fly(path, n=300, rate_hz=200.0, cfg=cfg)
    parts = log_parts(path)
    assert len(parts) >= 3 and parts == w.files
    seqs = []
    for p in parts:
        assert read_config(p)["log"]["rotate_mb"] == 0.002
        seqs += [m.seq for t, m in read_messages(p) if t == "state.height"]
    assert seqs == list(range(300))


def test_needs_a_path():
    with pytest.raises(ValueError):
        FlightLogWriter(LogConfig(), None, {})


async def test_flushes_keep_their_period_when_a_write_is_slow(tmp_path, monkeypatch):
    """The flushes are at fixed deadlines: a write that takes 60 % of the period does not
    stretch it (else a crash would lose more than a period and the write)."""
    import time as _time

    stamps: list[float] = []
    real_flush = FlightLogWriter._flush

    def slow_flush(self, data, now):  # on the writer's thread
        if now is not None:
            stamps.append(now)
            _time.sleep(0.03)  # 0.3 s of simulated time at speed 10
        return real_flush(self, data, now)

    monkeypatch.setattr(FlightLogWriter, "_flush", slow_flush)
    # 400 messages at 100 Hz: 4 s of simulated time, 0.4 s real at speed 10
    await fly(tmp_path / "p.qlog", n=400, rate_hz=100.0, cfg=LogConfig(flush_interval_s=0.5))
    # the mean period: one late wake-up (this host's scheduling, ×10 in simulated time) does
    # not add up with fixed deadlines; sleeping a period after each write gives ≥ 0.8
    assert len(stamps) >= 4, stamps
    assert (stamps[-1] - stamps[0]) / (len(stamps) - 1) < 0.62, stamps
