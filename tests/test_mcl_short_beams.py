"""Beams that end short on an unmapped obstacle: excused from a pose's fit, within a floor."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadd.config import ConfigError, loads
from quadd.config.estimation import MclConfig
from quadd.estimation.mcl import raycast
from quadd.estimation.mcl.filter import ParticleFilter
from quadd.estimation.mcl.likelihood import build_likelihood_field
from quadd.estimation.mcl.onboard import OnboardLocalizer
from quadd.estimation.mcl.params import FilterParams
from quadd.gridmap import FREE, OCCUPIED, GridMap

RES = 0.05
ANGLES = np.linspace(-2.0, 2.0, 341)  # a URG-like 230° fan
TRUE = np.array([2.2, 1.6, 0.5])


def room() -> GridMap:
    """A 6 × 4 m room with 5 cm walls, a pillar and two corner blocks: no symmetry."""
    occ = np.full((80, 120), FREE, dtype=np.int8)
    occ[[0, -1], :] = OCCUPIED
    occ[:, [0, -1]] = OCCUPIED
    occ[50:62, 70:90] = OCCUPIED  # the pillar (x 3.5–4.5 m, y 2.5–3.1 m)
    occ[0:24, 100:120] = OCCUPIED  # south-east block (x 5–6 m, y 0–1.2 m)
    occ[66:80, 0:16] = OCCUPIED  # north-west block (x 0–0.8 m, y 3.3–4 m)
    return GridMap(occ, RES, (0.0, 0.0, 0.0), "room")


def with_disc(grid: GridMap, x: float, y: float, r: float) -> GridMap:
    """``grid`` with an occupied disc (an obstacle the map does not have)."""
    occ = grid.occupancy.copy()
    rows, cols = np.mgrid[0:occ.shape[0], 0:occ.shape[1]]
    cx, cy = (cols + 0.5) * RES, (rows + 0.5) * RES
    occ[np.hypot(cx - x, cy - y) <= r] = OCCUPIED
    return GridMap(occ, RES, grid.origin, "room+obstacle")


def scan_in(world: GridMap, pose: np.ndarray) -> np.ndarray:
    ranges = raycast.cast(world, (pose[0], pose[1], pose[2]), ANGLES, 10.0)
    return raycast.endpoints(ranges, ANGLES, 9.99)


@pytest.fixture(scope="module")
def filt() -> ParticleFilter:
    cfg = MclConfig()
    field = build_likelihood_field(room(), sigma_hit_m=cfg.sigma_hit_m, z_hit=cfg.z_hit,
                                   z_rand=cfg.z_rand, max_range_m=cfg.max_beam_range_m)
    return ParticleFilter(field, FilterParams.from_config(cfg), np.random.default_rng(0))


def person_scan() -> np.ndarray:
    """The true pose's scan with a person (r 0.2 m) 0.7 m ahead."""
    ahead = TRUE[:2] + 0.7 * np.array([math.cos(TRUE[2]), math.sin(TRUE[2])])
    return scan_in(with_disc(room(), float(ahead[0]), float(ahead[1]), 0.2), TRUE)


def test_a_person_in_front_is_excused_at_the_true_pose(filt: ParticleFilter) -> None:
    beams = filt.select_beams(person_scan())
    p = filt.params
    plain = filt.field.inlier_fraction(TRUE, beams, p.inlier_distance_m)
    fit, short = raycast.scan_fit(filt.field, TRUE, beams, p.inlier_distance_m,
                                  p.short_max_fraction, p.short_max_extent_m)
    # the person hides more beams than the claim can spare, and all of them end short
    assert plain < p.recovery_inlier_fraction
    assert 0.1 * len(beams) < short <= p.short_max_fraction * len(beams)
    assert fit >= p.recovery_inlier_fraction
    assert filt.fit_at(TRUE, beams) == fit


@pytest.mark.parametrize("offset", [(0.5, 0.0, 0.0), (-0.5, 0.0, 0.0), (0.0, 0.5, 0.0),
                                    (0.0, 0.0, 0.15), (0.0, 0.0, -0.15), (0.3, -0.3, 0.1)])
