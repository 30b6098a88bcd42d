"""The mixer's guarantee, as hypothesis properties over all inputs (issue 7, DESIGN rule 8).

The FC model here is written from protocols/mikrokopter.md §6.1 independently of the mixer:
Nick/Roll/Gier are s8 offsets added to the pilot's sticks, Gas is a u8 that stock firmware
applies as min(StickGas, Gas) and a fork applies directly.
"""

from __future__ import annotations

import itertools
import math

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from quadd.config.control import MixerConfig
from quadd.control.mixer import Demand, Mixer
from quadd.msg.fc import FcCommand, FcRc

FS = 120  # stick full scale, FC units
GAS_FS = 240  # StickGas full scale

stick = st.floats(-1.0, 1.0)
any_float = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.none())
demand_val = st.one_of(st.floats(-5, 5), any_float)
fraction = st.floats(0.001, 0.20)
mode = st.sampled_from(["limit", "direct"])


def rc_msg(stamp: float, nick=0.0, roll=0.0, yaw=0.0, gas=0.6, autonomy=True,
           signal_ok=True) -> FcRc:
    return FcRc(stamp=stamp, seq=0, nick=nick, roll=roll, yaw=yaw, gas=gas, autonomy=autonomy,
                signal_ok=signal_ok)


def fc_applied(cmd: FcCommand, pilot: FcRc, gas_mode: str) -> dict[str, float]:
    """What the FC adds to the pilot's sticks, in FC units, after its own integer encoding."""
    stick_gas = round(pilot.gas * GAS_FS)
    if not cmd.active:
        return {"nick": 0, "roll": 0, "yaw": 0, "gas": 0}
    if gas_mode == "limit":  # 1.0 = no limit: the driver sends the u8 maximum
        gas = min(stick_gas, 255 if cmd.gas >= 1.0 else round(cmd.gas * GAS_FS))
    else:
        gas = round(cmd.gas * GAS_FS)
    return {"nick": round(cmd.nick * FS), "roll": round(cmd.roll * FS),
            "yaw": round(cmd.yaw * FS), "gas": gas - stick_gas}


@settings(max_examples=400, deadline=None)
@given(f=fraction, gas_mode=mode, ramp=st.floats(0, 2), nick=stick, roll=stick, yaw=stick,
       gas=st.floats(0.0, 1.0), autonomy=st.booleans(), rc_age=st.floats(-0.5, 1.0),
       d_nick=demand_val, d_roll=demand_val, d_yaw=demand_val, d_gas=demand_val,
       ages=st.tuples(*[st.floats(-1.0, 2.0)] * 4), t_engage=st.floats(0, 3),
       inhibit=st.booleans())
