"""MCL building blocks: likelihood field, resampling, KLD, estimate, motion, map building."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadd.config import ConfigError, loads
from quadd.config.estimation import MclConfig
from quadd.estimation.mcl import raycast
from quadd.estimation.mcl.filter import (
    FilterParams,
    ParticleFilter,
    kld_particle_count,
    systematic_indices,
)
from quadd.estimation.mcl.likelihood import NOT_FREE_PENALTY_PER_BEAM, build_likelihood_field
from quadd.estimation.mcl.mapbuild import ScanWithPose, build_map, write_map
from quadd.estimation.mcl.motion import between, compose, fuse_increments
from quadd.estimation.mcl.onboard import OnboardLocalizer
from quadd.estimation.mcl.places import held_elsewhere
from quadd.gridmap import FREE, OCCUPIED, UNKNOWN, GridMap, load_map
from quadd.msg.state import Odometry, PlanarScan


def box_map(yaw: float = 0.0) -> GridMap:
    """A 4 × 3 m free room with 5 cm walls; origin (−1, −1, yaw)."""
    occ = np.full((60, 80), FREE, dtype=np.int8)
    occ[[0, -1], :] = OCCUPIED
    occ[:, [0, -1]] = OCCUPIED
    return GridMap(occ, 0.05, (-1.0, -1.0, yaw), "box")


@pytest.mark.parametrize("yaw", [0.0, 0.7])
def test_likelihood_field_distance_and_peak(yaw):
    grid = box_map(yaw)
    f = build_likelihood_field(grid, sigma_hit_m=0.1, max_range_m=5.0)
    # a point on the left wall's cell centre: distance 0; 0.5 m inside: 0.5 m
    wall = grid.cell_to_world(np.array([0.0, 30.0]))
    inside = grid.cell_to_world(np.array([10.0, 30.0]))
    assert f.distance_at(wall) == pytest.approx(0.0)
    assert f.distance_at(inside) == pytest.approx(0.5, abs=1e-6)
    # the quantised table is within half a step of the float one
    recon = f.log_p_floor + f.q_scale * f.q_table.astype(np.float64)
    assert np.abs(recon - f.log_p).max() <= f.q_scale / 2 + 1e-6
    # the scan from the true pose scores higher than from poses 0.2 m / 10° off
    pose = np.array([*grid.cell_to_world(np.array([40.0, 30.0])), yaw + 0.3])
    ang = np.linspace(-math.pi, math.pi, 180, endpoint=False)
    pts = raycast.endpoints(raycast.cast(grid, tuple(pose), ang, 5.0), ang, 4.99)
    cands = pose + np.array([[0, 0, 0], [0.2, 0, 0], [0, 0.2, 0], [0, 0, 0.17]])
    ll = f.log_likelihood(cands, pts)
    assert ll[0] > ll[1:].max()


def _raw_ll(f, pose, pts):
    """Σ log_p (float table) of the endpoints' cells, without any pose penalty."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    xy = np.column_stack([pose[0] + c * pts[:, 0] - s * pts[:, 1],
                          pose[1] + s * pts[:, 0] + c * pts[:, 1]])
    cr = np.floor(f.grid.world_to_cell(xy) + f.pad).astype(int)
    return float(f.log_p[cr[:, 1], cr[:, 0]].sum())


def test_likelihood_outside_the_map_and_in_walls_is_penalised():
    grid = box_map()
    f = build_likelihood_field(grid, max_range_m=5.0)
    pts = np.array([[0.5, 0.0], [0.0, 0.5], [1.0, 1.0]])
    tol = len(pts) * f.q_scale
    free_pose = np.array([1.0, 0.5, 0.3])
    wall_pose = np.array([-0.975, 0.5, 0.3])  # the centre of a left-wall cell
    ll = f.log_likelihood(np.array([free_pose, wall_pose]), pts)
    assert ll[0] == pytest.approx(_raw_ll(f, free_pose, pts), abs=tol)
    assert ll[1] == pytest.approx(_raw_ll(f, wall_pose, pts) + 3 * NOT_FREE_PENALTY_PER_BEAM,
                                  abs=tol)
    # far outside: evaluated from the nearest border cell, and penalised
    far = f.log_likelihood(np.array([[50.0, -40.0, 0.3]]), pts)
    corner = np.array([3.0 - 1e-4, -1.0 + 1e-4, 0.3])
    assert far[0] == pytest.approx(_raw_ll(f, corner, pts) + 3 * NOT_FREE_PENALTY_PER_BEAM,
                                   abs=tol)


def test_chunked_weighting_equals_one_block():
    grid = box_map()
    f = build_likelihood_field(grid, max_range_m=5.0)
    rng = np.random.default_rng(0)
    poses = f.sample_free(9000, rng)
    pts = rng.normal(size=(40, 2))
    whole = np.concatenate([f.log_likelihood(poses[i:i + 3000], pts) for i in (0, 3000, 6000)])
    np.testing.assert_allclose(f.log_likelihood(poses, pts), whole, rtol=0, atol=1e-9)


