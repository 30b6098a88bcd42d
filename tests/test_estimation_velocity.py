"""The horizontal velocity filter: IMU accelerations fused with delayed odometry positions."""

from __future__ import annotations

import collections
import dataclasses
import math

import numpy as np
import pytest

from quadd.config.estimation import VelocityConfig
from quadd.estimation.mapframe import MapExtrapolator
from quadd.estimation.transforms import rot_zyx
from quadd.estimation.velocity import VelocityCore, VelocityFilter, _state, heading_acc
from quadd.msg.sensors import ImuSample
from quadd.msg.state import Odometry, Pose, Velocity

G = 9.81
IMU_HZ, SCAN_HZ = 100, 10
LATENCY_S = 0.15  # the odometry arrives this long after its scan stamp


def _truth(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """Position, velocity, acceleration (odom frame), yaw and yaw rate of a weaving flight."""
    w1, w2 = 0.7, 0.45
    p = np.array([0.8 * math.sin(w1 * t), 0.5 * math.sin(w2 * t + 0.3)])
    v = np.array([0.8 * w1 * math.cos(w1 * t), 0.5 * w2 * math.cos(w2 * t + 0.3)])
    a = np.array([-0.8 * w1 * w1 * math.sin(w1 * t), -0.5 * w2 * w2 * math.sin(w2 * t + 0.3)])
    return p, v, a, 0.4 * math.sin(0.3 * t), 0.12 * math.cos(0.3 * t)


def _imu(t: float, seq: int, rng: np.random.Generator, bias_body: np.ndarray,
         yaw_offset: float) -> ImuSample:
    _, _, a, yaw, _ = _truth(t)
    roll, pitch = 0.05 * math.sin(1.3 * t), 0.04 * math.cos(0.9 * t)
    r = rot_zyx(roll, pitch, yaw)
    f = r.T @ np.array([a[0], a[1], G]) + bias_body + rng.normal(0, 0.05, 3)
    return ImuSample(stamp=t, seq=seq, acc_mps2=(float(f[0]), float(f[1]), float(f[2])),
                     gyro_radps=(0.0, 0.0, 0.0), mag=(1.0, 0.0, 0.0), roll_rad=roll,
                     pitch_rad=pitch, yaw_rad=yaw - yaw_offset)


def _odom(t: float, seq: int, rng: np.random.Generator) -> Odometry:
    p, _, _, yaw, _ = _truth(t)
    n = rng.normal(0, 0.005, 2)
    return Odometry(stamp=t, seq=seq, x_m=float(p[0] + n[0]), y_m=float(p[1] + n[1]),
                    yaw_rad=yaw, dx_m=0.0, dy_m=0.0, dyaw_rad=0.0, covariance=np.eye(3),
                    degenerate=False, n_points=300, iterations=5, score=1.0, scan_seq=seq)


def _fly(core: VelocityCore, duration_s: float, seed: int = 0,
         bias=(0.08, -0.06, 0.0), poses: list[Pose] | None = None) -> list[Velocity]:
    """IMU at 100 Hz, odometry at 10 Hz arriving LATENCY_S after its stamp, in stamp order of
    arrival; returns every published velocity."""
    rng = np.random.default_rng(seed)
    bias_body = np.array(bias)
    out: list[Velocity] = []
    pending: list[Odometry] = []
    n_imu = int(duration_s * IMU_HZ)
    k_scan = 0
    for i in range(1, n_imu + 1):
        t = i / IMU_HZ
        if t >= k_scan / SCAN_HZ:
            pending.append(_odom(k_scan / SCAN_HZ, k_scan, rng))
            k_scan += 1
        while pending and pending[0].stamp + LATENCY_S <= t:
            od = pending.pop(0)
            core.on_message("state.odometry", od)
            for pose in poses or []:
                if pose.odom_seq == od.seq:
                    core.on_message("state.pose", pose)
        v = core.on_message("imu.sample", _imu(t, i, rng, bias_body, yaw_offset=1.0))
        if v is not None:
            out.append(v)
    return out


def test_velocity_at_imu_rate_tracks_the_truth_through_the_scan_latency():
    core = VelocityCore(VelocityConfig())
    out = _fly(core, 40.0)
    assert len(out) > 0.95 * 40 * IMU_HZ  # one per IMU sample once the first odometry came
    late = [v for v in out if v.stamp > 10.0]
    err = [math.hypot(v.vx_mps - _truth(v.stamp)[1][0], v.vy_mps - _truth(v.stamp)[1][1])
           for v in late]
    rms = math.sqrt(sum(e * e for e in err) / len(err))
    assert rms < 0.03, rms
    assert max(err) < 0.10
    pos = [math.hypot(v.x_m - _truth(v.stamp)[0][0], v.y_m - _truth(v.stamp)[0][1])
           for v in late]
    assert max(pos) < 0.03  # the position at now, not at the scan a latency ago
    assert all(v.valid for v in late)
    # the body bias (0.08, -0.06) is what the heading frame sees at these small tilts
    assert late[-1].bias_fwd_mps2 == pytest.approx(0.08, abs=0.04)
    assert late[-1].bias_left_mps2 == pytest.approx(-0.06, abs=0.04)
    assert all(abs(math.remainder(v.yaw_rad - _truth(v.stamp)[3], 2 * math.pi)) < 0.01
               for v in late)


def test_without_odometry_the_velocity_is_flagged_invalid():
    core = VelocityCore(VelocityConfig(max_odom_age_s=0.5))
    rng = np.random.default_rng(1)
    core.on_message("state.odometry", _odom(0.0, 0, rng))
    outs = [core.on_message("imu.sample", _imu(i / IMU_HZ, i, rng, np.zeros(3), 0.0))
            for i in range(1, 101)]
    assert outs[10] is not None and outs[10].valid
    assert outs[-1] is not None and not outs[-1].valid and outs[-1].odom_age_s > 0.5


def test_an_odometry_jump_restarts_the_position_and_is_counted():
    f = VelocityFilter.from_config(VelocityConfig(reset_gate_m=0.5))
    rng = np.random.default_rng(2)
    f.update(_odom(0.0, 0, rng))
    for i in range(1, 11):
        f.predict(_imu(i / IMU_HZ, i, rng, np.zeros(3), 0.0))
    od = _odom(0.1, 1, rng)
    jumped = dataclasses.replace(od, x_m=od.x_m + 2.0)
    est = f.update(jumped)
    assert f.resets == 1 and est is not None
    assert est.x_m == pytest.approx(jumped.x_m) and est.vx_mps == 0.0


def test_the_map_pose_is_carried_to_now_with_the_odometry():
    # map = odom rotated by 90° and shifted by (5, 2): poses name their odometry by seq
    dyaw, tx, ty = math.pi / 2, 5.0, 2.0
    c, s = math.cos(dyaw), math.sin(dyaw)
    poses = []
    for k in range(0, 400, 10):
        p, _, _, yaw, _ = _truth(k / SCAN_HZ)
        poses.append(Pose(stamp=k / SCAN_HZ, seq=k, x_m=tx + c * p[0] - s * p[1],
                          y_m=ty + s * p[0] + c * p[1], yaw_rad=yaw + dyaw,
                          covariance=np.eye(3) * 1e-4, converged=True, n_particles=500,
                          odom_seq=k, source="ground"))
    out = _fly(VelocityCore(VelocityConfig()), 40.0, poses=poses)
    late = [v for v in out if v.stamp > 10.0]
    for v in late[::50]:
        p, vel, _, yaw, _ = _truth(v.stamp)
        assert v.map_x_m == pytest.approx(tx + c * p[0] - s * p[1], abs=0.03)
        assert v.map_y_m == pytest.approx(ty + s * p[0] + c * p[1], abs=0.03)
        assert v.map_vx_mps == pytest.approx(c * vel[0] - s * vel[1], abs=0.1)
        assert v.map_vy_mps == pytest.approx(s * vel[0] + c * vel[1], abs=0.1)
        assert math.remainder(v.map_yaw_rad - yaw - dyaw, 2 * math.pi) == pytest.approx(
            0.0, abs=0.02)
        assert v.map_converged and 0.0 < v.pose_age_s < 1.2


def test_a_pose_without_its_odometry_is_counted_not_used():
    m = MapExtrapolator()
    m.add_pose(Pose(stamp=3.0, seq=0, x_m=1.0, y_m=1.0, yaw_rad=0.0, covariance=np.eye(3),
                    converged=True, n_particles=10, odom_seq=99))
    assert m.unpaired == 1


def test_the_float_prediction_matches_its_numpy_form():
    """The per-sample maths in floats against the same maths in numpy: the heading-frame
    acceleration ``rot_zyx(roll, pitch, 0) @ acc`` and the state step ``x + F·x + B·a``."""
    rng = np.random.default_rng(3)
    filt = VelocityFilter.from_config(VelocityConfig())
    for _ in range(200):
        roll, pitch = rng.uniform(-0.6, 0.6, 2)
        acc = rng.normal(0.0, 3.0, 3) + np.array([0.0, 0.0, G])
        fwd, left = heading_acc(float(roll), float(pitch), *map(float, acc))
        ref = rot_zyx(float(roll), float(pitch), 0.0) @ acc
        assert abs(fwd - ref[0]) < 1e-12 and abs(left - ref[1]) < 1e-12

        x = rng.normal(0.0, 2.0, 6)
        yaw, dt = float(rng.uniform(-math.pi, math.pi)), float(rng.uniform(0.0, 0.03))
        filt._yaw_offset = float(rng.uniform(-1.0, 1.0))
        got = filt._step(_state(x), fwd, left, yaw, dt)
        c, s = math.cos(yaw + filt._yaw_offset), math.sin(yaw + filt._yaw_offset)
        a = np.array([[c, -s], [s, c]]) @ (np.array([fwd, left]) - x[4:])
        want = np.concatenate([x[:2] + x[2:4] * dt + 0.5 * dt * dt * a, x[2:4] + a * dt, x[4:]])
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_a_burst_publishes_the_estimate_its_messages_one_by_one_would_have_last():
    """Bursts of IMU samples with fixes among them: on_burst gives the last message of the
    same messages fed one by one (seq aside), made before the fixes that followed it."""
    rng = np.random.default_rng(3)
    one, burst = VelocityCore(VelocityConfig()), VelocityCore(VelocityConfig())
    bias_body = np.array((0.08, -0.06, 0.0))
    msgs: list[tuple[str, object]] = []
    k_scan, pending = 0, []
    for i in range(1, 1500):
        t = i / IMU_HZ
        if t >= k_scan / SCAN_HZ:
            pending.append(_odom(k_scan / SCAN_HZ, k_scan, rng))
            k_scan += 1
        while pending and pending[0].stamp + LATENCY_S <= t:
            msgs.append(("state.odometry", pending.pop(0)))
        msgs.append(("imu.sample", _imu(t, i, rng, bias_body, yaw_offset=1.0)))
    made = 0
    lo = 0
    while lo < len(msgs):
        chunk = msgs[lo:lo + int(rng.integers(1, 5))]
        lo += len(chunk)
        expect = None
        for topic, m in chunk:
            v = one.on_message(topic, m)
            expect = v if v is not None else expect
        queue = collections.deque(chunk)
        got = burst.on_burst(lambda q=queue: q.popleft() if q else None)
        if expect is None:
            assert got is None
            continue
        made += 1
        assert dataclasses.replace(got, seq=0) == dataclasses.replace(expect, seq=0)
    assert made > 400 and burst.fixes == one.fixes > 100