def test_program_part_within_fraction_on_every_axis(f, gas_mode, ramp, nick, roll, yaw, gas,
                                                    autonomy, rc_age, d_nick, d_roll, d_yaw,
                                                    d_gas, ages, t_engage, inhibit):
    m = Mixer(f, gas_mode, 0.2, 0.3, 0.3, ramp, FS)
    now = 100.0
    rc = rc_msg(now - rc_age, nick, roll, yaw, gas, autonomy)
    d = Demand(nick=d_nick, nick_stamp=now - ages[0], roll=d_roll, roll_stamp=now - ages[1],
               yaw=d_yaw, yaw_stamp=now - ages[2], gas=d_gas, gas_stamp=now - ages[3])
    # a first tick starts the ramps, a later one sees some authority
    m.mix(now - t_engage, 0, rc_msg(now - t_engage - rc_age, nick, roll, yaw, gas, autonomy),
          Demand(nick=d_nick, nick_stamp=now - t_engage - ages[0], roll=d_roll,
                 roll_stamp=now - t_engage - ages[1], yaw=d_yaw,
                 yaw_stamp=now - t_engage - ages[2], gas=d_gas,
                 gas_stamp=now - t_engage - ages[3]))
    r = m.mix(now, 1, rc, d, inhibit=inhibit)
    parts = {"nick": r.nick, "roll": r.roll, "yaw": r.yaw, "gas": r.gas}
    # in our numbers
    for axis, part in parts.items():
        assert abs(part) <= f + 1e-12, (axis, part)
    assert r.fraction == pytest.approx(max(abs(p) for p in parts.values()))
    assert r.fraction <= f + 1e-12
    # on the vehicle, after the FC's integer encoding and its gas rule
    fc = fc_applied(r.command, rc, gas_mode)
    for axis in ("nick", "roll", "yaw"):
        assert abs(fc[axis]) <= f * FS + 1e-9, (axis, fc)
        assert fc[axis] == round(parts[axis] * FS)  # reported part = what the FC applies
    assert abs(fc["gas"]) <= f * GAS_FS + 1e-9
    assert fc["gas"] == round(parts["gas"] * GAS_FS)
    if gas_mode == "limit":
        assert fc["gas"] <= 0  # stock firmware: the program can only take gas off
    assert all(math.isfinite(v) for v in (r.command.nick, r.command.roll, r.command.yaw,
                                          r.command.gas))
    assert 0.0 <= r.command.gas <= 255 / GAS_FS


@settings(max_examples=200, deadline=None)
@given(f=fraction, gas_mode=mode, gas=st.floats(0.0, 1.0), d=st.floats(-1, 1),
       dg=st.floats(0, 1), rc_age=st.floats(0.2001, 100.0))
def test_stale_rc_gives_neutral_command(f, gas_mode, gas, d, dg, rc_age):
    m = Mixer(f, gas_mode, max_age_rc_s=0.2)
    now = 50.0
    r = m.mix(now, 3, rc_msg(now - rc_age, gas=gas),
              Demand(nick=d, nick_stamp=now, roll=d, roll_stamp=now, yaw=d, yaw_stamp=now,
                     gas=dg, gas_stamp=now))
    assert not r.command.active
    assert (r.nick, r.roll, r.yaw, r.gas, r.fraction) == (0, 0, 0, 0, 0)
    assert r.stale == ("rc",)
    assert r.command.stamp == now and r.command.seq == 3


@settings(max_examples=100, deadline=None)
@given(f=fraction, gas_mode=mode, gas=st.floats(0.0, 1.0), d=st.floats(-1, 1),
       rc_age=st.floats(0.0, 0.4))
def test_callers_rc_check_is_the_mixers_own(f, gas_mode, gas, d, rc_age):
    """``rc_ok`` from rc_usable gives the mix of no ``rc_ok``; False is a stale rc."""
    now = 50.0
    rc = rc_msg(now - rc_age, gas=gas)
    dem = Demand(nick=d, nick_stamp=now, roll=d, roll_stamp=now, yaw=d, yaw_stamp=now,
                 gas=gas, gas_stamp=now)
    m, given_ok, refused = (Mixer(f, gas_mode, max_age_rc_s=0.2) for _ in range(3))
    assert given_ok.mix(now, 1, rc, dem, rc_ok=m.rc_usable(now, rc)) == m.mix(now, 1, rc, dem)
    r = refused.mix(now, 1, rc, dem, rc_ok=False)
    assert not r.command.active and r.stale == ("rc",)


@settings(max_examples=200, deadline=None)
@given(f=fraction, gas_mode=mode, gas=st.floats(0.0, 1.0), d=st.floats(-1, 1),
       dg=st.floats(0, 1), inhibit=st.booleans())
def test_switch_off_or_inhibit_gives_neutral_command(f, gas_mode, gas, d, dg, inhibit):
    m = Mixer(f, gas_mode)
    now = 5.0
    dem = Demand(yaw=d, yaw_stamp=now, gas=dg, gas_stamp=now)
    r = m.mix(now, 0, rc_msg(now, gas=gas, autonomy=inhibit), dem, inhibit=inhibit)
    assert not r.command.active and r.fraction == 0 and not r.engaged