def test_the_same_scan_at_a_wrong_pose_is_not_explained(
        filt: ParticleFilter, offset: tuple[float, float, float]) -> None:
    wrong = TRUE + np.array(offset)
    for scan in (person_scan(), scan_in(room(), TRUE)):
        assert filt.fit_at(wrong, filt.select_beams(scan)) < filt.params.recovery_inlier_fraction
    # the beams a wrong pose sees in front of its imagined walls continue into the walls
    # they end on: only the person is excused there
    beams = filt.select_beams(scan_in(room(), TRUE))
    p = filt.params
    _, short = raycast.scan_fit(filt.field, wrong, beams, p.inlier_distance_m,
                                p.short_max_fraction, p.short_max_extent_m)
    assert short <= 5


def test_a_scan_from_elsewhere_is_not_explained_by_a_place_with_farther_walls(
        filt: ParticleFilter) -> None:
    # a scan taken 1 m from the west wall, laid on a pose in the room's open middle: its
    # beams stop short of the walls imagined there, on one side, and run through them on
    # the other
    near = np.array([1.0, 2.5, math.pi])
    beams = filt.select_beams(scan_in(room(), near))
    assert filt.fit_at(near, beams) >= filt.params.recovery_inlier_fraction
    assert filt.fit_at(np.array([3.5, 2.5, math.pi]), beams) < 0.6


def test_a_scan_mostly_short_is_not_explained(filt: ParticleFilter) -> None:
    # a crowd around the vehicle: most beams end on unmapped obstacles in free space
    world = room()
    for a in np.linspace(-1.8, 1.8, 9):
        world = with_disc(world, TRUE[0] + 0.9 * math.cos(TRUE[2] + a),
                          TRUE[1] + 0.9 * math.sin(TRUE[2] + a), 0.25)
    beams = filt.select_beams(scan_in(world, TRUE))
    p = filt.params
    plain = filt.field.inlier_fraction(TRUE, beams, p.inlier_distance_m)
    fit, short = raycast.scan_fit(filt.field, TRUE, beams, p.inlier_distance_m,
                                  p.short_max_fraction, p.short_max_extent_m)
    assert short == 0 and fit == plain < 0.5


def test_only_a_narrow_run_clear_of_its_background_is_an_occluder() -> None:
    # ranges along a scan: background at 3 m, a 3-beam object at 1 m, a wall at 1–1.3 m
    a = np.radians(np.arange(12) * 4.0)
    r = np.array([3.0, 3.0, 1.0, 1.0, 1.0, 3.0, 1.0, 1.1, 1.2, 1.3, 3.0, 3.0])
    pts = np.column_stack([r * np.cos(a), r * np.sin(a)])
    short = np.zeros(12, dtype=bool)
    short[2:5] = True  # the object: both sides farther
    short[6:8] = True  # on the wall, its right side at a similar range
    got = raycast.occluders(short, pts, 1.0, 0.2)
    assert got.tolist() == [False] * 2 + [True] * 3 + [False] * 7
    # too wide
    assert not raycast.occluders(short, pts, 0.05, 0.2).any()
    # at an end of the scan: judged by the one side it has
    edge = np.zeros(12, dtype=bool)
    edge[2:5] = True
    assert raycast.occluders(edge[2:], pts[2:], 1.0, 0.2).tolist() == [True] * 3 + [False] * 7
    assert not raycast.occluders(short[6:], pts[6:], 1.0, 0.2).any()
    assert not raycast.occluders(np.ones(3, dtype=bool), pts[2:5], 1.0, 0.2).any()


def test_a_beam_through_a_wall_or_into_unknown_is_not_short() -> None:
    grid = room()
    free = grid.occupancy == FREE
    pose = np.array([3.0, 2.0, 0.0])
    # ends in free space 1 m ahead; ends beyond the pillar (through it); ends outside the map
    pts = np.array([[1.0, 0.0], [1.5, 1.3], [0.0, 2.5]])
    assert raycast.clear_to_end(free, grid, pose, pts).tolist() == [True, False, False]
    assert raycast.clear_to_end(free, grid, pose, np.zeros((0, 2))).shape == (0,)


