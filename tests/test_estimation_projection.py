"""Eq. 1–2 analytically: a known attitude in a known room gives the known points and floor."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadd.config.estimation import ProjectionConfig
from quadd.estimation.projection import Projector, attitude_at, make_projector
from quadd.estimation.transforms import rot_zyx, se3_from_xyzrpy
from tests.test_estimation_rooms import URG_ANGLES

HALF_ROOM_M = 2.0  # walls at x, y = ±2 m
CEILING_M = 3.0
HEIGHT_M = 1.2  # IMU above the floor


def _cast_box(origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Ranges from ``origin`` along unit ``dirs`` (N, 3) to the walls, floor and ceiling of the
    box room (floor z = 0)."""
    t = np.full(dirs.shape[0], np.inf)
    bounds = ((-HALF_ROOM_M, HALF_ROOM_M), (-HALF_ROOM_M, HALF_ROOM_M), (0.0, CEILING_M))
    for axis, (lo, hi) in enumerate(bounds):
        d = dirs[:, axis]
        with np.errstate(divide="ignore", invalid="ignore"):
            for plane in (lo, hi):
                ti = (plane - origin[axis]) / d
                t = np.where((ti > 1e-9) & (ti < t), ti, t)
    return t


def _scan_in_room(cfg: ProjectionConfig, roll: float, pitch: float) -> np.ndarray:
    r_wi = rot_zyx(roll, pitch, 0.0)
    imu = np.array([0.0, 0.0, HEIGHT_M])
    ranges = np.empty(URG_ANGLES.shape)
    beams = np.stack((np.cos(URG_ANGLES), np.sin(URG_ANGLES), np.zeros_like(URG_ANGLES)), 1)
    for pose, sl in ((cfg.imu_to_laser, slice(cfg.mirror_last_beam + 1, None)),
                     (cfg.imu_to_mirror, slice(cfg.mirror_first_beam, cfg.mirror_last_beam + 1))):
        r_is, t_is = se3_from_xyzrpy(pose)
        origin = imu + r_wi @ t_is
        dirs = beams[sl] @ (r_wi @ r_is).T
        ranges[sl] = _cast_box(origin, dirs)
    return ranges


@pytest.mark.parametrize(("roll_deg", "pitch_deg"), [(0, 0), (4, 0), (0, -6), (5, 3)])
def test_known_attitude_in_known_room(roll_deg, pitch_deg) -> None:
    cfg = ProjectionConfig()
    roll, pitch = math.radians(roll_deg), math.radians(pitch_deg)
    ranges = _scan_in_room(cfg, roll, pitch)
    out = make_projector(cfg).project(ranges, URG_ANGLES, roll, pitch)
    # every planar endpoint lies on a wall of the room, in the level frame centred at the IMU
    assert out.points_m.shape == (682 - 12, 2)
    np.testing.assert_allclose(np.abs(out.points_m).max(axis=1), HALF_ROOM_M, atol=1e-9)
    assert out.n_floor == 12
    assert out.floor_m == pytest.approx(HEIGHT_M, abs=1e-9)
    assert out.floor_spread_m == pytest.approx(0.0, abs=1e-9)


def test_ignoring_the_attitude_is_wrong() -> None:
    cfg = ProjectionConfig()
    roll = math.radians(8)
    ranges = _scan_in_room(cfg, roll, 0.0)
    out = make_projector(cfg).project(ranges, URG_ANGLES, 0.0, 0.0)
    assert np.abs(np.abs(out.points_m).max(axis=1) - HALF_ROOM_M).max() > 0.01
    assert abs(out.floor_m - HEIGHT_M) > 0.005


def test_invalid_and_max_range_beams_are_dropped() -> None:
    p = Projector((0,) * 6, (0,) * 6, None, 0.1, 5.0)
    r = np.array([1.0, 0.0, np.nan, 0.05, 5.0, 7.0, 2.0])
    a = np.linspace(-1, 1, r.size)
    out = p.project(r, a, 0.0, 0.0, device_min_m=0.02, device_max_m=5.6)
    np.testing.assert_allclose(out.points_m, [[math.cos(a[0]), math.sin(a[0])],
                                              [2 * math.cos(a[6]), 2 * math.sin(a[6])]])
    assert math.isnan(out.floor_m)
    assert out.n_floor == 0


def test_no_valid_mirror_beam_gives_nan_floor() -> None:
    cfg = ProjectionConfig()
    r = np.full(682, 2.0)
    r[:12] = 0.0
    out = make_projector(cfg).project(r, URG_ANGLES, 0.0, 0.0)
    assert math.isnan(out.floor_m) and out.n_floor == 0
    assert out.points_m.shape == (670, 2)


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="empty"):
        Projector((0,) * 6, (0,) * 6, (5, 2), 0.0, 1.0)
    with pytest.raises(ValueError, match="shapes"):
        Projector((0,) * 6, (0,) * 6, None, 0.0, 1.0).project(np.ones(3), np.ones(4), 0, 0)


def test_attitude_interpolation() -> None:
    st, ro, pi = [0.0, 0.01, 0.02], [0.0, 0.1, 0.2], [0.0, -0.1, -0.2]
    assert attitude_at(st, ro, pi, 0.015, 0.05) == pytest.approx((0.15, -0.15))
    assert attitude_at(st, ro, pi, 0.06, 0.05) == pytest.approx((0.2, -0.2))
    assert attitude_at(st, ro, pi, 0.08, 0.05) is None
    assert attitude_at([], [], [], 0.0, 0.05) is None
    # across a gap, the nearest fresh sample is used, never a stale interpolation
    assert attitude_at([0.0, 1.0], [0.0, 1.0], [0.0, 1.0], 0.5, 0.05) is None
    assert attitude_at([0.0, 1.0], [0.0, 1.0], [0.0, 1.0], 0.97, 0.05) == (1.0, 1.0)


def test_reused_angle_array_gives_the_same_projection() -> None:
    """A driver's read-only angle array is reused between scans (its cos and sin kept): the
    endpoints and the floor's median are those of a fresh copy, also for an even count of
    mirror beams and after the array changes."""
    cfg = ProjectionConfig()
    ranges = _scan_in_room(cfg, math.radians(3), math.radians(-2))
    shared = URG_ANGLES.copy()
    shared.setflags(write=False)
    proj = make_projector(cfg)
    for angles in (shared, shared, URG_ANGLES.copy()):
        got = proj.project(ranges, angles, math.radians(3), math.radians(-2))
        fresh = make_projector(cfg).project(ranges, URG_ANGLES.copy(), math.radians(3),
                                            math.radians(-2))
        assert np.array_equal(got.points_m, fresh.points_m)
        assert got.floor_m == fresh.floor_m and got.floor_spread_m == fresh.floor_spread_m
    odd = ranges.copy()
    odd[cfg.mirror_first_beam] = np.nan  # 11 valid mirror beams: the middle one
    down = proj.project(odd, shared, math.radians(3), math.radians(-2))
    assert down.n_floor == 11
    assert down.floor_m == pytest.approx(HEIGHT_M, abs=1e-9)
    shifted = shared + 0.01
    shifted.setflags(write=False)
    moved = proj.project(ranges, shifted, 0.0, 0.0)
    assert np.array_equal(moved.points_m,
                          make_projector(cfg).project(ranges, shifted.copy(), 0.0, 0.0).points_m)
