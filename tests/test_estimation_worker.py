"""The estimation worker in a small daemon, and replay of its recorded flight bit for bit."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import sys

import numpy as np
import pytest

from quadd import config as cfg_mod
from quadd.bus import Bus
from quadd.clock import ManualClock
from quadd.config.estimation import EstimationConfig, ScanMatchConfig
from quadd.daemon import Daemon
from quadd.estimation.altitude import GRAVITY_MPS2
from quadd.estimation.replay import replay
from quadd.estimation.transforms import rot_zyx, se3_from_xyzrpy
from quadd.estimation.worker import EstimationWorker
from quadd.logsetup import configure
from quadd.msg.sensors import ImuSample, LaserScan
from quadd.msg.state import Odometry, PlanarScan
from quadd.topics import TOPICS
from tests.test_estimation_rooms import URG_ANGLES, raycast, room_segments

IMU_DT_S = 0.01
SCAN_EVERY = 10
SECONDS = 3.0
BOX_M = 0.3  # an object under the mirror beams between 1.2 s and 2.0 s


def _truth(t: float) -> dict[str, float]:
    return {"x": 0.3 * t, "y": 0.05 * t, "yaw": 0.4 * t, "z": 1.0 + 0.05 * math.sin(t),
            "roll": 0.03 * math.sin(2 * t), "pitch": -0.02 * math.cos(3 * t)}


def _mirror_ranges(cfg: EstimationConfig, s: dict[str, float], surface: float) -> np.ndarray:
    p = cfg.projection
    r_li = rot_zyx(s["roll"], s["pitch"], 0.0)
    r_im, t_im = se3_from_xyzrpy(p.imu_to_mirror)
    a = URG_ANGLES[p.mirror_first_beam:p.mirror_last_beam + 1]
    d = np.stack((np.cos(a), np.sin(a), np.zeros_like(a)), 1) @ (r_li @ r_im).T
    oz = s["z"] + (r_li @ t_im)[2] - surface
    return -oz / d[:, 2]


def _flight(cfg: EstimationConfig):
    """(ImuSample, LaserScan | None) per IMU tick of the synthetic flight."""
    rng = np.random.default_rng(11)
    segs = room_segments()
    out = []
    scan_seq = 0
    for k in range(int(SECONDS / IMU_DT_S)):
        t = k * IMU_DT_S
        s = _truth(t)
        acc = rot_zyx(s["roll"], s["pitch"], 0.0).T @ np.array([0, 0, GRAVITY_MPS2])
        acc = acc - 0.05 * math.sin(t) * np.array([0, 0, 1.0]) + rng.normal(0, 0.02, 3)
        imu = ImuSample(stamp=t, seq=k, acc_mps2=tuple(float(v) for v in acc),
                        gyro_radps=(0.0, 0.0, 0.4), mag=(1.0, 0.0, 0.0), roll_rad=s["roll"],
                        pitch_rad=s["pitch"], yaw_rad=math.remainder(s["yaw"], 2 * math.pi))
        scan = None
        if k % SCAN_EVERY == 5:
            r = raycast(segs, (s["x"], s["y"], s["yaw"]), URG_ANGLES).astype(np.float32)
            r = r + rng.normal(0, 0.005, r.shape).astype(np.float32) * (r > 0)
            surface = BOX_M if 1.2 <= t < 2.0 else 0.0
            p = cfg.projection
            r[p.mirror_first_beam:p.mirror_last_beam + 1] = _mirror_ranges(cfg, s, surface)
            scan = LaserScan(stamp=t, seq=scan_seq, ranges_m=r, angles_rad=URG_ANGLES)
            scan_seq += 1
        out.append((imu, scan))
    return out


class _Feeder:
    name, critical, required, stage = "feeder", False, False, "main"

    def __init__(self, flight, done: asyncio.Event, paced: bool = True) -> None:
        self.flight, self.done, self.paced = flight, done, paced

    async def run(self, ctx) -> None:
        held = None
        planar = ctx.bus.latest("laser.planar", PlanarScan)
        last = None  # the seq of the last scan published
        for k, (imu, scan) in enumerate(self.flight):
            ctx.bus.publish("imu.sample", imu)
            if scan is not None and scan.seq % 4 == 2:
                held = scan  # published late, together with the next one: it is skipped
            elif scan is not None:
                # the thread is done with the previous scan first, however slow the host:
                # the skips are the held scans' (newest scan wins), never a busy machine's
                async with asyncio.timeout(30):
                    while self.paced and last is not None and (planar.value is None
                                                or planar.value.scan_seq != last):
                        await planar.wait_newer(planar.generation)
                if held is not None:
                    ctx.bus.publish("laser.scan", held)
                    held = None
                ctx.bus.publish("laser.scan", scan)
                last = scan.seq
            # Bursts: mostly one loop tick per sample, with a pause now and then.
            await asyncio.sleep(0.003 if k % 15 == 0 else 0)
        self.done.set()
        await asyncio.Event().wait()


async def _record(cfg: EstimationConfig):
    # a `main()` run earlier in this process may have bound the log to a closed, captured stderr
    configure(level="warning", stream=sys.stderr)
    bus = Bus(TOPICS)
    records: list = []
    bus.tap(lambda t, m: records.append((t, m)))
    flight = _flight(cfg)
    fed = asyncio.Event()
    worker = EstimationWorker(cfg)
    daemon = Daemon([worker, _Feeder(flight, fed)], bus, ManualClock(), handle_signals=False)
    last_scan = max(s.seq for _, s in flight if s is not None and s.seq % 4 != 2)
    planar = bus.latest("laser.planar", PlanarScan)
    async with asyncio.timeout(30):
        task = asyncio.create_task(daemon.run())
        await fed.wait()
        gen = 0
        while planar.value is None or planar.value.scan_seq != last_scan:
            await planar.wait_newer(gen)
            gen = planar.generation
        await asyncio.sleep(0)  # the floor/odometry of the last scan are published together
        daemon.request_stop()
        assert await task == 0
    return records, daemon.contexts["estimation"].counters


@pytest.fixture(scope="module")
def recorded_flight():
    cfg = EstimationConfig()
    return cfg, asyncio.run(_record(cfg))


def test_worker_outputs(recorded_flight) -> None:
    _cfg, (records, counters) = recorded_flight
    by = {}
    for t, m in records:
        by.setdefault(t, []).append(m)
    assert counters["scans"] == len(by["laser.planar"]) >= 10
    assert counters["scans_skipped"] > 0  # newest scan wins: a held scan is replaced
    assert counters["scans"] + counters["scans_skipped"] == len(by["laser.scan"])
    heights = by["state.height"]
    assert len(heights) > 250  # IMU-rate prediction plus scan-rate updates
    # the box under the mirror never pulls the height down
    for h in heights[50:]:
        assert h.z_m == pytest.approx(_truth(h.stamp)["z"], abs=0.05)
    assert any(h.level_change for h in heights)
    odo: Odometry = by["state.odometry"][-1]
    truth = _truth(odo.stamp)
    first = _truth(by["laser.planar"][0].stamp)
    yaw_moved = odo.yaw_rad
    assert yaw_moved == pytest.approx(truth["yaw"] - first["yaw"], abs=0.02)
    assert all(p.attitude_valid for p in by["laser.planar"])
    assert all(p.points_m.shape[1] == 2 for p in by["laser.planar"])


def test_replay_is_bit_identical(recorded_flight) -> None:
    cfg, (records, _) = recorded_flight
    report = replay(records, cfg)
    assert report.scans_replayed > 0
    for t, c in report.topics.items():
        assert c.compared > 0, t
        assert c.ok, (t, c)
    assert report.ok


def test_replay_with_another_config_differs(recorded_flight) -> None:
    cfg, (records, _) = recorded_flight
    other = dataclasses.replace(cfg, scanmatch=ScanMatchConfig(voxel_m=0.08))
    report = replay(records, other)
    assert not report.ok
    assert not report.topics["state.odometry"].ok
    assert report.topics["state.odometry"].max_abs_diff > 0


@pytest.mark.parametrize("version", [1, 2])
def test_replay_from_a_flight_log_file(recorded_flight, tmp_path, version, capsys) -> None:
    """Both log versions: version 1 (records back to back), version 2 (framed records)."""
    from quadd.cli import main
    from quadd.link.codec import encode, encode_config
    from quadd.link.flightlog import read_config, read_messages
    from quadd.link.logread import MAGIC, frame

    cfg, (records, _) = recorded_flight
    table = cfg_mod.as_table(cfg_mod.Config(estimation=cfg))
    path = tmp_path / "flight.qlog"
    wrap = frame if version == 2 else bytes
    with path.open("wb") as f:
        f.write((MAGIC if version == 2 else b"") + wrap(encode_config(table, 0.0)))
        for t, m in records:
            f.write(wrap(encode(t, m)))
    loaded = cfg_mod.from_table(read_config(path)).estimation
    assert loaded == cfg
    report = replay(read_messages(path), loaded)
    assert report.ok, report.topics
    assert main(["replay", str(path)]) == 0
    assert "bit-identical" in capsys.readouterr().out


def test_gyro_yaw_increment_between_scan_stamps() -> None:
    """∫ψ̇ dt over the IMU history between two stamps: exact for a linear rate (trapezoids),
    the body rate mapped through roll, None across a gap or outside the history."""
    from quadd.estimation.imuhistory import ImuHistory, yaw_rate
    from quadd.msg.sensors import ImuSample

    hist = ImuHistory()
    for k in range(200):  # 100 Hz, yaw rate 0.2 + 0.5·t rad/s, level
        t = 0.01 * k
        hist.add(ImuSample(stamp=t, seq=k, acc_mps2=(0.0, 0.0, 9.81),
                           gyro_radps=(0.0, 0.0, 0.2 + 0.5 * t), mag=(1.0, 0.0, 0.0),
                           roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.0))
    t0, t1 = 0.123, 0.456
    expect = 0.2 * (t1 - t0) + 0.25 * (t1 ** 2 - t0 ** 2)
    assert hist.yaw_increment(t0, t1, 0.1) == pytest.approx(expect, rel=1e-9)
    assert hist.yaw_increment(-0.5, 0.5, 0.1) is None  # before the first sample
    assert hist.yaw_increment(1.0, 2.5, 0.1) is None  # after the last
    assert hist.yaw_increment(0.5, 0.4, 0.1) is None  # not forward
    assert hist.yaw_increment(0.1, 0.5, 0.005) is None  # samples 10 ms apart: a "gap"
    # rolled 90°: the body y rate is the yaw rate
    assert yaw_rate((0.0, 0.3, 0.0), math.pi / 2, 0.0) == pytest.approx(0.3)
    assert yaw_rate((0.0, 0.0, 0.3), 0.0, math.radians(60)) == pytest.approx(0.6)


def test_the_history_attitude_is_the_interpolation_over_all_its_samples() -> None:
    """The look-up from the two samples around a stamp equals attitude_at over the whole
    history (yaw through its unit vector), at the ends, inside a gap and across ±π."""
    from quadd.estimation.imuhistory import ImuHistory
    from quadd.estimation.projection import attitude_at
    from quadd.msg.sensors import ImuSample

    rng = np.random.default_rng(4)
    hist = ImuHistory(maxlen=64)
    stamps = np.cumsum(rng.uniform(0.005, 0.015, 100))
    stamps[60:] += 0.3  # a gap in the stream
    for k, t in enumerate(stamps):
        hist.add(ImuSample(stamp=float(t), seq=k, acc_mps2=(0.0, 0.0, 9.81),
                           gyro_radps=(0.0, 0.0, 0.0), mag=(1.0, 0.0, 0.0),
                           roll_rad=float(rng.normal(0, 0.1)),
                           pitch_rad=float(rng.normal(0, 0.1)),
                           yaw_rad=float(rng.choice([-1.0, 1.0]) * rng.uniform(3.0, math.pi))))
    kept = list(hist.samples)  # the newest 64
    st = [m.stamp for m in kept]
    for t in [st[0] - 0.2, st[0] - 0.01, *rng.uniform(st[0], st[-1], 200), st[-1] + 0.01,
              st[-1] + 0.2, *st[:3]]:
        got = hist.attitude(float(t), 0.05)
        rp = attitude_at(st, [m.roll_rad for m in kept], [m.pitch_rad for m in kept], t, 0.05)
        cs = attitude_at(st, [math.cos(m.yaw_rad) for m in kept],
                         [math.sin(m.yaw_rad) for m in kept], t, 0.05)
        want = None if rp is None or cs is None else (*rp, math.atan2(cs[1], cs[0]))
        assert got == want


async def test_a_pipeline_failing_on_every_scan_fails_the_component() -> None:
    """One bad scan is counted and skipped; consecutive failures go to the supervisor."""
    from quadd.config.daemon import DaemonConfig
    from quadd.estimation.worker import MAX_CONSECUTIVE_SCAN_ERRORS, make_core

    cfg = EstimationConfig()

    def broken_core():
        core = make_core(cfg)

        def process(job):
            raise ValueError("broken matcher")

        core.process = process  # type: ignore[method-assign]
        return core

    flight = _flight(cfg)
    bus = Bus(TOPICS)
    worker = EstimationWorker(cfg, core_factory=broken_core)
    fed = asyncio.Event()
    daemon = Daemon([worker, _Feeder(flight * 3, fed, paced=False)], bus, ManualClock(),
                    DaemonConfig(backoff_min_s=0.001, backoff_max_s=0.001, storm_restarts=100),
                    handle_signals=False)
    async with asyncio.timeout(30):
        task = asyncio.create_task(daemon.run())
        while daemon.contexts.get("estimation") is None or \
                daemon.contexts["estimation"].counters.get("restarts", 0) < 1:
            await asyncio.sleep(0.005)
        daemon.request_stop()
        assert await task == 0
    counters = daemon.contexts["estimation"].counters
    assert counters["scan_errors"] >= MAX_CONSECUTIVE_SCAN_ERRORS


def test_replay_tolerates_the_log_ending_before_the_worker_caught_up(recorded_flight) -> None:
    """The daemon stopped with IMU samples recorded but not yet processed: replay yields a few
    heights more at the end — that is the log ending, not a difference. A height missing in
    the middle is one."""
    cfg, (records, _) = recorded_flight
    heights = [i for i, (t, _m) in enumerate(records) if t == "state.height"]
    tail_cut = [r for i, r in enumerate(records) if i not in heights[-2:]]
    report = replay(tail_cut, cfg)
    assert report.ok and report.topics["state.height"].not_reached == 2
    middle_cut = [r for i, r in enumerate(records) if i != heights[len(heights) // 2]]
    assert not replay(middle_cut, cfg).ok
