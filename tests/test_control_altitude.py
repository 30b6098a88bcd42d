"""Altitude PID (eq. 6): step response, disturbance rejection and windup against a simple plant.

Plant (the simulated vehicle of the brief): thrust ∝ gas through a 50 ms motor lag, hover at
``hover_true``; vertical acceleration g·(thrust/hover_true − 1). The loop runs at 50 Hz through
the real mixer, so the FC's gas quantisation and the ±20 % window are part of the test.
"""

from __future__ import annotations

import math

import pytest

from quadd.config.control import AltitudeControlConfig
from quadd.control.altitude import AltitudePid
from quadd.control.mixer import Demand, Mixer
from quadd.msg.fc import FcRc

G = 9.81
DT = 0.02  # the 50 Hz loop


def fly(pid: AltitudePid, *, z0: float, target: float, seconds: float, hover_true: float = 0.5,
        pilot_gas: float = 0.5, gas_mode: str = "direct", pilot_gas_at=None,
        motor_lag_s: float = 0.05) -> list[float]:
    """Heights [m] at every tick of a closed-loop flight."""
    mixer = Mixer(0.2, gas_mode, engage_ramp_s=0.0)
    z, vz, thrust = z0, 0.0, hover_true
    zs = []
    for k in range(int(seconds / DT)):
        t = k * DT
        p = pilot_gas_at(t) if pilot_gas_at else pilot_gas
        rc = FcRc(stamp=t, seq=k, nick=0, roll=0, yaw=0, gas=p, autonomy=True)
        if not pid.engaged:
            pid.engage(z, vz, p)
        lo, hi = mixer.gas_window(t, p)
        out = pid.step(z, vz, target, DT, lo, hi)
        cmd = mixer.mix(t, k, rc, Demand(gas=out.gas, gas_stamp=t)).command
        gas = min(p, cmd.gas) if gas_mode == "limit" else cmd.gas
        for _ in range(10):  # plant integrated at 2 ms
            h = DT / 10
            thrust += (gas - thrust) * h / motor_lag_s
            vz += G * (thrust / hover_true - 1.0) * h
            z += vz * h
            if z < 0:  # the floor
                z, vz = 0.0, max(vz, 0.0)
        zs.append(z)
    return zs


def settling_time(zs: list[float], target: float, band: float) -> float:
    for i in range(len(zs) - 1, -1, -1):
        if abs(zs[i] - target) > band:
            return (i + 1) * DT
    return 0.0


def default_pid(**kw) -> AltitudePid:
    return AltitudePid.from_config(AltitudeControlConfig(**kw))


def test_step_response_default_gains():
    zs = fly(default_pid(), z0=0.3, target=0.6, seconds=8)
    overshoot = (max(zs) - 0.6) / 0.3
    assert overshoot < 0.05  # measured ≈ 0.5 %
    assert settling_time(zs, 0.6, 0.02) < 2.5  # measured ≈ 1.8 s
    assert abs(zs[-1] - 0.6) < 0.005


def test_pure_eq6_step_without_reference_model():
    """target_rate_mps = 0: the target steps, eq. 6 exactly — still stable and settling."""
    zs = fly(default_pid(target_rate_mps=0.0), z0=0.3, target=0.6, seconds=10)
    assert (max(zs) - 0.6) / 0.3 < 0.3  # a step through PID zeros overshoots more
    assert settling_time(zs, 0.6, 0.02) < 6.0
    assert abs(zs[-1] - 0.6) < 0.005


def test_wrong_hover_feed_forward_is_integrated_away():
    """The vehicle needs 0.55 but the feed-forward (pilot's stick) is 0.5."""
    pid = default_pid(hover_from_pilot=True)
    zs = fly(pid, z0=0.6, target=0.6, seconds=15, hover_true=0.55)
    assert min(zs) > 0.45  # the sag before the integral catches up
    assert abs(zs[-1] - 0.6) < 0.005
    assert pid.integral == pytest.approx(-0.05, abs=0.01)  # −I ≈ the missing 0.05 of gas


def test_take_off_from_the_floor_limit_mode_pilot_above_hover():
    """Stock firmware: the pilot holds 0.65, the program can only take gas off."""
    pid = default_pid(hover_from_pilot=False)
    zs = fly(pid, z0=0.0, target=0.6, seconds=10, gas_mode="limit", pilot_gas=0.65)
    assert max(zs) < 0.6 + 0.06
    assert abs(zs[-1] - 0.6) < 0.01


