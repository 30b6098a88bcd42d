"""Horizontal velocity and position at IMU rate: the IMU's accelerations fused with the scan
matcher's odometry, and the map pose carried to now with it.

:class:`VelocityFilter` is a linear Kalman filter with the state

    x = (p_x, p_y, v_x, v_y, b_f, b_l)

position and velocity of the level frame's origin in the *odom* frame (the scan matcher's), and
the horizontal accelerometer bias in the *heading* frame (the level frame: the body frame
rotated by roll and pitch onto the horizontal plane, x forward, y left), where an IMU's bias
lives as the vehicle turns. Units: m, m/s, m/s².

* **Predict**, once per IMU sample: the specific force is rotated by the sample's roll and pitch
  into the heading frame (its horizontal part is the horizontal acceleration: gravity is
  vertical), the bias is removed, the result is rotated by the odom-frame yaw (the IMU's yaw
  plus the offset to the odometry's yaw, taken at each odometry) and integrated; ``dt`` from the
  sample stamps, clamped to :data:`MAX_DT_S`.
* **Update**, once per odometry: the odometry's position (the sum of the matcher's increments,
  eq. 3) at the *scan's* stamp, which lies behind the newest IMU sample by the scan's
  processing latency. The filter runs on that delayed horizon (IMU samples newer than it wait
  in a buffer); the update is made at the scan stamp (``p + v·(t_scan − t_i)``) and the
  buffered samples are integrated on top for the output, so the velocity at now is not a
  latency behind.

:class:`~quadd.estimation.mapframe.MapExtrapolator` carries the map pose (on-board MCL or the
ground peer's, both behind by their own latency) to now through the odometry it was computed
from.

:class:`VelocityCore` joins the two and makes the ``state.velocity`` messages (pure: time is
passed in as message stamps); :class:`VelocityEstimator` is its thin shell on the bus.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from quadd.bus import TapEvents
from quadd.component import Context
from quadd.config.estimation import VelocityConfig
from quadd.estimation.mapframe import MapExtrapolator
from quadd.estimation.transforms import wrap_angle
from quadd.msg.base import Message
from quadd.msg.sensors import ImuSample
from quadd.msg.state import Odometry, Pose, Velocity

#: Largest IMU step integrated [s]: a gap longer than this (a stalled link) is not bridged by
#: one huge step (the odometry's next update corrects what it missed).
MAX_DT_S = 0.05
#: Initial 1 σ of the velocity [m/s] and of the bias [m/s²] at the first odometry.
INIT_VEL_SIGMA_MPS = 0.3
INIT_BIAS_SIGMA_MPS2 = 0.2
#: Messages waiting for the estimator's coroutine (≈ 2.5 s of IMU at 100 Hz): only a loop
#: stalled that long fills it; then the oldest are dropped and counted.
EVENT_CAP = 256
TAPPED = ("imu.sample", "state.odometry", "state.pose")


@dataclass(frozen=True, slots=True)
class VelocityEstimate:
    """The filter's state at ``stamp`` (odom frame; see the module docstring)."""

    stamp: float
    x_m: float
    y_m: float
    yaw_rad: float
    vx_mps: float
    vy_mps: float
    bias_f_mps2: float
    bias_l_mps2: float
    sigma_v_mps: float
    odom_age_s: float


#: The filter's state (p_x, p_y, v_x, v_y, b_f, b_l) as floats (see the module docstring).
State = tuple[float, float, float, float, float, float]


def _state(x: np.ndarray) -> State:
    """A (6,) array as a :data:`State`."""
    a, b, c, d, e, f = x.tolist()
    return (a, b, c, d, e, f)


