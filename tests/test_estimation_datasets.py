"""CARMEN / BreezySLAM readers and the TUM trajectory tools."""

from __future__ import annotations

import gzip
import itertools
import math

import numpy as np
import pytest

from quadd.datasets.carmen import LogFormatError, read_breezyslam, read_scans
from tests.conftest import data_file

FLASER = "FLASER 4 1.0 2.0 3.0 81.91 0.5 0.25 0.1 0.5 0.25 0.1 12.5 host 12.6\n"
ROBOTLASER = (
    "ROBOTLASER1 0 -1.5 3.0 0.01 30.0 0.1 0 3 1.0 1.5 2.0 0 "
    "0.6 0.2 0.3 0.5 0.2 0.3 0 0 0 0 0 7.25 host 7.3\n"
)


def test_flaser_line(tmp_path) -> None:
    p = tmp_path / "a.log"
    p.write_text("# comment\nPARAM robot_front_laser_max 80.0 0 h 0\nODOM 1 2 3 0 0 0 1 h 1\n"
                 + FLASER)
    (s,) = read_scans(p)
    assert s.stamp_s == 12.5
    assert s.pose == (0.5, 0.25, 0.1)
    assert s.max_range_m == 80.0
    # as a sensor_msgs/LaserScan carries them: float32 ranges
    np.testing.assert_array_equal(s.ranges_m, np.float32([1.0, 2.0, 3.0, 81.91]))
    assert s.angles_rad[0] == pytest.approx(-math.pi / 2)
    assert s.line == 4


def test_robotlaser_line_gz(tmp_path) -> None:
    p = tmp_path / "b.log.gz"
    with gzip.open(p, "wt") as f:
        f.write(ROBOTLASER)
    (s,) = read_scans(p)
    assert s.stamp_s == 7.25
    assert s.pose == (0.5, 0.2, 0.3)
    assert s.max_range_m == 30.0
    np.testing.assert_allclose(s.angles_rad, [-1.5, -1.49, -1.48])


def test_bad_line_names_file_and_line(tmp_path) -> None:
    p = tmp_path / "c.log"
    p.write_text(FLASER + "FLASER 4 1.0 oops\n")
    with pytest.raises(LogFormatError, match=r"c\.log:2"):
        list(read_scans(p))
    p.write_text(FLASER.replace(" 12.5 ", " inf "))
    with pytest.raises(LogFormatError, match=r"c\.log:1: bad FLASER line: bad stamp 'inf'"):
        list(read_scans(p))


def test_fr079_real_log() -> None:
    scans = list(read_scans(data_file("fr079/freiburg-079-corrected.log.gz")))
    assert len(scans) == 4791  # SOURCE.md: 4791 FLASER lines
    assert all(s.ranges_m.shape == (360,) for s in scans[:50])
    assert math.degrees(scans[0].angles_rad[-1] - scans[0].angles_rad[0]) == pytest.approx(179.5)
    assert all(b.stamp_s > a.stamp_s for a, b in itertools.pairwise(scans))


def test_breezyslam_real_log() -> None:
    scans = list(read_breezyslam(data_file("breezyslam-urg04lx/exp1.dat")))
    assert len(scans) == 756  # SOURCE.md: 756 scans over 74.6 s
    assert scans[-1].stamp_s - scans[0].stamp_s == pytest.approx(74.6, abs=0.05)
    assert scans[0].ranges_m.shape == (682,)
    assert scans[0].pose is None
    span = math.degrees(scans[0].angles_rad[-1] - scans[0].angles_rad[0])
    assert span == pytest.approx(239.4, abs=0.1)
