"""Scan matcher (eq. 3) on synthetic scans: fast yaw, corridor, outliers, caps."""

from __future__ import annotations

import inspect
import math

import numpy as np
import pytest

import quadd.estimation.scanmatch as scanmatch_mod
from quadd.config.estimation import ScanMatchConfig
from quadd.estimation.pointline import refine
from quadd.estimation.scanfeatures import coarse_yaw, preprocess, preprocess_many
from quadd.estimation.scanmatch import ScanMatcher, make_scan_matcher
from quadd.estimation.transforms import se2_between
from tests.test_estimation_rooms import (
    URG_ANGLES,
    corridor_segments,
    door_corridor_segments,
    raycast,
    room_segments,
    scan_points,
)


def _pair(segs, p0, p1, rng=None, outliers=0.0, noise=0.0):
    out = []
    for p in (p0, p1):
        r = raycast(segs, p, URG_ANGLES)
        if rng is not None:
            r = np.where(r > 0, r + rng.normal(0, noise, r.shape), 0.0) if noise else r
            if outliers:
                k = rng.choice(r.size, int(outliers * r.size), replace=False)
                r[k] = rng.uniform(0.1, 5.0, k.size)
        out.append(scan_points(r, URG_ANGLES))
    return out


def _match(a, b, cfg=None, yaw_hint=None):
    sm = make_scan_matcher(cfg or ScanMatchConfig())
    assert sm.match(a, 0.0) is None
    return sm.match(b, 0.1, yaw_hint)


@pytest.mark.parametrize("yaw_deg", [0.0, 10.0, 30.0, -30.0])
def test_room_with_fast_yaw(yaw_deg) -> None:
    p0, p1 = (0.0, 0.0, 0.2), (0.12, -0.05, 0.2 + math.radians(yaw_deg))
    a, b = _pair(room_segments(), p0, p1)
    res = _match(a, b)
    truth = se2_between(p0, p1)
    assert not res.degenerate
    assert res.dx_m == pytest.approx(truth[0], abs=0.01)
    assert res.dy_m == pytest.approx(truth[1], abs=0.01)
    assert res.dyaw_rad == pytest.approx(truth[2], abs=math.radians(0.3))
    assert res.iterations <= ScanMatchConfig().max_iterations
    assert res.score > 0.8
    assert np.all(np.linalg.eigvalsh(res.covariance) > 0)


def test_imu_yaw_hint_is_used() -> None:
    p0, p1 = (0.0, 0.0, 0.0), (0.05, 0.02, math.radians(30))
    a, b = _pair(room_segments(), p0, p1)
    res = _match(a, b, yaw_hint=math.radians(29))
    assert res.dyaw_rad == pytest.approx(math.radians(30), abs=math.radians(0.3))


def test_corridor_is_flagged_degenerate_along_its_axis() -> None:
    p0, p1 = (0.0, 0.1, 0.0), (0.3, 0.05, 0.02)
    a, b = _pair(corridor_segments(), p0, p1)
    res = _match(a, b)
    assert res.degenerate
    evals, evecs = np.linalg.eigh(res.covariance[:2, :2])
    axis = evecs[:, -1]
    assert abs(axis[0]) > 0.99  # the weak direction is the corridor's x axis
    assert evals[-1] > 100 * evals[0]
    # the constrained directions are still right
    truth = se2_between(p0, p1)
    assert res.dy_m == pytest.approx(truth[1], abs=0.01)
    assert res.dyaw_rad == pytest.approx(truth[2], abs=math.radians(0.5))


def test_five_percent_outlier_beams() -> None:
    rng = np.random.default_rng(7)
    p0, p1 = (0.3, -0.2, 1.0), (0.45, -0.1, 1.15)
    a, b = _pair(room_segments(), p0, p1, rng=rng, outliers=0.05, noise=0.01)
    res = _match(a, b)
    truth = se2_between(p0, p1)
    assert not res.degenerate
    assert math.hypot(res.dx_m - truth[0], res.dy_m - truth[1]) < 0.02
    assert res.dyaw_rad == pytest.approx(truth[2], abs=math.radians(0.5))