def heading_acc(roll_rad: float, pitch_rad: float, ax: float, ay: float, az: float
                ) -> tuple[float, float]:
    """The horizontal part (forward, left) [m/s²] of the body-frame specific force
    ``(ax, ay, az)`` in the heading frame: rows x and y of ``rot_zyx(roll, pitch, 0) @ acc``,
    written out in floats."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    return cp * ax + sp * sr * ay + sp * cr * az, cr * ay - sr * az


#: One IMU sample as the filter keeps it: (stamp [s], the horizontal specific force in the
#: heading frame, forward and left [m/s²], the IMU's own yaw output [rad]); a plain tuple, as
#: one is made for every sample.
_Sample = tuple[float, float, float, float]


class VelocityFilter:
    """Kalman filter of horizontal position, velocity and accelerometer bias (odom frame).

    The filter itself runs on a *delayed horizon*, the newest IMU sample at or before the last
    fused odometry's stamp, so each IMU sample enters the covariance exactly once, in stamp
    order with the odometry; the IMU samples after the horizon are kept and integrated
    (state only) on top of it for the output at now. This is PX4 EKF2's structure.

    Args:
        acc_noise_mps2: white noise of the horizontal acceleration [m/s²·√s].
        bias_walk_mps3: random walk of the bias [m/s³·√s].
        odom_noise_m: 1 σ of an odometry position relative to the filter's [m].
        reset_gate_m: an innovation longer than this re-initialises the position (an odometry
            restart, not noise) [m].
        history: IMU samples kept after the horizon (at 100 Hz, 64 = 0.64 s of scan latency);
            an older one enters the filter without waiting for its odometry.
    """

    def __init__(self, acc_noise_mps2: float, bias_walk_mps3: float, odom_noise_m: float,
                 reset_gate_m: float, history: int) -> None:
        self.q_acc = acc_noise_mps2 ** 2
        self.q_bias = bias_walk_mps3 ** 2
        self.r_odom = odom_noise_m ** 2
        self.reset_gate_m = reset_gate_m
        self.history = history
        self._buf: collections.deque[_Sample] = collections.deque()
        self._x: State = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # the filter's state at the horizon
        self._p = np.eye(6)
        self._sigma_v = 1.0  # the velocity's 1 σ from _p [m/s]
        self._t = -math.inf  # the horizon's stamp [s]
        self._yaw_at_t = 0.0  # the IMU's yaw at the horizon [rad]
        self._out: tuple[float, State] | None = None  # (stamp, state) at the newest sample
        self._yaw_offset = 0.0  # odom yaw − IMU yaw [rad]
        self._started = False
        self._last_odom_stamp = -math.inf
        self._imu_yaw: float | None = None  # the newest IMU sample's yaw [rad]
        self._f = np.eye(6)  # the step's transition matrix, rewritten in place each step
        self._q_dt, self._q_cache = math.nan, np.zeros((6, 6))
        self.resets = 0
        self.late_odometry = 0  # odometry older than the horizon (not fused)

    @classmethod
    def from_config(cls, cfg: VelocityConfig) -> VelocityFilter:
        return cls(cfg.acc_noise_mps2, cfg.bias_walk_mps3, cfg.odom_noise_m, cfg.reset_gate_m,
                   cfg.history)

    @property
    def initialised(self) -> bool:
        return self._started

    def predict(self, imu: ImuSample) -> bool:
        """Take one IMU sample; whether the output moved to its stamp (:meth:`estimate`,
        :meth:`newest`): False before the first odometry, for a sample with a non-finite
        value or one not newer than the previous one."""
        ax, ay, az = imu.acc_mps2
        roll, pitch, yaw, stamp = imu.roll_rad, imu.pitch_rad, imu.yaw_rad, imu.stamp
        # one test for six: a NaN or an infinity makes the sum non-finite (IMU values are
        # float32, far from overflowing a float64 sum)
        if not math.isfinite(ax + ay + az + roll + pitch + yaw):
            return False
        self._imu_yaw = yaw
        out = self._out
        if not self._started or out is None or stamp <= out[0]:
            return False
        fwd, left = heading_acc(roll, pitch, ax, ay, az)
        buf = self._buf
        buf.append((stamp, fwd, left, yaw))
        if len(buf) > self.history:  # no odometry for that long: on without it
            self._advance(buf.popleft())
        t_out, x_out = out
        self._out = (stamp, self._step(x_out, fwd, left, yaw, stamp - t_out))
        return True

    def newest(self) -> tuple[float, State, float, float] | None:
        """(stamp [s], state, odom-frame yaw [rad], odometry age [s]) at the newest IMU sample
        (None before the first odometry): :meth:`estimate`'s figures as floats."""
        out = self._out
        if out is None:
            return None
        t, x = out
        buf = self._buf
        yaw = buf[-1][3] if buf else self._yaw_at_t
        return t, x, wrap_angle(yaw + self._yaw_offset), t - self._last_odom_stamp

    def update(self, odom: Odometry) -> VelocityEstimate | None:
        """Fuse an odometry position at its stamp; the estimate at the newest IMU sample."""
        if not (math.isfinite(odom.x_m) and math.isfinite(odom.y_m)
                and math.isfinite(odom.yaw_rad)):
            return None
        if not self._started:
            self._start(odom)
            return self.estimate()
        if odom.stamp < self._t:
            self.late_odometry += 1
            return None
        while self._buf and self._buf[0][0] <= odom.stamp:
            self._advance(self._buf.popleft())
        self._yaw_offset = wrap_angle(odom.yaw_rad - self._yaw_at_t)
        tau = odom.stamp - self._t
        h = np.zeros((2, 6))
        h[0, 0] = h[1, 1] = 1.0
        h[0, 2] = h[1, 3] = tau
        x = np.array(self._x)
        innov = np.array([odom.x_m, odom.y_m]) - h @ x
        if math.hypot(innov[0], innov[1]) > self.reset_gate_m:
            self.resets += 1
            self._start(odom)
            return self.estimate()
        s = h @ self._p @ h.T + self.r_odom * np.eye(2)
        k = self._p @ h.T @ np.linalg.inv(s)
        self._x = _state(x + k @ innov)
        p = (np.eye(6) - k @ h) @ self._p
        self._set_p(0.5 * (p + p.T))
        self._last_odom_stamp = odom.stamp
        self._replay()
        return self.estimate()

    @property
    def sigma_v_mps(self) -> float:
        """1 σ of the velocity [m/s] (from the covariance at the horizon)."""
        return self._sigma_v

    def estimate(self) -> VelocityEstimate | None:
        """The state at the newest IMU sample (None before the first odometry)."""
        new = self.newest()
        if new is None:
            return None
        t, (px, py, vx, vy, bf, bl), yaw, age = new
        return VelocityEstimate(
            stamp=t, x_m=px, y_m=py, yaw_rad=yaw, vx_mps=vx, vy_mps=vy, bias_f_mps2=bf,
            bias_l_mps2=bl, sigma_v_mps=self._sigma_v, odom_age_s=age)

    def _start(self, odom: Odometry) -> None:
        """(Re)initialise at an odometry: its position, zero velocity, the bias kept."""
        bf, bl = (self._x[4], self._x[5]) if self._started else (0.0, 0.0)
        self._x = (odom.x_m, odom.y_m, 0.0, 0.0, bf, bl)
        self._set_p(np.diag([self.r_odom, self.r_odom, INIT_VEL_SIGMA_MPS ** 2,
                           INIT_VEL_SIGMA_MPS ** 2, INIT_BIAS_SIGMA_MPS2 ** 2,
                           INIT_BIAS_SIGMA_MPS2 ** 2]))
        self._buf.clear()
        self._t = odom.stamp
        # the offset from the newest IMU yaw (the sample at the scan stamp may be gone); the
        # next odometry takes it at its own stamp
        self._yaw_at_t = self._imu_yaw if self._imu_yaw is not None else 0.0
        self._yaw_offset = wrap_angle(odom.yaw_rad - self._yaw_at_t)
        self._out = (odom.stamp, self._x)
        self._last_odom_stamp = odom.stamp
        self._started = True

    def _advance(self, smp: _Sample) -> None:
        """Move the horizon to ``smp``: state and covariance one step on."""
        stamp, fwd, left, imu_yaw = smp
        dt = min(max(stamp - self._t, 0.0), MAX_DT_S)
        yaw = imu_yaw + self._yaw_offset
        c, s = math.cos(yaw), math.sin(yaw)
        x = self._step_cs(self._x, fwd, left, c, s, dt)
        f = self._f
        h = 0.5 * dt * dt
        f[0, 2] = f[1, 3] = dt
        f[0, 4], f[0, 5], f[1, 4], f[1, 5] = -h * c, h * s, -h * s, -h * c
        f[2, 4], f[2, 5], f[3, 4], f[3, 5] = -dt * c, dt * s, -dt * s, -dt * c
        p = f @ self._p @ f.T
        p += self._q(dt)
        self._set_p(p)
        self._x, self._t, self._yaw_at_t = x, stamp, imu_yaw

    def _replay(self) -> None:
        """The output at the newest sample: the horizon's state, the kept samples on top."""
        t, x = self._t, self._x
        for stamp, fwd, left, yaw in self._buf:
            x = self._step(x, fwd, left, yaw, stamp - t)
            t = stamp
        self._out = (t, x)

    def _set_p(self, p: np.ndarray) -> None:
        """Take a new covariance, and the velocity's 1 σ from it for the estimates."""
        self._p = p
        self._sigma_v = math.sqrt(max(0.0, 0.5 * float(p[2, 2] + p[3, 3])))

    def _step(self, x: State, fwd: float, left: float, imu_yaw: float, dt: float) -> State:
        """The state ``dt`` [s] on under a sample's heading-frame acceleration ``fwd``,
        ``left`` [m/s²] at the IMU's yaw ``imu_yaw`` [rad] (in floats: it runs for every IMU
        sample, where numpy's per-call cost is most of the work)."""
        yaw = imu_yaw + self._yaw_offset
        return self._step_cs(x, fwd, left, math.cos(yaw), math.sin(yaw), dt)

    @staticmethod
    def _step_cs(x: State, fwd: float, left: float, c: float, s: float, dt: float) -> State:
        """:meth:`_step` with the odom-frame yaw's cosine and sine ``c``, ``s`` given."""
        dt = min(max(dt, 0.0), MAX_DT_S)
        px, py, vx, vy, bf, bl = x
        fx, fl = fwd - bf, left - bl
        ax, ay = c * fx - s * fl, s * fx + c * fl
        h = 0.5 * dt * dt
        return (px + vx * dt + ax * h, py + vy * dt + ay * h, vx + ax * dt, vy + ay * dt, bf, bl)

    def _q(self, dt: float) -> np.ndarray:
        """Process noise of one step (white acceleration, bias random walk), cached per dt."""
        if dt != self._q_dt:
            q = np.zeros((6, 6))
            qa = self.q_acc * dt
            q[0, 0] = q[1, 1] = qa * dt * dt / 3.0
            q[0, 2] = q[2, 0] = q[1, 3] = q[3, 1] = qa * dt / 2.0
            q[2, 2] = q[3, 3] = qa
            q[4, 4] = q[5, 5] = self.q_bias * dt
            self._q_dt, self._q_cache = dt, q
        return self._q_cache