def test_sample_free_stays_in_free_cells():
    grid = box_map(0.4)
    f = build_likelihood_field(grid, max_range_m=5.0)
    p = f.sample_free(2000, np.random.default_rng(1))
    cells = np.floor(grid.world_to_cell(p[:, :2])).astype(int)
    assert (grid.occupancy[cells[:, 1], cells[:, 0]] == FREE).all()
    empty = GridMap(np.full((5, 5), OCCUPIED, np.int8), 0.1, (0, 0, 0))
    with pytest.raises(ValueError, match="no free cell"):
        build_likelihood_field(empty, max_range_m=1.0).sample_free(1, np.random.default_rng())


def test_kld_count_grows_with_bins():
    n = [kld_particle_count(k, 0.05, 2.326) for k in (1, 2, 10, 100, 1000)]
    assert n == sorted(n) and n[0] == 1 and n[-1] > 5000


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=50), st.integers(1, 500),
       st.integers(0, 2**31))
def test_systematic_resampling_counts_within_one(ws, n, seed):
    w = np.array(ws) + 1e-9
    w /= w.sum()
    idx = systematic_indices(w, n, np.random.default_rng(seed))
    counts = np.bincount(idx, minlength=w.size)
    assert counts.sum() == n
    assert np.all(np.abs(counts - n * w) < 1 + 1e-6)


def test_estimate_two_clusters_is_honest():
    grid = box_map()
    f = build_likelihood_field(grid, max_range_m=5.0)
    pf = ParticleFilter(f, FilterParams.from_config(MclConfig()), np.random.default_rng(0))
    a = np.array([0.5, 0.5, 0.0])
    b = np.array([2.5, 1.5, 0.0])
    pf.init_pose(a, np.diag([1e-3, 1e-3, 1e-3]), 600)
    pa = pf.poses
    pf.init_pose(b, np.diag([1e-3, 1e-3, 1e-3]), 400)
    pf.poses = np.concatenate([pa, pf.poses])
    pf.log_w = np.zeros(1000)
    e = pf.estimate()
    assert np.hypot(*(e.pose[:2] - a[:2])) < 0.05
    assert e.n_clusters == 2 and e.best_weight == pytest.approx(0.6)
    assert not e.converged
    # the covariance holds the other hypothesis: ≈ 0.4 × (2.24 m)²
    assert math.sqrt(max(np.linalg.eigvalsh(e.covariance[:2, :2]))) > 1.0


def test_a_place_the_particles_hold_becomes_a_rival():
    """Particles in two clusters at the box's two look-alike poses (turned by 180° about its
    centre), no rival yet: after one update the other cluster's place is a rival (from the
    particle set itself, before any pool finds it), and it is carried on."""
    grid = box_map()
    f = build_likelihood_field(grid, max_range_m=5.0)
    pf = ParticleFilter(f, FilterParams.from_config(MclConfig()), np.random.default_rng(0))
    a, b = np.array([0.3, 0.2, 0.3]), np.array([1.7, 0.8, 0.3 - math.pi])
    pf.init_pose(a, np.diag([1e-4, 1e-4, 1e-4]), 600)
    pa = pf.poses
    pf.init_pose(b, np.diag([1e-4, 1e-4, 1e-4]), 400)
    pf.poses = np.concatenate([pa, pf.poses])
    pf.log_w = np.zeros(1000)
    angles = np.linspace(-2.0, 2.0, 120)
    pts = raycast.endpoints(raycast.cast(grid, tuple(a), angles, 5.0), angles, 4.9)
    held = held_elsewhere(pf.poses,
                          f.scan_table(pf.select_beams(pts)).log_likelihood(pf.poses), 0)
    assert held.size and np.all(held >= 600)  # the best of cluster b, not of a
    pf.update(pts, resample=False)
    # a rival for the place b (the climb moves it within it); one per cell of
    # RIVAL_SAME_XY_M, so a place on a cell border may be held twice
    near_b = np.hypot(*(pf.rivals.poses[:, :2] - b[:2]).T) < 0.5
    assert 1 <= near_b.sum() <= 2
    pf.update(pts, resample=False)
    assert 1 <= (np.hypot(*(pf.rivals.poses[:, :2] - b[:2]).T) < 0.1).sum() <= 2


