"""Altitude filter: hover, climb, a box under the mirror beams, outliers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadd.config.estimation import AltitudeConfig
from quadd.estimation.altitude import GRAVITY_MPS2, make_altitude_filter

IMU_DT_S = 0.01
SCAN_EVERY = 10  # laser at 10 Hz, IMU at 100 Hz


def _fly(z_of_t, surface_of_t, seconds=8.0, acc_bias=0.15, seed=3, spikes=()):
    """Run the filter on a vertical trajectory; returns (times, true z, estimates)."""
    rng = np.random.default_rng(seed)
    f = make_altitude_filter(AltitudeConfig())
    n = int(seconds / IMU_DT_S)
    out = []
    h = 1e-3
    for k in range(n):
        t = k * IMU_DT_S
        a_true = (z_of_t(t + h) - 2 * z_of_t(t) + z_of_t(t - h)) / (h * h)
        roll, pitch = 0.05 * math.sin(t), -0.04 * math.cos(0.7 * t)
        # specific force in the body frame: R(roll, pitch)ᵀ · (0, 0, g + a) + bias along z
        up = np.array([0.0, 0.0, GRAVITY_MPS2 + a_true])
        cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
        r = np.array([[cp, sp * sr, sp * cr], [0, cr, -sr], [-sp, cp * sr, cp * cr]])
        acc = r.T @ up + np.array([0.0, 0.0, acc_bias]) + rng.normal(0, 0.05, 3)
        f.predict(t, tuple(acc), roll, pitch)
        if k % SCAN_EVERY == 0:
            d = z_of_t(t) - surface_of_t(t) + rng.normal(0, 0.01)
            if k in spikes:
                d += 0.6
            est = f.update(t, d)
            out.append((t, z_of_t(t), est))
    return f, out


def test_hover_converges_and_estimates_the_bias() -> None:
    f, out = _fly(lambda t: 1.0, lambda t: 0.0)
    last = out[-1][2]
    assert last.z_m == pytest.approx(1.0, abs=0.02)
    assert last.acc_bias_mps2 == pytest.approx(0.15, abs=0.08)
    assert last.variance_m2 < 0.02 ** 2
    assert f.rejected == 0


def test_climb_is_tracked() -> None:
    def z(t):
        return 0.5 + 0.5 * (1 - math.cos(0.8 * t))
    _f, out = _fly(z, lambda t: 0.0)
    err = [abs(e.z_m - zt) for t, zt, e in out if t > 2.0]
    assert max(err) < 0.05
    vz_true = 0.4 * math.sin(0.8 * out[-1][0])
    assert out[-1][2].vz_mps == pytest.approx(vz_true, abs=0.1)


def test_box_under_the_mirror_does_not_move_the_height() -> None:
    box = 0.4

    def surface(t):
        return box if 3.0 <= t < 5.0 else 0.0
    f, out = _fly(lambda t: 1.2, surface)
    during = [e for t, _, e in out if 3.3 < t < 5.0]
    after = [e for t, _, e in out if t > 5.3]
    assert all(abs(e.z_m - 1.2) < 0.04 for e in during + after)
    assert during[-1].surface_offset_m == pytest.approx(box, abs=0.05)
    assert after[-1].surface_offset_m == 0.0
    assert sum(e.level_change for _, _, e in out) == 2
    assert f.level_changes == 2


def test_box_without_step_detection_would_drop_the_vehicle() -> None:
    """The same run with the step logic disabled (huge thresholds): the estimate follows d."""
    cfg = AltitudeConfig(step_threshold_m=10.0, outlier_sigma=1e6)
    f = make_altitude_filter(cfg)
    f.update(0.0, 1.2)
    for k in range(1, 40):
        f.predict(k * 0.01, (0.0, 0.0, GRAVITY_MPS2), 0.0, 0.0)
        if k % 10 == 0:
            est = f.update(k * 0.01, 0.8)
    assert est.z_m < 1.0


def test_single_outlier_is_rejected() -> None:
    f, out = _fly(lambda t: 1.0, lambda t: 0.0, seconds=4.0, spikes=(200,))
    assert f.rejected == 1
    assert f.level_changes == 0
    assert all(abs(e.z_m - 1.0) < 0.04 for t, _, e in out if t > 1.5)


def test_nan_distance_is_ignored_and_old_samples_too() -> None:
    f = make_altitude_filter(AltitudeConfig())
    assert f.update(0.0, math.nan) is None
    f.update(0.0, 1.0)
    assert f.predict(0.01, (0, 0, GRAVITY_MPS2), 0, 0)
    assert not f.predict(0.005, (0, 0, GRAVITY_MPS2), 0, 0)
