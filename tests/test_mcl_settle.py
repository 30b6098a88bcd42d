"""When a change of mind of the particle filter is believed: after one sweep of the rival pool
with no far place contesting it and the look-alike search finding none at every update since,
or after ``converged_min_updates`` when the search has no say (rivals off), found a
look-alike, or a far place keeps explaining the scans about as well."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from quadd.config.estimation import MclConfig
from quadd.estimation.mcl import raycast
from quadd.estimation.mcl.filter import ParticleFilter
from quadd.estimation.mcl.likelihood import build_likelihood_field
from quadd.estimation.mcl.params import FilterParams
from quadd.estimation.mcl.rivals import RESEED_LOG_ODDS, RESEED_MIN_AGE, Rivals
from quadd.estimation.mcl.settle import Settling
from quadd.gridmap import FREE, OCCUPIED, GridMap


def room(pillar: bool) -> GridMap:
    """A 6 × 3 m room with 5 cm walls, origin (0, 0); with ``pillar`` a 0.4 m square pillar
    off its centre lines breaks its symmetries."""
    occ = np.full((60, 120), FREE, dtype=np.int8)
    occ[[0, -1], :] = OCCUPIED
    occ[:, [0, -1]] = OCCUPIED
    if pillar:
        occ[8:16, 50:58] = OCCUPIED
    return GridMap(occ, 0.05, (0.0, 0.0, 0.0), "room")


def _scan(grid: GridMap, pose: np.ndarray) -> np.ndarray:
    angles = np.linspace(-2.0, 2.0, 120)
    return raycast.endpoints(raycast.cast(grid, tuple(pose), angles, 5.0), angles, 4.9)


def _converged_after_jump(rivals: bool, look: bool | None) -> tuple[int, FilterParams, int]:
    """The filter tracks pose A, then its particles are moved to pose B (a change of mind of
    3 m, as when the resampling erases the old cluster) and it is fed B's scans without
    motion; at every update where the settling asks for it, the caller's look-alike search
    reports ``look`` (found or not; None: no search). Returns the number of updates (the
    jump's first) until the estimate is converged, the parameters, and the looks made."""
    grid = room(pillar=True)
    field = build_likelihood_field(grid, max_range_m=5.0)
    params = replace(FilterParams.from_config(MclConfig()), rivals=rivals, max_particles=1000)
    pf = ParticleFilter(field, params, np.random.default_rng(3))
    a, b = np.array([1.5, 1.5, 0.0]), np.array([4.5, 1.5, math.pi])  # both see the pillar
    pf.init_pose(a, np.diag([1e-4, 1e-4, 1e-4]), 600)
    for _ in range(params.converged_min_updates + 2):
        pf.update(_scan(grid, a))
        e = pf.estimate()
    assert e.converged and pf.settling.believed
    pf.poses = pf.poses + (b - a)
    looks = 0
    for k in range(1, 3 * params.converged_min_updates):
        pf.predict(np.zeros(3))
        pf.update(_scan(grid, b))
        e = pf.estimate()
        if look is not None and pf.settling.pending:
            looks += 1
            pf.settling.looked(look)
            e = pf.estimate()  # the same update: the count does not move again
        if e.converged:
            assert np.hypot(*(e.pose[:2] - b[:2])) < 0.1
            return k, params, looks
    pytest.fail("never converged at B")


def test_an_uncontested_jump_no_look_alike_contests_holds_for_one_sweep() -> None:
    """The place held before (A, seen from B the room but for the pillar) contests the jump
    until its odds fall below 1/8, which takes a scan or two (one costs at most
    RIVAL_EVIDENCE_FLOOR), and the particles at A hold weight for as long; then one sweep
    of the pool with the set in one tight cluster, and the look finds no look-alike."""
    k, params, looks = _converged_after_jump(rivals=True, look=False)
    assert params.rival_pool_every <= k < params.converged_min_updates
    assert looks == 1  # believed at the first look


def test_a_look_alike_found_makes_the_jump_wait_the_full_count() -> None:
    k, params, looks = _converged_after_jump(rivals=True, look=True)
    assert k == params.converged_min_updates + 1  # the jump's update, then the count
    assert looks == 1  # refused once: no more looks for this jump


def test_without_a_look_or_without_the_search_a_jump_holds_for_the_full_count() -> None:
    k, params, _ = _converged_after_jump(rivals=True, look=None)
    assert k == params.converged_min_updates + 1
    k, params, looks = _converged_after_jump(rivals=False, look=False)
    assert k == params.converged_min_updates + 1 and looks == 0


def test_settling_counts_the_jump_the_sweep_and_the_looks() -> None:
    s = Settling(min_updates=8, sweep_updates=4)
    s.follow(None, True, first=True)  # the first estimate: nothing held yet
    assert s.settled == 0 and s.uncontested == 1
    s.follow(np.array([3.0, 0.0, 0.0]), True)
    assert (s.settled, s.uncontested, s.verdict) == (0, 1, None)
    for _ in range(2):
        s.follow(None, True)
    assert not s.pending and not s.believed
    s.follow(None, True)  # the fourth uncontested update: one sweep
    assert s.swept and s.pending and not s.believed
    s.looked(False)
    assert s.believed and s.pending  # looked at again at every update until the claim
    s.follow(None, False)  # a far place contests it: the sweep starts again
    assert not s.swept and not s.believed
    for _ in range(4):
        s.follow(None, True)
    assert s.settled == 8 and s.believed and not s.pending  # held the full count
    s.follow(np.array([0.0, 2.0, 0.0]), True)  # a new jump forgets the verdict
    assert s.verdict is None and s.settled == 0
    for _ in range(3):
        s.follow(None, True)
    s.looked(True)
    assert not s.pending and not s.believed
    s.looked(False)  # a found look-alike is not undone by a later miss
    assert s.verdict is False and not s.believed
    assert not Settling(8, 0).swept  # no rival search: no early belief


def test_contested_counts_far_places_by_their_scan_or_their_history() -> None:
    grid = room(pillar=True)
    field = build_likelihood_field(grid, max_range_m=5.0)
    r = Rivals(field, 100, 0.5, 60)
    mean = np.array([1.0, 1.0, 0.0])
    best_ll = 50.0
    assert not r.contested(mean, best_ll, 1.0)  # no rival at all
    # far; as good as the best particle on this scan, hopeless by history
    r.poses = np.array([[4.0, 1.0, 0.0]])
    r.ll, r.odds, r.age = np.array([best_ll]), np.array([-30.0]), np.array([10])
    assert r.contested(mean, best_ll, 1.0)
    # the same place worse on this scan than 1/8 of the track (γ·Δℓ below log 1/8)
    r.ll = np.array([best_ll + 2.1 * RESEED_LOG_ODDS / 0.5])
    assert not r.contested(mean, best_ll, 1.0)
    # … but its history says it is a standing hypothesis, once carried long enough
    r.odds = np.array([0.5 * RESEED_LOG_ODDS])
    assert r.contested(mean, best_ll, 1.0)
    r.age = np.array([RESEED_MIN_AGE - 1])
    assert not r.contested(mean, best_ll, 1.0)
    # near the estimate it is the track's own basin, whatever its scores
    r.age = np.array([10])
    r.poses = np.array([[1.3, 1.0, 0.0]])
    assert not r.contested(mean, best_ll, 1.0)