class VelocityCore:
    """The filter and the map extrapolation behind ``state.velocity`` (pure)."""

    def __init__(self, cfg: VelocityConfig) -> None:
        self.cfg = cfg
        self.filter = VelocityFilter.from_config(cfg)
        self.map = MapExtrapolator()
        self.fixes = 0  # odometry and poses fed
        self._seq = 0

    def on_message(self, topic: str, msg: Message) -> Velocity | None:
        """Feed one bus message; the ``state.velocity`` to publish (after an IMU sample)."""
        if isinstance(msg, ImuSample):
            return self.message() if self.filter.predict(msg) else None
        self.on_fix(msg)
        return None

    def on_burst(self, pop: Callable[[], tuple[str, Message] | None]) -> Velocity | None:
        """Feed the messages ``pop()`` returns until None; the ``state.velocity`` to publish:
        the one :meth:`on_message` returned last (the estimate at the burst's last IMU sample
        that moved it, before the fixes that came after it), None if none did. A burst is what
        one read of the IMU published at once: only its newest estimate is worth a message
        (every consumer reads the newest; the samples all stay in the log)."""
        predict = self.filter.predict
        out: Velocity | None = None
        due = False  # an IMU sample moved the estimate since the last message was made
        while (event := pop()) is not None:
            msg = event[1]
            if isinstance(msg, ImuSample):
                due = predict(msg) or due
                continue
            if due:  # made before the fix moves the estimate
                out, due = self.message(), False
            self.on_fix(msg)
        return self.message() if due else out

    def on_fix(self, msg: Message) -> None:
        """An ``state.odometry`` (fused) or ``state.pose`` (the map frame's anchor)."""
        self.fixes += 1
        if isinstance(msg, Odometry):
            self.filter.update(msg)
            self.map.add_odometry(msg)
        elif isinstance(msg, Pose):
            self.map.add_pose(msg)

    def message(self) -> Velocity | None:
        """The ``state.velocity`` of the filter's newest output, the map pose carried to it
        (:meth:`MapExtrapolator.carry`)."""
        new = self.filter.newest()
        if new is None:
            return None
        t, (px, py, vx, vy, bf, bl), yaw, age = new
        seq = self._seq
        self._seq = seq + 1
        m = self.map.carry(px, py, yaw, vx, vy)
        if m is None:
            nan = math.nan
            mx = my = myaw = mvx = mvy = nan
            pose_age, converged = math.inf, False
        else:
            mx, my, myaw, mvx, mvy, pose_stamp, converged = m
            pose_age = t - pose_stamp
        return Velocity(
            stamp=t, seq=seq, x_m=px, y_m=py, yaw_rad=yaw, vx_mps=vx, vy_mps=vy,
            sigma_v_mps=self.filter.sigma_v_mps, bias_fwd_mps2=bf, bias_left_mps2=bl,
            odom_age_s=max(0.0, age), valid=0.0 <= age <= self.cfg.max_odom_age_s,
            map_x_m=mx, map_y_m=my, map_yaw_rad=myaw, map_vx_mps=mvx, map_vy_mps=mvy,
            pose_age_s=pose_age, map_converged=converged)