def test_compose_between_roundtrip():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(50, 3))
    b = rng.normal(size=(50, 3))
    np.testing.assert_allclose(compose(a, between(a, b))[:, :2], b[:, :2], atol=1e-12)
    dyaw = (compose(a, between(a, b))[:, 2] - b[:, 2] + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(dyaw, 0, atol=1e-12)


def test_fuse_increments_trusts_the_better_one():
    d, c = fuse_increments(np.array([1.0, 0.0, 0.1]), np.diag([1e-4, 1.0, 1e-4]),
                           np.array([0.9, 0.3, 0.1]), np.diag([1e-2, 1e-4, 1e-2]))
    assert d[0] == pytest.approx(1.0, abs=0.02) and d[1] == pytest.approx(0.3, abs=0.01)
    assert c[1, 1] < 1e-4


def test_config_refuses_min_above_max():
    with pytest.raises(ConfigError, match=r"estimation\.mcl"):
        loads("[estimation.mcl]\nmin_particles = 900\nmax_particles = 100\n")
    with pytest.raises(ConfigError, match="likelihood_exponent"):
        loads("[estimation.mcl]\nlikelihood_exponent = 0.0\n")


def _msgs(k: int, pts: np.ndarray, scan_seq: int | None = None):
    odom = Odometry(stamp=0.1 * k, seq=k, x_m=0.05 * k, y_m=0.0, yaw_rad=0.0, dx_m=0.05,
                    dy_m=0.0, dyaw_rad=0.0, covariance=np.eye(3) * 1e-4, degenerate=False,
                    n_points=len(pts), iterations=3, score=1.0, scan_seq=k)
    planar = PlanarScan(stamp=0.1 * k, seq=k, points_m=pts,
                        scan_seq=k if scan_seq is None else scan_seq)
    return odom, planar


def test_onboard_messages_and_rates():
    grid = box_map()
    cfg = replace(MclConfig(), max_particles=300, min_particles=50, particles_period_s=0.5,
                  particles_shown=40, max_beam_range_m=5.0)
    loc = OnboardLocalizer(cfg, grid)
    ang = np.linspace(-math.pi, math.pi, 90, endpoint=False)
    topics = []
    for k in range(20):
        pose = (0.5 + 0.05 * k, 0.5, 0.0)
        pts = raycast.endpoints(raycast.cast(grid, pose, ang, 5.0), ang, 4.99)
        out = loc.update(*_msgs(k, pts))
        topics.append([t for t, _ in out])
        for t, m in out:
            if t == "mcl.particles":
                assert m.poses.shape == (40, 3) and m.poses.dtype == np.float32
                assert m.weights.sum() == pytest.approx(1.0, rel=1e-5)
            else:
                assert m.source == "onboard" and m.covariance.shape == (3, 3)
    assert topics[0] == [] and topics[1] == []  # two scans before the first extrapolation
    assert all("state.pose" in t for t in topics[2:])
    assert sum("mcl.particles" in t for t in topics) == 4  # every 0.5 s of 1.8 s
    with pytest.raises(ValueError, match=r"planar scan"):
        loc.update(*_msgs(20, pts, scan_seq=3))


def test_map_build_recovers_the_walls(tmp_path):
    grid = load_map()
    ang = np.linspace(-math.radians(120), math.radians(120), 682)
    poses = [(x, 3.8, 0.3 * i) for i, x in enumerate(np.arange(8.0, 14.0, 0.25))]
    scans = [ScanWithPose(raycast.cast(grid, p, ang, 5.6, unknown_blocks=False), ang, p, 5.6)
             for p in poses]
    built = build_map(scans, 0.05, 5.6)
    yaml = tmp_path / "m.yaml"
    write_map(built, yaml)
    again = load_map(yaml)
    np.testing.assert_array_equal(again.occupancy, built.occupancy)
    assert again.origin == pytest.approx(built.origin)
    # every occupied cell built lies on (or next to) an occupied cell of the source map
    occ = np.argwhere(built.occupancy == OCCUPIED)
    xy = built.cell_to_world(occ[:, ::-1].astype(float))
    f = build_likelihood_field(grid, max_range_m=6.0)
    assert np.percentile(f.distance_at(xy), 95) <= 0.08
    assert (built.occupancy == UNKNOWN).any() and (built.occupancy == FREE).any()
    with pytest.raises(ValueError, match="no scans"):
        build_map([])


def test_filter_params_are_the_config_section():
    """FilterParams and MotionNoise declare no defaults of their own: every field is the
    config key of the same name (noise_<field> for the noise), and a changed key arrives."""
    from dataclasses import fields

    from quadd.estimation.mcl.motion import MotionNoise

    cfg = replace(MclConfig(), beams=17, noise_floor_xy_m=0.02, converged_weight=0.8)
    p = FilterParams.from_config(cfg)
    for f in fields(FilterParams):
        if f.name != "noise":
            assert getattr(p, f.name) == getattr(cfg, f.name), f.name
    for f in fields(MotionNoise):
        assert getattr(p.noise, f.name) == getattr(cfg, "noise_" + f.name), f.name
    assert (p.beams, p.noise.floor_xy_m, p.converged_weight) == (17, 0.02, 0.8)
