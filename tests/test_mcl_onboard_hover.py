"""A converged filter keeps updating while the vehicle hovers (``update_max_interval_s``).

A hovering vehicle travels less than ``update_min_d_m`` / turns less than ``update_min_a_rad``
for as long as it hovers, while the reported pose is carried by scan-matching odometry that
random-walks: without time-based updates the reported yaw drifts with it. A track lost while
hovering updates by time too: without motion it would never settle again.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from quadd.config.estimation import MclConfig
from quadd.estimation.mcl.onboard import OnboardLocalizer, field_for
from quadd.gridmap import load_map
from tests.test_mcl_synthetic import LAB_FLIGHT, SCAN_PERIOD_S, Flight, path, pose_error

#: The hover after the flight [s]: 15 s of odometry yaw noise (0.2° per scan) walks ≈ 2.4°.
HOVER_S = 15.0


@pytest.fixture(scope="module")
def yujin():
    grid = load_map()
    return grid, field_for(MclConfig(), grid)


def _hover_run(yujin, interval_s: float) -> tuple[int, float]:
    """(filter updates during the hover, mean |yaw error| over its second half [deg])."""
    grid, field = yujin
    flown = path(LAB_FLIGHT[:3])
    hover = np.repeat(flown[-1:], int(HOVER_S / SCAN_PERIOD_S), axis=0)
    poses = np.vstack([flown, hover])
    cfg = replace(MclConfig(), seed=3, update_max_interval_s=interval_s)
    loc = OnboardLocalizer(cfg, grid, field=field)
    before = None
    errs = []
    for k, truth, msg in Flight(grid, poses, seed=4).run(loc):
        if k < len(flown):
            continue
        if before is None:
            assert msg is not None and msg.converged, "the flight did not converge"
            before = loc.updates
        errs.append(math.degrees(pose_error(truth, msg)[1]))
    assert before is not None
    return loc.updates - before, float(np.mean(errs[len(errs) // 2:]))


def test_hover_keeps_updating_and_holds_the_yaw(yujin):
    n_on, yaw_on = _hover_run(yujin, 1.0)
    n_off, yaw_off = _hover_run(yujin, 0.0)
    print(f"hover {HOVER_S:.0f} s: {n_on} updates, mean yaw error {yaw_on:.2f}° over its "
          f"second half (off: {n_off} updates, {yaw_off:.2f}°)")
    assert n_on >= HOVER_S - 2  # about one per second
    assert n_off <= 2  # the travel/turn thresholds alone do not fire while hovering
    assert yaw_on < 1.0  # bounded by the updates …
    assert yaw_off > 1.5 * yaw_on  # … where the odometry alone walks off


def test_a_track_lost_while_hovering_settles_again(yujin):
    """A filter that converged and then lost its track at the end of the flight (its cloud
    spread to σ 0.5 m about the pose, the settling count restarted) keeps updating by time
    while the vehicle hovers, and settles and claims the pose again without any motion."""
    grid, field = yujin
    flown = path(LAB_FLIGHT[:3])
    hover_from = len(flown)
    hover = np.repeat(flown[-1:], int(20.0 / SCAN_PERIOD_S), axis=0)
    loc = OnboardLocalizer(replace(MclConfig(), seed=3), grid, field=field)
    lose_at = hover_from - 5  # 0.25 m before the end: the flight's last updates see the loss
    lost = reclaimed = None
    for k, truth, msg in Flight(grid, np.vstack([flown, hover]), seed=4).run(loc):
        if k == lose_at:
            assert msg is not None and msg.converged, "the flight did not converge"
            est = loc.estimate
            assert est is not None
            loc.filter.init_pose(est.pose, np.diag([0.5 ** 2, 0.5 ** 2, 0.2 ** 2]),
                                 loc.cfg.max_particles)
        elif k == hover_from:
            assert msg is not None and not msg.converged, "the loss did not show"
            lost = loc.updates
        elif lost is not None and msg is not None and msg.converged:
            reclaimed = (k - hover_from) * SCAN_PERIOD_S, pose_error(truth, msg)[0]
            break
    assert lost is not None
    assert reclaimed is not None, f"not converged again after {loc.updates - lost} updates"
    print(f"converged again {reclaimed[0]:.1f} s into the hover, {loc.updates - lost} "
          f"updates, error {reclaimed[1]:.3f} m")
    assert reclaimed[1] < 0.1
