"""The vectorised weightings equal per-endpoint references on the quantised table.

The reference walks every (particle, beam) pair in float64 and reads the uint8 table one cell at
a time, so a layout or index bug of the vectorised path (swapped u/v, wrong row stride, a
truncating accumulator) shows up as a difference of at least one quantisation step.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadd.estimation.mcl.likelihood import LikelihoodField, load_likelihood_field
from quadd.estimation.mcl.scantable import (
    MAX_BEAMS_UINT16,
    NOT_FREE_PENALTY_PER_BEAM,
    YAW_BINS,
    _stable_order,
)


@pytest.fixture(scope="module")
def field() -> LikelihoodField:
    return load_likelihood_field(max_range_m=5.6)


def _reference(f: LikelihoodField, poses: np.ndarray, points: np.ndarray) -> np.ndarray:
    h, w = f.grid.shape
    out = np.empty(poses.shape[0])
    cp = f.to_cell_frame(poses)
    for i, (cu, cv, phi) in enumerate(cp):
        u0 = min(max(cu, f.pad), f.pad + w - 1e-3)
        v0 = min(max(cv, f.pad), f.pad + h - 1e-3)
        c, s = math.cos(phi), math.sin(phi)
        q = 0
        for bx, by in points * f.inv_res:
            q += int(f.q_table[int(v0 + s * bx + c * by), int(u0 + c * bx - s * by)])
        ll = points.shape[0] * f.log_p_floor + f.q_scale * q
        inside = f.pad <= cu < f.pad + w and f.pad <= cv < f.pad + h
        if not (inside and f.free[int(v0 - f.pad), int(u0 - f.pad)]):
            ll += NOT_FREE_PENALTY_PER_BEAM * points.shape[0]
        out[i] = ll
    return out


@pytest.mark.parametrize("beams", [1, 60, MAX_BEAMS_UINT16 + 40])
def test_vectorised_weighting_matches_reference(field: LikelihoodField, beams: int) -> None:
    rng = np.random.default_rng(beams)
    poses = field.sample_free(40, rng)
    poses[:3, :2] += 80.0  # outside the map: clamped and penalised
    ang = rng.uniform(-2.0, 2.0, beams)
    r = rng.uniform(0.2, 5.5, beams)
    points = np.column_stack([r * np.cos(ang), r * np.sin(ang)])
    got = field.log_likelihood(poses, points)
    want = _reference(field, poses, points)
    # float32 vs float64 endpoint arithmetic may put an endpoint within 1e-4 cell of a cell
    # border into the neighbour (at most a whole table step, 255 · q_scale, per endpoint):
    # allow two such endpoints per particle, and most particles must match exactly
    diff = np.abs(got - want)
    assert np.median(diff) == pytest.approx(0.0, abs=1e-9)
    assert diff.max() <= 2 * 255 * field.q_scale + 1e-9


def test_many_beams_do_not_overflow_the_accumulator(field: LikelihoodField) -> None:
    """Every beam in the best cell: the uint32 path must hold 255 · N."""
    n = MAX_BEAMS_UINT16 + 100
    pose = field.sample_free(1, np.random.default_rng(0))
    points = np.zeros((n, 2))
    ll = field.log_likelihood(pose, points)
    want = _reference(field, pose, points)
    np.testing.assert_allclose(ll, want, rtol=0, atol=1e-6)


def _snapped_reference(f: LikelihoodField, poses: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Per endpoint, in float64: the pose snapped to its cell centre and yaw bin (what a
    :class:`ScanTable` promises), its endpoints read one cell at a time."""
    h, w = f.grid.shape
    out = np.empty(poses.shape[0])
    for i, (cu, cv, phi) in enumerate(f.to_cell_frame(poses)):
        u0 = int(min(max(cu, f.pad), f.pad + w - 1))
        v0 = int(min(max(cv, f.pad), f.pad + h - 1))
        k = round(phi * YAW_BINS / (2 * math.pi)) % YAW_BINS
        a = 2 * math.pi * k / YAW_BINS
        c, s = math.cos(a), math.sin(a)
        q = 0
        for bx, by in points * f.inv_res:
            q += int(f.q_table[v0 + round(s * bx + c * by), u0 + round(c * bx - s * by)])
        ll = points.shape[0] * f.log_p_floor + f.q_scale * q
        inside = f.pad <= cu < f.pad + w and f.pad <= cv < f.pad + h
        if not (inside and f.free[v0 - f.pad, u0 - f.pad]):
            ll += NOT_FREE_PENALTY_PER_BEAM * points.shape[0]
        out[i] = ll
    return out


@pytest.mark.parametrize("beams", [1, 60, MAX_BEAMS_UINT16 + 40])
def test_scan_table_is_the_snapped_pose_exactly(field: LikelihoodField, beams: int) -> None:
    """The table kernel weighs the pose snapped to its cell centre and yaw bin: equal to the
    per-endpoint reference for (almost) every particle, and close to the exact kernel."""
    rng = np.random.default_rng(100 + beams)
    poses = field.sample_free(40, rng)
    poses[:3, :2] += 80.0  # outside the map: clamped and penalised
    ang = rng.uniform(-2.0, 2.0, beams)
    r = rng.uniform(0.2, 5.5, beams)
    points = np.column_stack([r * np.cos(ang), r * np.sin(ang)])
    got = field.scan_table(points).log_likelihood(poses)
    want = _snapped_reference(field, poses, points)
    # float32 offsets may round an endpoint within 1e-4 cell of a half cell the other way
    diff = np.abs(got - want)
    assert np.median(diff) == pytest.approx(0.0, abs=1e-9)
    assert diff.max() <= 2 * 255 * field.q_scale + 1e-9


