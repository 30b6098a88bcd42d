"""The claim check: a converged estimate is reported only after a history consistent with the
odometry (a one-update collapse onto another place is never reported)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadd.estimation.mcl.claim import ClaimCheck


def check() -> ClaimCheck:
    return ClaimCheck(3, 0.3, math.radians(10.0))


def test_claim_needs_consecutive_converged_updates() -> None:
    g = check()
    verdicts = []
    for k, conv in enumerate([True, True, True, True, False, True, True, True]):
        o = np.array([0.1 * k, 0.0, 0.0])
        verdicts.append(g.update(np.array([5.0 + 0.1 * k, 2.0, 0.0]), conv, o))
    assert verdicts == [False, False, True, True, False, False, False, True]


def test_a_step_the_odometry_does_not_make_restarts_the_count() -> None:
    g = check()
    for k in range(3):
        assert g.update(np.array([1.0 + 0.1 * k, 0.0, 0.0]), True,
                        np.array([0.1 * k, 0.0, 0.0])) == (k == 2)
    # the estimate jumps 2 m while the odometry moves 0.1 m: a collapse elsewhere
    assert not g.update(np.array([3.3, 0.0, 0.0]), True, np.array([0.3, 0.0, 0.0]))
    # … or turns by 180°
    g2 = check()
    for k in range(3):
        g2.update(np.array([0.1 * k, 0.0, 0.0]), True, np.array([0.1 * k, 0.0, 0.0]))
    assert not g2.update(np.array([0.3, 0.0, math.pi]), True, np.array([0.3, 0.0, 0.0]))


def test_a_step_the_odometry_does_not_know_confirms_nothing() -> None:
    """Scan matching along a featureless corridor: the match knows nothing of the motion
    along it (σ 1 m), the estimate follows its guess, and their agreement proves nothing:
    such a step restarts the count, whatever the two poses say."""
    g = check()
    known = np.diag([0.01 ** 2, 0.01 ** 2, 0.001 ** 2])
    along = np.diag([1.0, 0.01 ** 2, 0.001 ** 2])
    turn = np.diag([0.01 ** 2, 0.01 ** 2, math.radians(20.0) ** 2])
    covs = [known, known, known, along, known, known, turn, known, known, known]
    verdicts = [g.update(np.array([1.0 + 0.1 * k, 0.0, 0.0]), True,
                         np.array([0.1 * k, 0.0, 0.0]), odom_cov=c)
                for k, c in enumerate(covs)]
    # as an inconsistent step, an unknown one restarts the count from nothing
    assert verdicts == [False, False, True, False, False, False, False, False, False, True]
    assert g.witnessed(None) and g.witnessed(known)
    assert not g.witnessed(along) and not g.witnessed(turn)


def test_steps_are_compared_in_the_odometry_frame() -> None:
    """The map and odometry frames differ by a rotation: the same motion seen in both is
    consistent."""
    g = check()
    for k in range(4):
        o = np.array([0.2 * k, 0.0, 0.05 * k])
        # map frame = odometry frame rotated by 90° and shifted
        e = np.array([10.0, 0.2 * k, math.pi / 2 + 0.05 * k])
        ok = g.update(e, True, o)
    assert ok and g.streak == 4


def test_reset_and_bad_arguments() -> None:
    g = check()
    for _ in range(3):
        g.update(np.zeros(3), True, np.zeros(3))
    g.reset()
    assert g.streak == 0 and not g.update(np.zeros(3), True, np.zeros(3))
    with pytest.raises(ValueError):
        ClaimCheck(0, 0.3, 0.1)