def test_too_few_points_is_degenerate() -> None:
    a = np.array([[1.0, 0.0], [1.0, 0.1], [1.0, 0.2], [1.0, 0.3], [1.0, 0.4], [1.0, 0.5]])
    res = _match(a, a + np.array([0.01, 0.0]))
    assert res.degenerate


def test_empty_scan_keeps_the_guess_and_is_degenerate() -> None:
    a, _ = _pair(room_segments(), (0, 0, 0), (0, 0, 0))
    res = _match(a, np.zeros((0, 2)))
    assert res.degenerate
    assert (res.dx_m, res.dy_m, res.dyaw_rad) == (0.0, 0.0, 0.0)
    assert res.covariance[0, 0] >= 1.0


def test_hard_iteration_cap() -> None:
    a, b = _pair(room_segments(), (0, 0, 0), (0.2, 0.1, 0.3))
    res = _match(a, b, ScanMatchConfig(max_iterations=2))
    assert res.iterations <= (4 if res.searched else 2)  # the wide search's start: its own 2


def test_refinement_without_covariance_terms_reaches_the_same_pose() -> None:
    """A yaw hypothesis is judged by pose and score only: without the covariance's terms the
    refinement takes the same steps, and leaves its information and meat zero."""
    a, b = _pair(room_segments(), (0, 0, 0), (0.1, 0.05, 0.2), np.random.default_rng(3),
                 noise=0.01)
    fa, fb = preprocess(a, 0, 0.05, 400), preprocess(b, 0.1, 0.05, 400)
    x0, info = np.zeros(3), np.zeros((3, 3))
    full = refine(fa, fb, x0, x0, 20, info, 0.3, 0.15)
    bare = refine(fa, fb, x0, x0, 20, info, 0.3, 0.15, covariance_terms=False)
    assert np.array_equal(full.x, bare.x)
    assert (full.iterations, full.score, full.n_corr) == (bare.iterations, bare.score,
                                                          bare.n_corr)
    assert np.linalg.eigvalsh(full.h)[-1] > 0
    assert not bare.h.any() and not bare.meat.any()


def test_constant_velocity_guess_and_pose_accumulates() -> None:
    segs = room_segments()
    sm = make_scan_matcher(ScanMatchConfig())
    poses = [(0.05 * k, 0.02 * k, 0.08 * k) for k in range(6)]
    for k, p in enumerate(poses):
        res = sm.match(scan_points(raycast(segs, p, URG_ANGLES), URG_ANGLES), 0.1 * k)
    assert res.pose[0] == pytest.approx(poses[-1][0], abs=0.02)
    assert res.pose[1] == pytest.approx(poses[-1][1], abs=0.02)
    assert res.pose[2] == pytest.approx(poses[-1][2], abs=math.radians(0.5))


def test_coarse_yaw_finds_thirty_degrees() -> None:
    a, b = _pair(room_segments(), (0, 0, 0), (0, 0, math.radians(30)))
    fa, fb = preprocess(a, 0, 0.05, 400), preprocess(b, 0.1, 0.05, 400)
    assert coarse_yaw(fa, fb, 0.0, 0.6) == pytest.approx(math.radians(30), abs=math.radians(2))


