"""The claim check in a corridor of repeating doors: a collapse onto a place two doors along
moves exactly as the odometry does, and only the look-alike search withholds its claim."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

from quadd.config.estimation import MclConfig
from quadd.estimation.mcl import aliases, raycast
from quadd.estimation.mcl.aliases import AliasSearch, corridor_axis
from quadd.estimation.mcl.claim import ClaimCheck
from quadd.estimation.mcl.onboard import field_for
from quadd.estimation.mcl.rivals import RIVAL_MISS_LOG_ODDS
from quadd.gridmap import FREE, OCCUPIED, UNKNOWN, GridMap

RES = 0.05
DOOR_EVERY_M = 4.0
SICK_ANGLES = np.linspace(-math.pi / 2, math.pi / 2, 181)
MAX_RANGE_M = 10.0
BEAMS = 60


def corridor(alcove: bool) -> GridMap:
    """An 80 m corridor along x (2 m wide, y ∈ [−1, 1]) with a 1 m door recess 0.6 m deep on
    both sides every :data:`DOOR_EVERY_M`; with ``alcove``, one 3 m alcove 1.5 m deep in the +y
    wall at x = 30 m, the only thing that tells one stretch of it from another."""
    occ = np.full((int(6 / RES), int(80 / RES)), UNKNOWN, np.int8)  # y ∈ [−3, 3], x ∈ [0, 80]

    def free(x0: float, x1: float, y0: float, y1: float) -> None:
        occ[int((y0 + 3) / RES):int((y1 + 3) / RES), int(x0 / RES):int(x1 / RES)] = FREE

    free(0.5, 79.5, -1.0, 1.0)
    for x in np.arange(2.0, 78.0, DOOR_EVERY_M):
        free(x, x + 1.0, -1.6, 1.6)
    if alcove:
        free(28.5, 31.5, 1.0, 2.5)
    # walls one cell thick around the free space, unknown beyond (as a map built from scans)
    near = ndimage.binary_dilation(occ == FREE, structure=np.ones((3, 3), dtype=bool))
    occ[near & (occ != FREE)] = OCCUPIED
    return GridMap(occ, RES, (0.0, -3.0, 0.0), "corridor")


def walk(grid: GridMap, start_m: float = 22.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """(beams (60, 2) level frame, true pose (3,)) of 20 scans 1 m apart along the corridor's
    centre line from x = ``start_m``, heading +x (the odometry is the true pose here)."""
    out = []
    for x in np.arange(start_m, start_m + 20.0, 1.0):
        pose = np.array([x, 0.0, 0.0])
        r = raycast.cast(grid, (x, 0.0, 0.0), SICK_ANGLES, MAX_RANGE_M)
        pts = raycast.endpoints(r, SICK_ANGLES, MAX_RANGE_M)
        idx = np.linspace(0, pts.shape[0] - 1, BEAMS).round().astype(np.int64)
        out.append((pts[idx], pose))
    return out


def claims(check: ClaimCheck, scans: list[tuple[np.ndarray, np.ndarray]],
           offset: np.ndarray) -> list[bool]:
    """The check's verdicts for an estimate ``offset`` from the truth at every scan (its
    steps are the odometry's: every update is converged and consistent)."""
    return [check.update(pose + offset, True, pose, beams) for beams, pose in scans]


def search(grid: GridMap) -> AliasSearch:
    cfg = MclConfig()
    return AliasSearch(field_for(cfg, grid), cfg.likelihood_exponent, cfg.inlier_distance_m)


def test_a_collapse_two_doors_along_is_never_claimed() -> None:
    grid = corridor(alcove=False)
    scans = walk(grid)
    wrong = np.array([2 * DOOR_EVERY_M, 0.0, 0.0])  # 8 m off, the scans explained as well
    # the steps alone cannot tell: the old check claims the wrong pose at the third update
    assert claims(ClaimCheck(3, 0.3, math.radians(10.0)), scans, wrong)[2:] == [True] * 18
    check = ClaimCheck(3, 0.3, math.radians(10.0), search(grid), history=20)
    assert not any(claims(check, scans, wrong))
    # what withheld it: a place along the corridor that explains all the remembered scans
    assert check.alias is not None and check.alias.log_odds >= math.log(1 / 8)
    assert abs(check.alias.pose[1]) < 0.3
    assert np.hypot(*(check.alias.pose[:2] - (scans[-1][1] + wrong)[:2])) > 1.0


def test_a_distinctive_place_in_the_history_lets_the_true_pose_be_claimed() -> None:
    grid = corridor(alcove=True)
    # the walk starts 1.5 m before the alcove: all but the claim's first two updates see it
    check = ClaimCheck(3, 0.3, math.radians(10.0), search(grid), history=20)
    verdicts = claims(check, walk(grid, start_m=27.0), np.zeros(3))
    # no place along the corridor, nor the corridor walked the other way, explains the
    # scans that saw it
    assert verdicts[2:] == [True] * 18 and check.alias is None
    # the same walk in the corridor without it: the true pose is not claimed either (every
    # stretch looks the same; the honest answer is "not converged")
    plain = corridor(alcove=False)
    check = ClaimCheck(3, 0.3, math.radians(10.0), search(plain), history=20)
    assert not any(claims(check, walk(plain, start_m=27.0), np.zeros(3)))


def test_the_axis_of_a_corridor_scan_is_the_corridor() -> None:
    grid = corridor(alcove=False)
    beams, pose = walk(grid)[0]
    axis = corridor_axis(beams + pose[:2])
    assert axis is not None and abs(axis[0]) > math.cos(math.radians(2.0))
    assert corridor_axis(np.zeros((1, 2))) is None


def test_scans_a_candidate_does_not_explain_give_it_no_credit(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """After a kidnap the remembered scans before it are of another place: moved back by the
    odometry, neither the estimate nor a candidate explains them, and one beating the other
    there by chance is no evidence. Here the first 8 of 20 scans end in the open (the
    corridor seen 40 % narrower: no pose in it explains them); the last 12 saw the alcove
    or the stretch after it."""
    grid = corridor(alcove=True)
    scans = walk(grid, start_m=26.0)
    kidnapped = [(np.column_stack([b[:, 0], 0.6 * b[:, 1]]), p) for b, p in scans[:8]]
    history = kidnapped + scans[8:]
    truth = scans[-1][1]
    s = search(grid)
    assert s.best(truth, history) is None
    # with credit wherever a candidate scores better, a place 24 m back gathers enough
    # of it on those scans to pass for a look-alike
    monkeypatch.setattr(aliases, "CREDIT_FIT", 0.0)
    found = s.best(truth, history)
    assert found is not None and found.log_odds >= math.log(1 / 8)
    assert np.hypot(*(found.pose[:2] - truth[:2])) > 10.0


def test_one_scan_weighs_a_candidate_within_the_floor_a_miss_more() -> None:
    """A glitch of either pose costs or credits at most the floor; a miss (the candidate
    far worse than the estimate on a scan, as the place held before a kidnap is on every
    scan since) costs half of it, as it costs a rival; no credit on a scan the candidate
    does not explain itself."""
    dll = np.array([-100.0, -5.0, -1.0, 3.0, 3.0])
    fit = np.array([1.0, 1.0, 1.0, 1.0, 0.2])
    np.testing.assert_array_equal(aliases.scan_evidence(dll, fit, -2.0),
                                  [RIVAL_MISS_LOG_ODDS / 2, -2.0, -1.0, 2.0, 0.0])