@settings(max_examples=300, deadline=None)
@given(f=fraction, gas_mode=mode, gas=st.floats(0.0, 1.0), d=st.floats(-1, 1),
       dg=st.floats(0, 1), h_age=st.floats(0.3001, 50), y_age=st.floats(0.3001, 50))
def test_stale_estimate_zeroes_that_axis(f, gas_mode, gas, d, dg, h_age, y_age):
    now = 20.0
    rc = rc_msg(now, gas=gas)
    # height stale, yaw fresh
    m = Mixer(f, gas_mode, engage_ramp_s=0.0)
    r = m.mix(now, 0, rc, Demand(yaw=d, yaw_stamp=now, gas=dg, gas_stamp=now - h_age))
    assert r.gas == 0 and "height" in r.stale
    assert fc_applied(r.command, rc, gas_mode)["gas"] == 0
    assert r.yaw == round(max(-f, min(f, d)) * FS) / FS or abs(r.yaw) <= f
    # yaw stale, height fresh
    m = Mixer(f, gas_mode, engage_ramp_s=0.0)
    r = m.mix(now, 0, rc, Demand(yaw=d, yaw_stamp=now - y_age, gas=dg, gas_stamp=now))
    assert r.yaw == 0 and r.command.yaw == 0 and "yaw" in r.stale


@given(bad=st.sampled_from(["nan_gas", "inf_yaw", "gas_high", "stick_high", "no_signal"]))
def test_invalid_rc_is_treated_as_stale(bad):
    now = 1.0
    kw = {"nan_gas": {"gas": math.nan}, "inf_yaw": {"yaw": math.inf}, "gas_high": {"gas": 1.2},
          "stick_high": {"nick": 1.5}, "no_signal": {"signal_ok": False}}[bad]
    r = Mixer().mix(now, 0, rc_msg(now, **kw), Demand(yaw=0.1, yaw_stamp=now))
    assert not r.command.active and r.stale == ("rc",)


def test_full_authority_values_limit_mode():
    """Golden numbers: f = 0.2, pilot gas 0.6 (StickGas 144), limit mode."""
    m = Mixer(0.2, "limit", engage_ramp_s=0.0)
    now = 0.0
    rc = rc_msg(now, yaw=0.5, gas=0.6)
    r = m.mix(now, 0, rc, Demand(yaw=0.7, yaw_stamp=now, gas=0.1, gas_stamp=now))
    assert r.command.active
    assert r.command.yaw == pytest.approx(24 / 120)  # clamped to +0.2: 24 FC units
    assert r.command.gas == pytest.approx(96 / 240)  # 144 − 48 units = pilot − 0.2
    assert r.gas == pytest.approx(-0.2) and r.fraction == pytest.approx(0.2)
    r = m.mix(now, 1, rc, Demand(yaw=-0.05, yaw_stamp=now, gas=0.9, gas_stamp=now))
    assert r.command.yaw == pytest.approx(-6 / 120)
    assert r.command.gas == pytest.approx(0.6)  # cannot add gas in limit mode
    assert r.gas == 0.0
    r = m.mix(now, 2, rc, Demand(yaw=0.0, yaw_stamp=now))  # no gas demand → no limit
    assert r.command.gas == 1.0 and r.gas == 0.0


def test_direct_mode_adds_gas_within_window():
    m = Mixer(0.2, "direct", engage_ramp_s=0.0)
    r = m.mix(0.0, 0, rc_msg(0.0, gas=0.5), Demand(gas=0.95, gas_stamp=0.0))
    assert r.command.gas == pytest.approx(0.7) and r.gas == pytest.approx(0.2)
    r = m.mix(0.0, 1, rc_msg(0.0, gas=0.5), Demand())  # no gas demand → the pilot's gas
    assert r.command.gas == pytest.approx(0.5) and r.gas == 0.0


