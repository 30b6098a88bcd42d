"""A third-party SCIP 2.0 client (PyPI ``hokuyolx``) reads ``quadd emulate hokuyo --tcp``, and
a plain pyserial client reads ``quadd emulate hokuyo --pty`` (scip2.md §9)."""

from __future__ import annotations

import contextlib
import math
import os
import select
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import serial

from quadd.drivers import scip2
from quadd.sim.sources import RectangularRoom

hokuyolx = pytest.importorskip("hokuyolx")

#: Wall-clock limit for the emulator process to start and print its address [s].
START_TIMEOUT_S = 20.0


@contextlib.contextmanager
def emulator(*args: str):
    """``quadd emulate hokuyo ARGS`` as a process; yields its first stdout line."""
    proc = subprocess.Popen([sys.executable, "-m", "quadd", "emulate", "hokuyo", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], START_TIMEOUT_S)
        assert ready, "emulator printed nothing"
        line = proc.stdout.readline().decode().strip()
        assert line, proc.stderr.read().decode()
        yield line
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            rc = proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
            raise
        assert rc == 0, proc.stderr.read().decode()


def expected_mm(model: str, start: int, end: int) -> np.ndarray:
    """What the standalone emulator's static room gives for steps ``start…end`` [mm]."""
    ares, afrt, dmax, no_echo = (1024, 384, 5600, 0) if model == "URG-04LX" else (
        1440, 540, 60000, 1)
    angles = (np.arange(start, end + 1) - afrt) * 2 * math.pi / ares
    mm = np.round(RectangularRoom().ranges(0.0, angles) * 1000.0)
    return np.where(mm > dmax, no_echo, mm)  # beyond DMAX: the model's no-echo code (§5)


@pytest.mark.parametrize("model", ["URG-04LX", "UTM-30LX"])
def test_hokuyolx_reads_quadd_emulate_tcp(model):
    with emulator("--tcp", "127.0.0.1:0", "--model", model) as addr:
        host, port = addr.rsplit(":", 1)
        laser = hokuyolx.HokuyoLX(addr=(host, int(port)), tsync=False, info=True,
                                  activate=True, convert_time=False, timeout=5)
        try:
            amin, amax = (44, 725) if model == "URG-04LX" else (0, 1080)
            assert (laser.amin, laser.amax, laser.model) == (amin, amax, model)
            _ts, ranges = laser.get_dist()  # GD AMIN..AMAX
            want = expected_mm(model, amin, amax)
            assert ranges.shape == want.shape
            np.testing.assert_array_equal(ranges, want)
            stamps = []
            got = 0
            for scan, t, remaining in laser.iter_dist(scans=3):  # MD … 03
                np.testing.assert_array_equal(scan, want)
                stamps.append(t)
                assert remaining == 2 - got
                got += 1
            assert got == 3
            period_ms = 100 if model == "URG-04LX" else 25
            assert np.all(np.diff(stamps) == period_ms)
            v = laser.version()
            assert v["PROT"] == "SCIP 2.0"
            laser.standby()  # QT
        finally:
            laser.close()


def test_pyserial_client_reads_quadd_emulate_pty():
    with emulator("--pty") as path:
        assert os.path.exists(path)
        with serial.serial_for_url(path, timeout=2) as port:
            p = scip2.ReplyParser()
            port.write(b"PP\n")
            replies: list[scip2.Reply] = []
            deadline = time.monotonic() + 5
            while not replies and time.monotonic() < deadline:
                replies += p.feed(port.read(port.in_waiting or 1))
            (pp,) = replies
            g = scip2.Geometry.from_info(scip2.parse_info(pp))
            assert (g.model, g.amin, g.amax) == ("URG-04LX", 44, 725)
            port.write(b"GD0044072500\n")  # laser still off
            replies = []
            while not replies and time.monotonic() < deadline:
                replies += p.feed(port.read(port.in_waiting or 1))
            assert replies[0].status == b"10"