def test_the_claim_between_updates_uses_the_same_fit(filt: ParticleFilter) -> None:
    loc = OnboardLocalizer(MclConfig(), room(), field=filt.field)
    assert loc._explains(TRUE, person_scan())
    assert not loc._explains(TRUE + np.array([0.5, 0.0, 0.0]), person_scan())


def test_short_max_fraction_is_validated_by_name() -> None:
    with pytest.raises(ConfigError, match="short_max_fraction"):
        loads("[estimation.mcl]\nshort_max_fraction = 0.8\n")
    assert loads("[estimation.mcl]\nshort_max_fraction = 0.0\n") is not None


def test_the_update_leaves_out_the_person_only_at_a_pose_that_explains_the_rest(
        filt: ParticleFilter) -> None:
    beams = filt.select_beams(person_scan())
    p = filt.params
    args = (p.inlier_distance_m, p.short_max_fraction, p.short_max_extent_m,
            p.recovery_inlier_fraction)
    kept = raycast.unoccluded(filt.field, TRUE, beams, *args)
    _, short = raycast.scan_fit(filt.field, TRUE, beams, *args[:3])
    assert kept.shape[0] == beams.shape[0] - short and short > 0
    wrong = TRUE + np.array([0.5, 0.0, 0.0])
    assert raycast.unoccluded(filt.field, wrong, beams, *args).shape == beams.shape


def test_the_threshold_shortcut_keeps_the_fit_on_the_same_side(filt: ParticleFilter) -> None:
    """With a threshold the beams are classified only when excusing could carry the fit
    across it; at poses near and far from the truth, with and without a person, the fit
    lies on the same side of every threshold as the fully classified one."""
    field, p = filt.field, filt.params
    rng = np.random.default_rng(7)
    scans = [person_scan(), scan_in(room(), TRUE)]
    poses = [TRUE] + [TRUE + rng.normal(0.0, s, 3) for s in (0.03, 0.1, 0.3, 1.0) for _ in range(5)]
    sides = set()
    for pts in scans:
        for pose in poses:
            full, _ = raycast.scan_fit(field, pose, pts, p.inlier_distance_m,
                                       p.short_max_fraction, p.short_max_extent_m)
            for t in (0.5, 0.8, 0.9, 0.95):
                quick, _ = raycast.scan_fit(field, pose, pts, p.inlier_distance_m,
                                            p.short_max_fraction, p.short_max_extent_m, t)
                assert (quick >= t) == (full >= t), (pose, t, quick, full)
                sides.add(full >= t)
    assert sides == {True, False}


def test_the_cheap_occluder_precheck_changes_no_classification(
        filt: ParticleFilter, monkeypatch: pytest.MonkeyPatch) -> None:
    """The necessary condition tried before any ray is cast never turns away a run the full
    test accepts: with and without it, every beam is classified alike."""
    field, p = filt.field, filt.params
    rng = np.random.default_rng(11)
    cases = []
    for k in range(12):
        world = room() if k % 3 == 0 else with_disc(
            room(), *rng.uniform([1.0, 0.8], [5.0, 3.2]), float(rng.uniform(0.1, 0.4)))
        truth = np.array([*rng.uniform([1.0, 0.8], [5.0, 3.2]), rng.uniform(-math.pi, math.pi)])
        pts = scan_in(world, truth)
        for pose in (truth, truth + rng.normal(0.0, 0.1, 3)):
            cases.append((pose, pts))

    def classify_all() -> list[tuple[np.ndarray, np.ndarray]]:
        return [raycast.classify(field, pose, pts, p.inlier_distance_m, p.short_max_fraction,
                                 p.short_max_extent_m) for pose, pts in cases]

    quick = classify_all()
    monkeypatch.setattr(raycast, "_may_occlude", lambda *_: True)
    full = classify_all()
    assert any(e.any() for _, e in full)  # some runs are excused
    for (qi, qe), (fi, fe) in zip(quick, full, strict=True):
        assert np.array_equal(qi, fi) and np.array_equal(qe, fe)