def test_engage_ramp_grows_authority_linearly():
    m = Mixer(0.2, "direct", engage_ramp_s=0.5)
    seen = []
    for k in range(40):
        t = k * 0.02
        r = m.mix(t, k, rc_msg(t), Demand(yaw=1.0, yaw_stamp=t))
        seen.append(r.yaw)
    assert seen[0] == 0.0
    assert seen[12] == pytest.approx(math.floor(0.2 * (0.24 / 0.5) * FS) / FS)
    assert seen[-1] == pytest.approx(0.2)
    assert all(b >= a for a, b in itertools.pairwise(seen))
    # a stale episode restarts the ramp
    r = m.mix(1.0, 99, rc_msg(1.0), Demand(yaw=1.0, yaw_stamp=0.0))
    assert r.yaw == 0.0
    r = m.mix(1.02, 100, rc_msg(1.02), Demand(yaw=1.0, yaw_stamp=1.02))
    assert r.yaw == 0.0


def test_quantisation_holds_for_awkward_fraction():
    """f·120 is not whole: the FC's integer offset must still be ≤ f·120."""
    f = 0.123  # 14.76 FC units → 14 allowed, never 15
    m = Mixer(f, "direct", engage_ramp_s=0.0)
    r = m.mix(0.0, 0, rc_msg(0.0), Demand(yaw=1.0, yaw_stamp=0.0, nick=-1.0, nick_stamp=0.0))
    assert round(r.command.yaw * FS) == 14 and round(r.command.nick * FS) == -14


@pytest.mark.parametrize("kwargs", [{"max_fraction": 0.21}, {"max_fraction": 0.0},
                                    {"gas_mode": "add"}, {"max_age_rc_s": 0.0},
                                    {"engage_ramp_s": -1.0}, {"stick_full_scale": 0}])
def test_bad_parameters_raise(kwargs):
    with pytest.raises(ValueError):
        Mixer(**kwargs)


def test_from_config_and_config_cap():
    m = Mixer.from_config(MixerConfig(), "limit", 120)
    assert m.max_fraction == 0.20 and m.engage_ramp_s == MixerConfig().engage_ramp_s
    from quadd.config import ConfigError, loads
    with pytest.raises(ConfigError, match=r"control\.mixer\.max_fraction"):
        loads("[control.mixer]\nmax_fraction = 0.25\n")


@given(gas=st.floats(0.0, 1.0), f=fraction)
def test_gas_window_matches_mix(gas, f):
    for gas_mode in ("limit", "direct"):
        m = Mixer(f, gas_mode, engage_ramp_s=0.0)
        m.mix(0.0, 0, rc_msg(0.0, gas=gas), Demand(gas=gas, gas_stamp=0.0))
        lo, hi = m.gas_window(0.0, gas)
        assume(hi - lo > 2 / GAS_FS)
        r = m.mix(0.0, 1, rc_msg(0.0, gas=gas), Demand(gas=(lo + hi) / 2, gas_stamp=0.0))
        assert abs(r.command.gas - (lo + hi) / 2) <= 0.5 / GAS_FS + 1e-9


@given(true_ppm=st.integers(120, 135), d=st.floats(0, 1))
def test_clipped_full_throttle_reading_keeps_the_bound_limit_mode(true_ppm, d):
    """The driver clips fc.rc gas to 1.0; the FC's real StickGas may be up to 255."""
    m = Mixer(0.2, "limit", engage_ramp_s=0.0)
    r = m.mix(0.0, 0, rc_msg(0.0, gas=1.0), Demand(gas=d, gas_stamp=0.0))
    stick_gas = true_ppm + 120
    ext = 255 if r.command.gas >= 1.0 else round(r.command.gas * GAS_FS)
    assert -0.2 * GAS_FS <= min(stick_gas, ext) - stick_gas <= 0
