"""Yaw P (eq. 7): wrapping, sign, bumpless frame switch, step response against a simple plant.

Plant (the brief's simulated vehicle): yaw rate = 3 rad/s × (pilot + program yaw stick)
through a first-order lag of 0.1 s, run at 50 Hz through the real mixer (±20 %, FC integer
offsets).
"""

from __future__ import annotations

import itertools
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from quadd.config.control import YawControlConfig
from quadd.control.mixer import Demand, Mixer
from quadd.control.yaw import YawP, wrap_angle
from quadd.msg.fc import FcRc

DT = 0.02
RATE_PER_STICK = 3.0  # rad/s at full deflection
LAG_S = 0.1
HALF_DEG = math.radians(0.5)


def fly(yaw: YawP, psi0: float, seconds: float, pilot_yaw_at=None) -> list[float]:
    """Yaw [rad] at every tick; the estimate is the true yaw (odom frame)."""
    mixer = Mixer(0.2, "direct", engage_ramp_s=0.0)
    psi, rate = psi0, 0.0
    out = []
    for k in range(int(seconds / DT)):
        t = k * DT
        pilot = pilot_yaw_at(t) if pilot_yaw_at else 0.0
        y = yaw.step(wrap_angle(psi), None)
        rc = FcRc(stamp=t, seq=k, nick=0, roll=0, yaw=pilot, gas=0.5, autonomy=True)
        cmd = mixer.mix(t, k, rc, Demand(yaw=y.offset, yaw_stamp=t)).command
        for _ in range(10):
            h = DT / 10
            rate += (RATE_PER_STICK * (pilot + cmd.yaw) - rate) * h / LAG_S
            psi += rate * h
        out.append(psi)
    return out


def time_to_band(psis: list[float], target: float, band: float) -> float:
    """First time after which |ψ − target| stays within ``band``."""
    for i in range(len(psis) - 1, -1, -1):
        if abs(wrap_angle(psis[i] - target)) > band:
            return (i + 1) * DT
    return 0.0


@given(a=st.floats(-1e6, 1e6))
def test_wrap_range_and_equivalence(a):
    w = wrap_angle(a)
    assert -math.pi < w <= math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-6)
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-6)


def test_wrap_edges():
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi)
    with pytest.raises(ValueError):
        wrap_angle(math.nan)


def test_sign_opposes_error_and_takes_the_short_way():
    y = YawP(kp=1.0, target_rad=0.0)
    assert y.step(0.3, None).offset == pytest.approx(-0.3)  # left of target → turn right
    # across ±π: at 179° with target −179° the short way is +2°, counter-clockwise
    y = YawP(kp=1.0, target_rad=math.radians(-179))
    out = y.step(math.radians(179), None)
    assert out.error_rad == pytest.approx(math.radians(-2))
    assert out.offset > 0


@pytest.mark.parametrize("deg", [5, 30, 45])
def test_step_response_back_within_half_degree_in_2_s(deg):
    y = YawP(YawControlConfig().kp, 0.0)
    psis = fly(y, math.radians(deg), seconds=4)
    assert time_to_band(psis, 0.0, HALF_DEG) < 2.0
    overshoot = max(-p for p in psis) if deg > 0 else 0.0
    assert overshoot < HALF_DEG  # measured ≈ 0.02° at Kp 1


def test_pilot_disturbance_then_recovery():
    """The pilot yaws at half stick for 0.5 s (the program fights with its 20 %), releases."""
    y = YawP(YawControlConfig().kp, 0.0)
    psis = fly(y, 0.0, seconds=5, pilot_yaw_at=lambda t: 0.5 if 1.0 <= t < 1.5 else 0.0)
    peak = max(psis)
    assert peak > math.radians(20)  # the pilot overpowers the program
    after_release = psis[int(1.5 / DT):]
    assert time_to_band(after_release, 0.0, HALF_DEG) < 2.0


def test_rate_limit_is_the_authority():
    """With ±20 % the program turns at most 0.2 × 3 rad/s: 90° cannot be undone in 2 s."""
    y = YawP(YawControlConfig().kp, 0.0)
    psis = fly(y, math.radians(90), seconds=2)
    assert abs(psis[-1]) > math.radians(10)
    speed = max(abs(b - a) for a, b in itertools.pairwise(psis)) / DT
    assert speed <= 0.2 * RATE_PER_STICK + 1e-6


