"""The report's figures on a synthetic flight with known answers; the truth datagram codec."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from quadd.msg.control import ControlStatus
from quadd.msg.sim import SimTruth
from quadd.msg.state import Pose
from quadd.sim.report import compute_report
from quadd.sim.truth import MAX_BURST, decode_truth

DT = 0.02


def _flight():
    """Takeoff at 2 s, at 0.60 m (± 1 cm ripple) from 6 s; one yaw pulse 10–11 s to 20°,
    exponential return (τ = 0.4 s); MCL converges at 15 s; x moves at 0.2 m/s from 4 s."""
    msgs = []
    t = np.arange(0, 30, DT)
    tau = 0.4
    for i, ti in enumerate(t):
        z = 0.08 if ti < 2 else min(0.6, 0.08 + (ti - 2) * 0.13)
        if ti >= 6:
            z = 0.6 + 0.01 * math.sin(2 * math.pi * ti / 3)
        if 10 <= ti < 11:
            yaw = 20.0 * (ti - 10)
        elif ti >= 11:
            yaw = 20.0 * math.exp(-(ti - 11) / tau)
        else:
            yaw = 0.0
        ev = {2.0: "takeoff", 10.0: "yaw_disturbance", 11.0: "release"}.get(round(ti, 2), "")
        x = 0.2 * max(0.0, ti - 4)
        msgs.append(("sim.truth", SimTruth(stamp=ti, seq=i, x_m=x, y_m=0.0, z_m=z, roll_rad=0.0,
                                          pitch_rad=0.0, yaw_rad=math.radians(yaw), event=ev)))
        msgs.append(("control.status", ControlStatus(
            stamp=ti, seq=i, period_s=DT + (0.001 if i % 100 == 0 else 0.0), lateness_s=0.0,
            overruns=0, engaged=ti > 1, program_fraction=min(0.2, ti / 100))))
        if i % 5 == 0 and ti > 3:
            conv = ti >= 15
            msgs.append(("state.pose", Pose(
                stamp=ti, seq=i, x_m=x + (0.05 if conv else 3.0), y_m=0.0,
                yaw_rad=math.radians(yaw + (1.0 if conv else 40.0)), covariance=np.eye(3),
                converged=conv, n_particles=500)))
    return msgs


def test_report_figures_on_a_known_flight():
    cfg = {"control": {"altitude": {"target_m": 0.6}, "yaw": {"target_deg": 0.0},
                       "rate_hz": 50.0}}
    meta = {"scenario": "synthetic", "seed": 3, "duration_s": 30.0, "speed": 1.0,
            "cpu": {"process_cpu_percent": 42.0}, "sim_end_s": 30.0, "wall_s": 30.0}
    r = compute_report(_flight(), cfg, meta)
    assert (r["scenario"], r["seed"], r["duration_s"], r["speed"]) == ("synthetic", 3, 30.0, 1.0)
    alt = r["altitude"]
    # reaches the ±5 cm band at z = 0.55 → t = 2 + 0.47/0.13 s
    assert alt["settle_time_s"] == pytest.approx(0.47 / 0.13, abs=DT + 1e-9)
    assert alt["max_abs_error_m"] == pytest.approx(0.05, abs=0.002)
    yaw = r["yaw"]
    # back within 0.5°: 20·exp(−t/τ) = 0.5 → t = τ·ln 40
    assert yaw["recovery_time_s"] == pytest.approx(0.4 * math.log(40), abs=DT + 1e-9)
    assert yaw["max_abs_error_deg_after_release"] == pytest.approx(20 * math.exp(-2 / 0.4),
                                                                   rel=0.05)
    assert yaw["rms_error_deg"] < 0.1
    loc = r["localization"]
    assert loc["converged"] is True
    assert loc["distance_at_convergence_m"] == pytest.approx(0.2 * (15 - 4), abs=0.01)
    assert loc["position_rmse_m"] == pytest.approx(0.05, abs=1e-6)
    assert loc["yaw_rmse_deg"] == pytest.approx(1.0, abs=1e-6)
    assert loc["max_position_error_m"] == pytest.approx(0.05, abs=1e-6)
    assert loc["max_yaw_error_deg"] == pytest.approx(1.0, abs=1e-6)
    assert r["control"]["rate_hz"] == pytest.approx(50.0, rel=0.01)
    assert r["control"]["period_p50_ms"] == pytest.approx(20.0)
    assert r["control"]["period_max_ms"] == pytest.approx(21.0)
    assert r["control"]["overruns"] == 0
    assert r["mixer"]["max_program_fraction"] == pytest.approx(0.2)
    assert r["cpu"]["process_cpu_percent"] == 42.0


def test_parts_not_running_are_null():
    msgs = [m for m in _flight() if m[0] == "sim.truth"]
    r = compute_report(msgs, {}, {"scenario": "s"})
    assert r["altitude"]["settle_time_s"] is None and r["yaw"]["rms_error_deg"] is None
    assert r["localization"]["converged"] is None
    assert r["control"]["rate_hz"] is None and r["mixer"]["max_program_fraction"] is None
    assert r["cpu"]["process_cpu_percent"] is None


def test_truth_datagram_round_trip_and_rejects():
    d = {"stamp": 1.5, "x_m": 1, "y_m": 2.0, "z_m": 0.6, "roll_rad": 0.0, "pitch_rad": 0.0,
         "yaw_rad": 0.1, "vx_mps": 0.0, "vy_mps": 0.0, "vz_mps": 0.0, "surface_z_m": 0.0,
         "event": "kidnap"}
    [m] = decode_truth(msgpack.packb(d), 7)
    assert (m.seq, m.x_m, m.event, m.stamp) == (7, 1.0, "kidnap", 1.5)
    burst = decode_truth(msgpack.packb([{**d, "stamp": 1.5 + 0.02 * i} for i in range(5)]), 7)
    assert [(b.seq, b.stamp) for b in burst] == [(7 + i, 1.5 + 0.02 * i) for i in range(5)]
    for bad in (b"\xc1garbage", msgpack.packb([1, 2]), msgpack.packb({**d, "x_m": "a"}),
                msgpack.packb({**d, "z_m": float("nan")}), msgpack.packb({**d, "event": 3}),
                msgpack.packb([]), msgpack.packb([d] * (MAX_BURST + 1)),
                msgpack.packb([d, {**d, "y_m": None}]), msgpack.packb(3.0)):
        with pytest.raises(ValueError):
            decode_truth(bad, 0)


def test_kidnap_relocalization_time_and_distance_excludes_the_teleport():
    msgs = []
    for i, ti in enumerate(np.arange(0, 30, DT)):
        x = 0.1 * ti + (5.0 if ti >= 20 else 0.0)  # carried off 5 m at t = 20 s
        ev = {0.0: "takeoff", 20.0: "kidnap"}.get(round(ti, 2), "")
        msgs.append(("sim.truth", SimTruth(stamp=ti, seq=i, x_m=x, y_m=0.0, z_m=0.6,
                                          roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.0, event=ev)))
        if i % 5 == 0 and ti >= 10:
            lost = 20 <= ti < 23  # still believes the old place for 3 s
            msgs.append(("state.pose", Pose(
                stamp=ti, seq=i, x_m=x - (5.0 if lost else 0.0) + 0.02, y_m=0.0, yaw_rad=0.0,
                covariance=np.eye(3), converged=True, n_particles=500)))
    loc = compute_report(msgs, {}, {})["localization"]
    assert loc["distance_at_convergence_m"] == pytest.approx(1.0, abs=0.01)  # 0.1 m/s · 10 s
    assert loc["kidnap_relocalization_s"] == pytest.approx(3.0, abs=0.11)
    assert loc["kidnap_relocalized"] is True
    assert loc["position_rmse_m"] == pytest.approx(0.02, abs=1e-6)  # the lost window excluded
    assert loc["max_position_error_m"] == pytest.approx(0.02, abs=1e-6)  # … from the max too


def test_localization_max_error_is_the_worst_converged_pose():
    """One converged pose 0.3 m and 3° off among poses 1 cm off: the max names it, the RMSE
    dilutes it; an unconverged pose before convergence counts in neither."""
    msgs = []
    for i, ti in enumerate(np.arange(0, 20, DT)):
        x = 0.2 * ti
        ev = "takeoff" if i == 0 else ""
        msgs.append(("sim.truth", SimTruth(stamp=ti, seq=i, x_m=x, y_m=1.0, z_m=0.6,
                                          roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.0, event=ev)))
        if i % 5 == 0 and ti >= 2:
            spike = i == 500
            off, dyaw = (0.3, 3.0) if spike else (0.01, 0.1)
            conv = ti >= 4
            msgs.append(("state.pose", Pose(
                stamp=ti, seq=i, x_m=x + (off if conv else 2.0), y_m=1.0,
                yaw_rad=math.radians(dyaw if conv else 90.0), covariance=np.eye(3),
                converged=conv, n_particles=500)))
    loc = compute_report(msgs, {}, {})["localization"]
    assert loc["max_position_error_m"] == pytest.approx(0.3, abs=1e-6)
    assert loc["max_yaw_error_deg"] == pytest.approx(3.0, abs=1e-6)
    assert loc["position_rmse_m"] < 0.05


def test_yaw_recovery_is_measured_against_the_target_not_the_yaw_held_before():
    """A vehicle that holds 1.5° (a drifted estimate held at 0) before and after a pulse has
    not recovered: the issue's band is ±0.5° around the target."""
    msgs = []
    held = 1.5
    for i, ti in enumerate(np.arange(0, 20, DT)):
        if 10 <= ti < 11:
            yaw = held + 20.0 * (ti - 10)
        elif ti >= 11:
            yaw = held + 20.0 * math.exp(-(ti - 11) / 0.4)
        else:
            yaw = held
        ev = {2.0: "takeoff", 10.0: "yaw_disturbance", 11.0: "release"}.get(round(ti, 2), "")
        msgs.append(("sim.truth", SimTruth(stamp=ti, seq=i, x_m=0.0, y_m=0.0, z_m=0.6,
                                          roll_rad=0.0, pitch_rad=0.0,
                                          yaw_rad=math.radians(yaw), event=ev)))
        msgs.append(("control.status", ControlStatus(
            stamp=ti, seq=i, period_s=DT, lateness_s=0.0, overruns=0, engaged=ti > 1,
            program_fraction=0.1)))
    cfg = {"control": {"altitude": {"target_m": 0.6}, "yaw": {"target_deg": 0.0}}}
    yaw = compute_report(msgs, cfg, {})["yaw"]
    assert yaw["recovery_time_s"] is None and yaw["recovered"] == 0
    assert yaw["max_abs_error_deg_after_release"] == pytest.approx(
        held + 20 * math.exp(-2 / 0.4), rel=0.01)
    # the same flight against a target of 1.5°: recovered when 20·exp(−t/τ) = 0.5
    cfg["control"]["yaw"]["target_deg"] = held
    yaw = compute_report(msgs, cfg, {})["yaw"]
    assert yaw["recovery_time_s"] == pytest.approx(0.4 * math.log(40), abs=DT + 1e-9)