def test_default_feed_forward_suits_stock_firmware():
    """Limit mode, the pilot holds 0.6 above the 0.5 hover (as in the paper scenario): the
    configured hover feed-forward (default) barely overshoots; the pilot's stick as
    feed-forward is 0.1 too high and the integral has to work it off."""
    def peak(from_pilot: bool) -> float:
        zs = fly(default_pid(hover_from_pilot=from_pilot), z0=0.3, target=0.6, seconds=20,
                 gas_mode="limit", pilot_gas=0.6)
        assert abs(zs[-1] - 0.6) < 0.01
        return max(zs) - 0.6

    assert not AltitudeControlConfig().hover_from_pilot
    assert peak(False) < 0.02  # measured ≈ 0.4 cm
    assert peak(True) > 0.05  # measured ≈ 12.7 cm


def test_anti_windup_while_pilot_holds_no_room():
    """Limit mode, pilot stick at 0.45 < hover: the program cannot climb (window tops at the
    stick). The integral must not wind up; when the pilot gives room the overshoot is small."""
    pid = default_pid(hover_from_pilot=False, target_rate_mps=0.0)
    integrals = []

    def pilot(t: float) -> float:
        integrals.append(pid.integral)
        return 0.45 if t < 5.0 else 0.6

    zs = fly(pid, z0=0.3, target=0.6, seconds=15, gas_mode="limit", pilot_gas_at=pilot)
    n_hold = int(5.0 / DT)
    assert max(abs(i) for i in integrals[:n_hold]) <= 0.2 + 1e-12  # the cap
    # conditional integration: below the target with the output at its top, I never grows
    # towards more gas (negative I = more gas)
    assert min(integrals[:n_hold]) > -0.01
    assert max(zs[n_hold:]) < 0.6 + 0.1
    assert abs(zs[-1] - 0.6) < 0.01


def test_windup_comparison_with_a_naive_integral():
    """The same hold with anti-windup disabled overshoots far more: the test can tell."""
    class Naive(AltitudePid):
        def step(self, z_m, vz_mps, target_m, dt_s, gas_min=0.0, gas_max=1.0):
            return super().step(z_m, vz_mps, target_m, dt_s, -math.inf, math.inf)

    def pilot(t: float) -> float:
        return 0.45 if t < 5.0 else 0.6

    cfg = AltitudeControlConfig(hover_from_pilot=False, target_rate_mps=0.0)
    naive = Naive(cfg.kp, cfg.ki, cfg.kd, cfg.hover_gas, False, cfg.integral_limit, 0.0)
    good = AltitudePid.from_config(cfg)
    z_naive = fly(naive, z0=0.3, target=0.6, seconds=15, gas_mode="limit", pilot_gas_at=pilot)
    z_good = fly(good, z0=0.3, target=0.6, seconds=15, gas_mode="limit", pilot_gas_at=pilot)
    assert max(z_naive) - 0.6 > 2 * (max(z_good) - 0.6)


def test_bumpless_engage_first_output_is_pilot_stick():
    pid = default_pid(hover_from_pilot=True)
    pid.engage(z_m=0.2, vz_mps=0.3, pilot_gas=0.57)
    out = pid.step(0.2, 0.3, 0.6, DT)
    assert out.gas == pytest.approx(0.57, abs=0.01)
    pid = default_pid(hover_from_pilot=True, target_rate_mps=0.0)
    pid.engage(z_m=0.6, vz_mps=-0.2, pilot_gas=0.52)  # at target, sinking: D is absorbed
    assert pid.step(0.6, -0.2, 0.6, DT).gas == pytest.approx(0.52, abs=1e-3)


def test_signs_more_gas_below_target_and_when_sinking():
    pid = default_pid(target_rate_mps=0.0)
    pid.engage(0.6, 0.0, 0.5)
    assert pid.step(0.4, 0.0, 0.6, DT).gas > 0.5
    pid.engage(0.6, 0.0, 0.5)
    assert pid.step(0.8, 0.0, 0.6, DT).gas < 0.5
    pid.engage(0.6, 0.0, 0.5)
    assert pid.step(0.6, -0.5, 0.6, DT).gas > 0.5


def test_bad_inputs_raise():
    pid = default_pid()
    with pytest.raises(RuntimeError):
        pid.step(0.5, 0.0, 0.6, DT)
    pid.engage(0.5, 0.0, 0.5)
    with pytest.raises(ValueError):
        pid.step(math.nan, 0.0, 0.6, DT)
    with pytest.raises(ValueError):
        AltitudePid(-1.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        AltitudePid(0.1, 0.0, 0.0, hover_gas=1.5)