def test_frame_switch_is_bumpless_both_ways():
    y = YawP(kp=1.0, target_rad=0.1)
    a = y.step(0.05, None)  # odom only
    assert a.frame == "odom"
    # MCL converges: map yaw differs from odom by +1.0 rad; the offset must not jump
    b = y.step(0.05, 1.05)
    assert b.frame == "map"
    assert b.offset == pytest.approx(a.offset)
    assert b.target_rad == pytest.approx(1.1)
    # MCL lost: back to odom, still no jump
    c = y.step(0.05, None)
    assert c.frame == "odom" and c.offset == pytest.approx(a.offset)
    # odom lost while MCL is fresh: the last offset is used
    d = y.step(None, 1.05)
    assert d.frame == "map" and d.offset == pytest.approx(a.offset)
    assert y.step(None, None) is None


def test_frame_switch_across_pi():
    y = YawP(kp=1.0, target_rad=math.radians(170))
    a = y.step(math.radians(175), None)
    b = y.step(math.radians(175), math.radians(-175))  # map = odom + 10°, wrapped
    assert b.offset == pytest.approx(a.offset)
    assert abs(wrap_angle(b.target_rad - math.pi)) < 1e-9  # 170° + 10° = ±180°


def test_output_limit_and_bad_gain():
    y = YawP(kp=10.0, limit=0.2)
    assert y.step(1.0, None).offset == -0.2
    with pytest.raises(ValueError):
        YawP(kp=-1.0)


def test_target_slews_to_the_map_goal_after_the_bumpless_switch():
    """Odometry drifted 1° before MCL converged: the switch keeps the command, then the
    target moves to the configured map heading (0) at ≤ GOAL_SLEW_RADPS — never a jump."""
    from quadd.control.yaw import GOAL_SLEW_RADPS

    y = YawP(kp=1.0, target_rad=0.0)
    a = y.step(0.0, None, DT)  # holding odom 0, which is truly at map +1°
    one = math.radians(1.0)
    b = y.step(0.0, one, DT)
    assert b.frame == "map" and b.offset == pytest.approx(a.offset)
    assert b.target_rad == pytest.approx(one)
    targets = [y.step(0.0, one, DT).target_rad for _ in range(20)]
    steps = [abs(q - p) for p, q in itertools.pairwise([one, *targets])]
    assert max(steps) <= GOAL_SLEW_RADPS * DT + 1e-12
    assert targets[-1] == pytest.approx(0.0, abs=1e-12)  # 1° at 5°/s: 0.2 s
    # a target set while on the map is the new goal; one set on odometry has none
    y.set_target(0.3)
    assert y.map_goal_rad == pytest.approx(0.3)
    y.step(0.0, None, DT)
    y.set_target(0.1)
    assert y.map_goal_rad is None


def test_fusion_neither_drifts_nor_jitters():
    """Odometry drifting 0.1°/s, MCL unbiased with 1° noise at 10 Hz: the fused yaw's error is
    a fraction of MCL's own and bounded by drift·τ plus filtered noise; a jump of the pose beyond
    FUSION_RESET_RAD (re-localisation) is taken at once."""
    import numpy as np

    from quadd.control.yaw import YawFusion

    rng = np.random.default_rng(1)
    f = YawFusion(tau_s=3.0)
    errs, mcl_errs = [], []
    for k in range(600):  # 60 s of scans
        t = 0.1 * k
        truth = 0.3 * math.sin(t / 5)
        odom = truth - 0.5 + math.radians(0.1) * t  # another origin, and drift
        mcl = truth + math.radians(1.0) * rng.normal()
        f.add_odometry(t, odom)
        assert f.add_pose(t, mcl)
        if t > 10:
            errs.append(abs(wrap_angle(f.yaw(odom) - truth)))
            mcl_errs.append(abs(wrap_angle(mcl - truth)))
    rms = math.sqrt(sum(e * e for e in errs) / len(errs))
    mcl_rms = math.sqrt(sum(e * e for e in mcl_errs) / len(mcl_errs))
    # drift lag 0.1°/s·τ = 0.3°, noise 1°·√(0.1 s / 2τ) ≈ 0.13°: measured 0.29° rms, 0.60° max
    assert rms < math.radians(0.4) and rms < 0.4 * mcl_rms
    assert max(errs) < math.radians(0.75)
    f.add_odometry(60.1, 0.0)
    assert f.add_pose(60.1, 1.0)  # 57° away: reset, not filtered
    assert f.yaw(0.0) == pytest.approx(1.0)
    assert not f.add_pose(70.0, 1.0)  # no odometry near that stamp
    with pytest.raises(ValueError):
        YawFusion(0.0)
