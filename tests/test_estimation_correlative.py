"""The wide correlative search: its grid, its branch and bound, its floor."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadd.estimation.correlative import QUANT, SearchWindow, _mean, reference_grid, search
from quadd.estimation.transforms import se2_between
from tests.test_estimation_rooms import URG_ANGLES, raycast, room_segments, scan_points

WINDOW = SearchWindow(1.0, math.radians(45.0), math.radians(1.0), 0.1, 0.1, 4, 128)


def _room_pair(p1: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    segs = room_segments()
    p0 = (0.0, 0.0, 0.0)
    return (scan_points(raycast(segs, p0, URG_ANGLES), URG_ANGLES),
            scan_points(raycast(segs, p1, URG_ANGLES), URG_ANGLES))


def test_search_finds_a_large_jump() -> None:
    p1 = (0.6, -0.5, math.radians(35.0))
    ref, cur = _room_pair(p1)
    grid = reference_grid(ref, WINDOW)
    found = search(grid, cur, (0.0, 0.0, 0.0), WINDOW)
    truth = se2_between((0.0, 0.0, 0.0), p1)
    assert math.hypot(found.pose[0] - truth[0], found.pose[1] - truth[1]) < 0.15
    assert abs(found.pose[2] - truth[2]) < math.radians(2.0)
    assert found.score > 0.7
    assert not found.floored
    # the grid scores a pose as the search does (the likelihood quantized to 1/255)
    assert abs(grid.score(cur, np.array(found.pose)) - found.score) < 0.02
    # the truth explains the scan at least about as well as the search's cell-centred pose
    assert grid.score(cur, np.array(truth)) > found.score - 0.1


def test_floor_prunes_and_says_nothing_better_was_found() -> None:
    ref, cur = _room_pair((0.3, 0.2, math.radians(10.0)))
    grid = reference_grid(ref, WINDOW)
    free = search(grid, cur, (0.0, 0.0, 0.0), WINDOW)
    floored = search(grid, cur, (0.0, 0.0, 0.0), WINDOW, floor=free.score + 0.01)
    assert floored.floored
    assert floored.score <= free.score
    assert floored.evaluated < free.evaluated
    # a floor below the best changes nothing
    low = search(grid, cur, (0.0, 0.0, 0.0), WINDOW, floor=free.score - 0.2)
    assert not low.floored
    assert low.pose == free.pose


def test_a_candidates_sum_holds_any_number_of_points() -> None:
    # sums of up to 257 full cells fit the 16-bit accumulator; more take the 32-bit one
    level = np.full((4, 4), QUANT, dtype=np.uint8)
    for n in (1, 257, 258, 1000):
        assert np.array_equal(_mean(level, np.full((2, 3, n), 5, dtype=np.intp)),
                              np.ones((2, 3)))


def test_a_point_or_guess_that_is_not_finite_is_refused_at_once() -> None:
    """A NaN point's cell is no cell of the grid (NaN passes the clip): the search refuses it
    rather than read outside the grid (the unchecked lookups would spin on such an index)."""
    ref, cur = _room_pair((0.3, 0.1, 0.2))
    grid = reference_grid(ref, WINDOW)
    bad = cur.copy()
    bad[3, 0] = math.nan
    for points, guess in ((bad, (0.0, 0.0, 0.0)), (cur, (math.nan, 0.0, 0.0)),
                          (cur, (0.0, 0.0, math.inf))):
        with pytest.raises(ValueError, match="not finite"):
            search(grid, points, guess, WINDOW)
