"""When a change of mind of the particle filter is believed: after one sweep of the rival pool
with no far place contesting it, or after ``converged_min_updates`` when the search has no
say (rivals off) or keeps finding a place that explains the scans about as well."""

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


def _converged_after_jump(pillar: bool, rivals: bool) -> tuple[int, FilterParams]:
    """The filter tracks pose A, then its particles are moved to pose B (a change of mind of
    3 m, as when the resampling erases the old cluster) and it is fed B's scans without
    motion: the number of updates (the jump's first) until its estimate is converged."""
    grid = room(pillar)
    field = build_likelihood_field(grid, max_range_m=5.0)
    params = replace(FilterParams.from_config(MclConfig()), rivals=rivals, max_particles=1000)
    pf = ParticleFilter(field, params, np.random.default_rng(3))
    a, b = np.array([1.5, 1.5, 0.0]), np.array([4.5, 1.5, math.pi])  # both see the pillar
    pf.init_pose(a, np.diag([1e-4, 1e-4, 1e-4]), 600)
    for _ in range(params.converged_min_updates + 2):
        pf.update(_scan(grid, a))
        e = pf.estimate()
    assert e.converged and pf.settled > params.converged_min_updates
    pf.poses = pf.poses + (b - a)
    for k in range(1, 3 * params.converged_min_updates):
        pf.predict(np.zeros(3))
        pf.update(_scan(grid, b))
        e = pf.estimate()
        if e.converged:
            assert np.hypot(*(e.pose[:2] - b[:2])) < 0.1
            return k, params
    pytest.fail("never converged at B")


def test_an_uncontested_jump_holds_for_one_sweep_of_the_rival_pool() -> None:
    """The place held before (A, seen from B the room but for the pillar) contests the jump
    until its odds fall below 1/8, which takes two scans (one costs at most
    RIVAL_EVIDENCE_FLOOR); then one sweep of the pool. At the jump's first update the filter
    still tracks A, converged, and from A the pillar's beams end short in free space with the
    wall behind them: excused as an unmapped object, they do not weigh against A there, which
    costs one update more."""
    k, params = _converged_after_jump(pillar=True, rivals=True)
    assert k == params.rival_pool_every + 2 < params.converged_min_updates


def test_without_the_search_a_jump_holds_for_the_full_count() -> None:
    k, params = _converged_after_jump(pillar=True, rivals=False)
    assert k == params.converged_min_updates + 1  # the jump's update, then the count


def test_a_look_alike_place_keeps_contesting_the_jump() -> None:
    """Without the pillar the room turned by 180° explains every scan as well: the rival
    there contests the jump, which then holds for the full count (and the covariance still
    counts that rival: the estimate need not converge at all)."""
    grid = room(pillar=False)
    field = build_likelihood_field(grid, max_range_m=5.0)
    params = replace(FilterParams.from_config(MclConfig()), max_particles=1000)
    pf = ParticleFilter(field, params, np.random.default_rng(3))
    b = np.array([4.5, 1.5, math.pi])
    pf.init_pose(b, np.diag([1e-4, 1e-4, 1e-4]), 600)
    contested = []
    for _ in range(params.converged_min_updates):
        pf.update(_scan(grid, b))
        e = pf.estimate()
        contested.append(pf.rivals.contested(e.pose, pf._best_ll, params.track_jump_m))
        assert not e.converged
    assert all(contested[params.rival_pool_every:])
    assert pf.uncontested == 0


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
    r.poses = np.array([[1.0 + 0.9, 1.0, math.pi]])
    r.ll, r.odds, r.age = np.array([best_ll + 5]), np.array([0.0]), np.array([10])
    assert not r.contested(mean, best_ll, 1.0)