def test_a_scan_alone_has_the_features_of_a_batch_bit_for_bit() -> None:
    """preprocess (the reference built when first asked for) and preprocess_many (all at
    once) give the same arrays, to the bit, for scans of different sizes."""
    rng = np.random.default_rng(7)
    scans = [scan_points(np.where(r > 0, r + rng.normal(0, 0.01, r.shape), 0.0), URG_ANGLES)
             for r in (raycast(segs, p, URG_ANGLES) for segs, p in (
                 (room_segments(), (0.0, 0.0, 0.2)), (door_corridor_segments(), (-3.0, 0.05, 0.0)),
                 (corridor_segments(), (1.0, 0.1, -0.3))))]
    batch = preprocess_many(scans, [0.0, 0.1, 0.2], 0.05, 400)
    for pts, stamp, b in zip(scans, [0.0, 0.1, 0.2], batch, strict=True):
        a = preprocess(pts, stamp, 0.05, 400)
        for name in ("points", "px", "py", "pz", "scale"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        ra, rb = a.reference, b.reference
        assert ra is a.reference  # built once
        for name in ("points", "normals", "bearing", "normal_sigma", "z_pad", "table",
                     "histogram", "spectrum"):
            assert np.array_equal(getattr(ra, name), getattr(rb, name), equal_nan=True), name
        assert ra.range_sigma_m == rb.range_sigma_m


def test_a_measured_yaw_skips_the_coarse_search_and_the_scans_reference(monkeypatch) -> None:
    """With the gyro's yaw fused (σ 0.2 mrad) the coarse yaw search does not run, and a scan
    that does not become the key scan never builds its reference (normals, histogram); a yaw
    that is only a guess, or a measurement too loose to rule out a 2° offset, is searched."""
    calls = []

    def counting(ref, cur, guess, window):
        calls.append(guess)
        return coarse_yaw(ref, cur, guess, window)

    monkeypatch.setattr(scanmatch_mod, "coarse_yaw", counting)
    segs = room_segments()
    feats = [preprocess(scan_points(raycast(segs, (0.01 * k, 0.0, 0.002 * k), URG_ANGLES),
                                    URG_ANGLES), 0.1 * k, 0.05, 400) for k in range(4)]
    sm = make_scan_matcher(ScanMatchConfig())
    assert sm.match_features(feats[0]) is None
    for f in feats[1:3]:
        res = sm.match_features(f, 0.002, 2e-4 ** 2)
        assert abs(res.dx_m - 0.01) < 0.005
    assert calls == []
    # 1 cm and 0.1° from the key: neither became the key, neither built a reference
    assert all(f._reference is None for f in feats[1:3])  # the lazy cache, still empty
    sm.match_features(feats[3], 0.002)  # a guess only
    sm.match_features(preprocess(scan_points(raycast(segs, (0.04, 0.0, 0.008), URG_ANGLES),
                                             URG_ANGLES), 0.4, 0.05, 400),
                      0.002, math.radians(1.0) ** 2)  # σ 1°: a 2° offset is not ruled out
    assert len(calls) == 2


def test_gyro_yaw_as_a_measurement_pulls_a_noisy_match_to_it() -> None:
    """Noisy beams: a precise yaw measurement (σ 0.03°) moves the fused increment to it; the
    fused yaw variance is below both the scan's alone and the measurement's; x, y stay right."""
    rng = np.random.default_rng(3)
    p0, p1 = (0.0, 0.0, 0.1), (0.08, 0.03, 0.1 + math.radians(12))
    a, b = _pair(room_segments(), p0, p1, rng=rng, noise=0.03)
    truth = se2_between(p0, p1)
    alone = _match(a, b)
    off = math.radians(0.5)  # the measurement says 0.5° more than the truth
    sigma = math.radians(0.03)
    sm = make_scan_matcher(ScanMatchConfig())
    sm.match(a, 0.0)
    fused = sm.match(b, 0.1, truth[2] + off, sigma ** 2)
    assert abs(fused.dyaw_rad - (truth[2] + off)) < 0.3 * abs(alone.dyaw_rad - (truth[2] + off))
    assert fused.covariance[2, 2] < min(alone.covariance[2, 2], sigma ** 2)
    assert fused.dx_m == pytest.approx(truth[0], abs=0.02)
    assert fused.dy_m == pytest.approx(truth[1], abs=0.02)
    # the same yaw as a guess only: the scan decides
    guess = _match(a, b, yaw_hint=truth[2] + off)
    assert guess.dyaw_rad == pytest.approx(alone.dyaw_rad, abs=math.radians(0.05))
    with pytest.raises(ValueError, match="yaw_change_var"):
        sm.match(b, 0.2, 0.0, 0.0)


def _corridor_flight(cfg: ScanMatchConfig, n_scans: int = 140, v_mps: float = -0.2,
                     dt_s: float = 0.1, seed: int = 5):
    """Fly away from a door frame 4.5 m ahead along a corridor at a constant velocity (1 cm
    range noise): the door leaves the 5.6 m range after ~55 scans. (results, true dx per scan)."""
    segs = door_corridor_segments()
    rng = np.random.default_rng(seed)
    sm = make_scan_matcher(cfg)
    out = []
    for k in range(n_scans):
        pose = (v_mps * dt_s * k, 0.05, 0.0)
        r = raycast(segs, pose, URG_ANGLES)
        r = np.where(r > 0, r + rng.normal(0, 0.01, r.shape), 0.0)
        res = sm.match(scan_points(r, URG_ANGLES), dt_s * k, 0.0, 1e-8)
        if res is not None:
            out.append(res)
    return out, v_mps * dt_s


@pytest.mark.parametrize("seed", [0, 5, 6])  # seeds 0-9 all pass; 5 and 6 drift the most
def test_corridor_holds_the_velocity_prior_with_an_honest_sigma_x(seed: int) -> None:
    """Beyond the door frame's range the scan says nothing about x: its σ_x grows instead of
    claiming millimetres, every increment is within 3 σ_x of its own claim, and the position's x
    drifts no more than the summed claimed variance allows (3 σ). (Keeping the velocity to
    2 mm is not asked: the prior lets it change by σ_a·dt = 1 cm/s per scan.)"""
    res, true_dx = _corridor_flight(ScanMatchConfig(), seed=seed)
    dx = np.array([r.dx_m for r in res])
    sx = np.sqrt([r.covariance[0, 0] for r in res])
    sy = np.sqrt([r.covariance[1, 1] for r in res])
    near, far = slice(5, 30), slice(80, None)
    assert np.median(sx[far]) > 5 * np.median(sx[near])  # honest: x is unconstrained far out
    assert np.median(sx[far]) > 5 * np.median(sy[far])  # and only x
    assert np.all(np.abs(dx[far] - true_dx) < 3 * sx[far])  # each claim holds
    drift = float(np.sum(dx) - true_dx * len(dx))
    assert abs(drift) < 3 * math.sqrt(float(np.sum(sx ** 2)))
    assert all(abs(r.dy_m) < 0.01 for r in res)


def test_normals_beside_the_sensor_are_as_tilted_as_predicted() -> None:
    """1 cm range noise on a corridor wall 0.65 m beside the sensor (points millimetres
    apart): the normals' mean squared tilt matches their predicted σ_θ² within a factor 2
    (a 5 cm window that passes a flatness test by chance is ~14° off: 5× its prediction),
    and the range noise estimated from the scan is 1 cm within 20 %."""
    segs = door_corridor_segments()
    tilt2, pred2, sig = [], [], []
    for seed in range(4):
        rng = np.random.default_rng(seed)
        r = raycast(segs, (-3.0, 0.05, 0.0), URG_ANGLES)
        r = np.where(r > 0, r + rng.normal(0, 0.01, r.shape), 0.0)
        f = preprocess(scan_points(r, URG_ANGLES), 0.0, 0.05, 400).reference
        near = np.hypot(*f.points.T) < 1.0  # the walls beside the sensor: true normal ±y
        tilt2 += list(f.normals[near, 0] ** 2)
        pred2 += list(f.normal_sigma[near] ** 2)
        sig.append(f.range_sigma_m)
    assert len(tilt2) > 100
    assert 0.5 < np.mean(tilt2) / np.mean(pred2) < 2.0
    assert np.mean(tilt2) < math.radians(4.0) ** 2
    assert np.median(sig) == pytest.approx(0.01, rel=0.2)


def test_corner_points_keep_one_sided_normals() -> None:
    """Noise-free room: the points next to a corner get the normal of their own wall (a
    window ending or starting at them), not none and not a blend of both walls."""
    segs = room_segments()
    pts = scan_points(raycast(segs, (0.0, 0.0, 0.2), URG_ANGLES), URG_ANGLES)
    f = preprocess(pts, 0.0, 0.01, 10_000)
    # the points within 6 cm of the room's corner (4, −2.5), in the sensor frame (yaw 0.2)
    c, s = math.cos(0.2), math.sin(0.2)
    corner = np.array([c * 4.0 - s * 2.5, -s * 4.0 - c * 2.5])
    near = np.hypot(*(f.points - corner).T) < 0.06
    assert near.sum() >= 3
    ref = f.reference
    kept = np.hypot(*(ref.points - corner).T) < 0.06
    assert kept.sum() >= near.sum() - 1  # (at most the corner point itself loses its normal)
    # each kept normal is the one of the x = 4 wall or of the y = −2.5 wall (world frame)
    nw = np.stack((c * ref.normals[kept, 0] - s * ref.normals[kept, 1],
                   s * ref.normals[kept, 0] + c * ref.normals[kept, 1]), axis=1)
    assert np.all(np.max(np.abs(nw), axis=1) > math.cos(math.radians(1.0)))



def _yujin_corridor(cfg: ScanMatchConfig, seed: int, step_m: float = 0.012,
                    x_m: tuple[float, float] = (5.0, 8.0)) -> tuple[float, float]:
    """(odometry distance / true distance, y drift [m]) of level URG-04LX scans (1 cm range
    noise) every ``step_m`` along the bundled Yujin map's corridor, the simulator's world."""
    from quadd.gridmap import load_map
    from quadd.sim.sensors import GEOMETRIES, LaserModel
    from quadd.sim.vehicle import VehicleState
    from quadd.sim.world import World

    geometry = GEOMETRIES["URG-04LX"]
    laser = LaserModel(World(load_map(None)), geometry, (0.0,) * 6, (0.0,) * 6, None, 0.01, 0.0,
                       np.random.default_rng(seed))
    angles = geometry.angles()
    sm = make_scan_matcher(cfg)
    xs = np.arange(x_m[0], x_m[1], step_m)
    for k, x in enumerate(xs):
        r = laser.ranges(VehicleState(x_m=float(x), y_m=3.8, z_m=0.6), angles)
        ok = np.isfinite(r)
        pts = np.stack([r[ok] * np.cos(angles[ok]), r[ok] * np.sin(angles[ok])], axis=1)
        sm.match(pts, 0.025 * k, 0.0, 1e-6)
    return sm.pose[0] / float(xs[-1] - xs[0]), sm.pose[1]


@pytest.mark.parametrize("seed", [1, 2])
def test_key_scans_keep_the_corridor_odometry_to_scale(seed: int) -> None:
    """The simulator's walls are the map's 5 cm cells: small steps whose corners tilt the
    normals, so one match errs by millimetres, and by the same millimetres at the next scan
    (the geometry, not the noise, decides). Matched to the previous scan those errors add up:
    3 m of corridor come out as 2.3 m (noise seeds 1–6: 0.76–0.80 of the distance). Matched
    to a key scan kept for 0.3 m they no longer add up (seeds 1–6: 1.00–1.03, y within 5 mm)."""
    ratio, y = _yujin_corridor(ScanMatchConfig(), seed)
    assert ratio == pytest.approx(1.0, abs=0.04)
    assert abs(y) < 0.01
    ratio0, _ = _yujin_corridor(ScanMatchConfig(keyframe_m=0.0, keyframe_rad=0.0), seed)
    assert ratio0 < 0.9  # eq. 3 as written: scan after scan


def test_matcher_takes_its_config_section_without_defaults_of_its_own() -> None:
    """Every parameter is declared once, in ScanMatchConfig: the matcher restates none."""
    params = inspect.signature(ScanMatcher.__init__).parameters
    assert list(params) == ["self", "cfg"]
    assert params["cfg"].default is inspect.Parameter.empty
    cfg = ScanMatchConfig(keyframe_m=0.5)
    assert make_scan_matcher(cfg).cfg is cfg
