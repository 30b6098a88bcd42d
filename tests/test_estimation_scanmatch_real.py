"""Scan matcher (eq. 3) on real scans: stamp quirks, a large jump recovered, a failure flagged."""

from __future__ import annotations

import itertools
import math
from functools import cache

import numpy as np
import pytest

from quadd.config.estimation import EstimationConfig, ScanMatchConfig
from quadd.datasets.carmen import read_scans
from quadd.estimation.projection import Projector
from quadd.estimation.scanmatch import MIN_DT_S, make_scan_matcher
from quadd.estimation.transforms import se2_between, se2_compose
from tests.conftest import data_file

FR079 = "fr079/freiburg-079-corrected.log.gz"
INTEL = "intel-lab/intel-corrected.log.gz"
# The corrected logs' poses jitter by about a centimetre; a match is right within this.
TOL_M = 0.04
TOL_RAD = math.radians(1.0)


@cache
def _scans(relpath: str, n: int) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """The first ``n`` scans of a log: level points (N_i, 2) [m], stamps (n,), poses (n, 3)."""
    proj = Projector((0.0,) * 6, (0.0,) * 6, None, EstimationConfig().projection.min_range_m,
                     40.0)
    scans = list(itertools.islice(read_scans(data_file(relpath)), n))
    pts = [proj.project(s.ranges_m, s.angles_rad, 0.0, 0.0, 0.0, s.max_range_m - 0.01).points_m
           for s in scans]
    return (pts, np.array([s.stamp_s for s in scans]),
            np.array([s.pose for s in scans], dtype=np.float64))


def _truth(poses: np.ndarray, i: int, j: int) -> tuple[float, float, float]:
    return se2_between(tuple(poses[i]), tuple(poses[j]))


def _close(res, truth: tuple[float, float, float]) -> None:
    err = se2_between(truth, (res.dx_m, res.dy_m, res.dyaw_rad))
    assert math.hypot(err[0], err[1]) < TOL_M, (res, truth)
    assert abs(err[2]) < TOL_RAD, (res, truth)
    assert not res.failed


# Stamps of scan 12 (fed after scans 0–11 at their own stamps, which set up the velocity):
# backwards, a repeat microseconds after scan 11, a jump of an hour, not a number.
QUIRKS = {
    "backwards": lambda t11: t11 - 0.5,
    "repeat": lambda t11: t11 + 2e-6,
    "jump": lambda t11: t11 + 3600.0,
    "nan": lambda t11: math.nan,
}


@pytest.mark.parametrize("quirk", sorted(QUIRKS))
def test_stamp_quirks_give_no_velocity_prior(quirk: str) -> None:
    pts, stamps, poses = _scans(FR079, 14)
    sm = make_scan_matcher(ScanMatchConfig())
    for k in range(12):
        sm.match(pts[k], float(stamps[k]))
    prev_delta = sm._last_delta.copy()
    bad = QUIRKS[quirk](float(stamps[11]))
    guess, info = sm._prior(None, None, None)  # what the matcher uses without a valid dt
    np.testing.assert_array_equal(guess, prev_delta)  # a starting point only ...
    assert not info.any()  # ... with no information
    res = sm.match(pts[12], bad)
    _close(res, _truth(poses, 11, 12))
    # the next scan, at a normal stamp again, is matched normally
    res = sm.match(pts[13], float(stamps[13]) + (bad - float(stamps[12])
                                                 if math.isfinite(bad) else 0.0))
    _close(res, _truth(poses, 12, 13))


def test_repeated_stamp_is_not_a_confident_standstill() -> None:
    """A stamp repeated within MIN_DT_S once meant dt ≈ 0: a prior of zero motion with
    enormous information. Scans 11 and 12 of fr079 are ~10 cm apart."""
    pts, stamps, poses = _scans(FR079, 13)
    truth = _truth(poses, 11, 12)
    assert math.hypot(truth[0], truth[1]) > 0.05
    sm = make_scan_matcher(ScanMatchConfig())
    for k in range(12):
        sm.match(pts[k], float(stamps[k]))
    res = sm.match(pts[12], float(stamps[11]) + 0.5 * MIN_DT_S)
    _close(res, truth)
    assert np.all(np.linalg.eigvalsh(res.covariance) > 0)


def _moved(points: np.ndarray, jump: tuple[float, float, float]) -> np.ndarray:
    """``points`` as seen from ``jump`` (a pose in their frame): p' = R(−θ)(p − t)."""
    c, s = math.cos(jump[2]), math.sin(jump[2])
    d = points - np.array(jump[:2])
    return np.column_stack((c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]))


@pytest.mark.parametrize("jump", [(1.0, 0.0, math.radians(45.0)),
                                  (-0.5, 0.85, math.radians(-45.0)),
                                  (0.7, -0.7, math.radians(30.0))])
def test_large_jump_between_real_scans_recovered(jump) -> None:
    """A second scan taken 1 m and 45° further on than the log's next scan (no prior: the
    first match has none) is matched to the composed motion."""
    pts, _, poses = _scans(FR079, 2)
    sm = make_scan_matcher(ScanMatchConfig())
    assert sm.match(pts[0], 0.0) is None
    res = sm.match(_moved(pts[1], jump), 0.1)
    assert res.searched
    _close(res, se2_compose(_truth(poses, 0, 1), jump))


def test_unrelated_scans_flag_a_failed_match() -> None:
    """A scan of the Intel lab matched against one of fr079: no pose explains it; the result
    says so and its covariance is large, not a confident small motion."""
    a = _scans(FR079, 1)[0][0]
    b = _scans(INTEL, 1)[0][0]
    sm = make_scan_matcher(ScanMatchConfig())
    sm.match(a, 0.0)
    res = sm.match(b, 0.1)
    assert res.failed and res.degenerate
    assert np.all(np.linalg.eigvalsh(res.covariance) >= 0.99)
    # the failed scan is the new key: the next scan of the same place matches it
    res = sm.match(_scans(INTEL, 2)[0][1], 0.2)
    assert not res.failed


def test_good_matches_skip_the_wide_search() -> None:
    """On consecutive fr079 scans (10 cm apart) the refinement from the constant-velocity
    guess is good: the wide search is the exception, not the common case."""
    pts, stamps, _ = _scans(FR079, 150)
    sm = make_scan_matcher(ScanMatchConfig())
    searched = sum(bool(r is not None and r.searched)
                   for r in (sm.match(p, float(t)) for p, t in zip(pts, stamps, strict=True)))
    assert searched <= 0.1 * len(pts)