class VelocityEstimator:
    """The supervised component (``name="velocity"``): a bus tap keeps ``imu.sample``,
    ``state.odometry`` and ``state.pose`` in bus order; the coroutine feeds them to a
    :class:`VelocityCore` and publishes ``state.velocity`` after each burst of IMU samples
    (one read of the IMU: its newest sample's estimate).

    Counters: ``events_dropped``, ``resets`` (odometry restarts), ``late_odometry``,
    ``unpaired_poses``.
    """

    name = "velocity"
    critical = False
    required = False
    stage = "main"

    def __init__(self, cfg: VelocityConfig) -> None:
        self.cfg = cfg

    async def run(self, ctx: Context) -> None:
        bus = ctx.bus
        bus.check("state.velocity", Velocity)
        core = VelocityCore(self.cfg)
        events = TapEvents(EVENT_CAP, lambda: ctx.count("events_dropped"))
        untap = bus.tap(events, TAPPED)

        publish = bus.publisher("state.velocity", Velocity)
        on_burst, f = core.on_burst, core.filter
        fixes = 0  # the counters change only with a fix

        def counters() -> None:
            ctx.counters.update(resets=f.resets, late_odometry=f.late_odometry,
                                unpaired_poses=core.map.unpaired)

        def handle() -> None:  # in the tap, for each burst of tapped messages
            nonlocal fixes
            out = on_burst(events.pop)
            if out is not None:
                publish(out)
            if core.fixes != fixes:
                fixes = core.fixes
                counters()

        counters()
        ctx.ready()
        try:
            await events.serve(handle, at_once=True)
        finally:
            untap()