def test_scan_table_subset_is_the_table_of_the_subset(field: LikelihoodField) -> None:
    rng = np.random.default_rng(7)
    poses = field.sample_free(300, rng)
    ang = rng.uniform(-2.0, 2.0, 60)
    points = np.column_stack([3 * np.cos(ang), 3 * np.sin(ang)])
    table = field.scan_table(points)
    np.testing.assert_array_equal(table.subset(3).log_likelihood(poses),
                                  field.scan_table(points[::3]).log_likelihood(poses))
    # one reduction to cells serves several tables
    cells = field.pose_cells(poses)
    np.testing.assert_array_equal(table.score(cells), table.log_likelihood(poses))


def test_a_crowded_batch_is_scored_once_per_cell_and_bin_exactly(field: LikelihoodField,
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A tracked cloud (thousands of poses in a few cells and bins, across the yaw bins'
    wrap) and a set collapsed on places all over the map (some off the free space) weigh
    the same scored per distinct (cell, bin, free) as pose by pose."""
    from quadd.estimation.mcl import scantable

    rng = np.random.default_rng(11)
    spots = field.sample_free(200, rng)
    centre = spots[np.argmax(field.distance_at(spots[:, :2]))]  # away from the walls
    centre[2] = 0.0  # the yaw bins wrap inside the cloud
    cloud = centre + rng.normal(0.0, [0.04, 0.04, math.radians(1.5)], (3000, 3))
    places = np.repeat(field.sample_free(40, rng), 75, axis=0)
    places[:75, :2] += 80.0  # one place off the map: clamped and penalised
    places += rng.normal(0.0, [0.02, 0.02, 0.005], places.shape)
    ang = rng.uniform(-2.0, 2.0, 60)
    points = np.column_stack([3 * np.cos(ang), 3 * np.sin(ang)])
    table = field.scan_table(points)
    width = field.log_p.shape[1]
    scored = []
    for poses in (cloud, places):
        cells = field.pose_cells(poses)
        few, which = scantable.distinct_cells(cells, width)
        assert few.base.shape[0] < poses.shape[0] // 4
        for a in ("base", "yaw_bin", "ok"):
            np.testing.assert_array_equal(getattr(few, a)[which], getattr(cells, a))
        scored.append((cells, table.score(cells)))
    assert scantable._box_groups(field.pose_cells(cloud), width) is not None
    monkeypatch.setattr(scantable, "DISTINCT_MIN_POSES", 10**9)
    for cells, crowded in scored:
        np.testing.assert_array_equal(crowded, table.score(cells))


def test_grouped_scores_temper_as_the_whole_set(field: LikelihoodField) -> None:
    """A collapsed set scored per distinct cell and bin gives those scores and their counts;
    the tempering's exponent over them (equal weights: after a resampling) is the one over
    every pose, and a uniform draw (no crowd) is not grouped."""
    from quadd.estimation.mcl.tempering import tempered_exponent

    rng = np.random.default_rng(5)
    places = np.repeat(field.sample_free(60, rng), 80, axis=0)
    places += rng.normal(0.0, [0.03, 0.03, 0.01], places.shape)
    ang = rng.uniform(-2.0, 2.0, 60)
    table = field.scan_table(np.column_stack([3 * np.cos(ang), 3 * np.sin(ang)]))
    cells = field.pose_cells(places)
    ll, values, counts = table.score_grouped(cells)
    np.testing.assert_array_equal(ll, table.score(cells))
    assert values is not None and counts is not None
    assert counts.sum() == places.shape[0] and values.shape[0] < places.shape[0] // 2
    assert sorted(set(ll.tolist())) == sorted(set(values.tolist()))
    base = np.full(places.shape[0], -math.log(places.shape[0]))
    for target in (50.0, 480.0, 2000.0):
        whole = tempered_exponent(ll, base, 0.5, target)
        grouped = tempered_exponent(values, np.full(values.shape[0], base[0]), 0.5, target,
                                    counts)
        assert whole == grouped and 0.0 < whole < 0.5
    _, v, c = table.score_grouped(field.pose_cells(field.sample_free(2000, rng)))
    assert v is None and c is None


def test_the_pool_shortlist_keeps_the_best_of_the_slice(field: LikelihoodField) -> None:
    """The pool slice's shortlist (its best by every 6th beam) holds the best half of what
    one ranking by every 3rd beam would pick, on a scan ray-cast in the map."""
    from quadd.estimation.mcl import raycast, rivals

    rng = np.random.default_rng(2)
    ang = np.linspace(-2.0, 2.0, 60)
    pose = field.sample_free(1, rng)[0]
    r = raycast.cast(field.grid, tuple(pose), ang, 5.6)
    table = field.scan_table(raycast.endpoints(r, ang, 5.5))
    for _ in range(5):
        pool = field.sample_free_cells(5000, rng)
        one = table.subset(rivals.RIVAL_POOL_BEAM_STRIDE).sums(pool)
        best = set(np.argsort(-one, kind="stable")[:rivals.FRESH_RIVALS // 2].tolist())
        first = table.subset(rivals.RIVAL_POOL_FIRST_STRIDE).sums(pool)
        short = set(np.argsort(-first, kind="stable")[:rivals.POOL_SHORTLIST].tolist())
        assert best <= short


def test_the_grouping_order_is_the_stable_argsort() -> None:
    """The two 16-bit radix passes order keys below 2³² exactly as a stable argsort (ties in
    input order), and wider keys fall back to it."""
    rng = np.random.default_rng(4)
    for hi in (1 << 12, 1 << 31, 1 << 40):
        key = rng.integers(0, hi, size=3000, dtype=np.int64)
        key[::7] = key[0]  # ties
        assert np.array_equal(_stable_order(key), key.argsort(kind="stable"))
    assert _stable_order(np.zeros(0, dtype=np.int64)).shape == (0,)
