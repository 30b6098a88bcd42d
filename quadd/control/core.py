"""One tick of the control loop as pure code: inputs in, command, status and events out.

:class:`ControlCore` owns the controllers (altitude PID eq. 6, yaw P eq. 7) and the mixer. Its
:meth:`ControlCore.tick` takes a :class:`ControlInputs` snapshot of the latest bus values (time
passed in, no bus, no clock, no logger) and returns a :class:`TickResult`: the ``fc.command``
and ``control.status`` to publish, the state of every alarm, and the events worth a log line
(transitions only, never one per tick). :class:`~quadd.control.loop.ControlLoop` is the thin
async shell that reads the bus, keeps the deadlines, publishes and logs.

Failsafes decided here: stale height → gas part zero (alarm ``stale_height``); no fresh yaw →
yaw part zero (``stale_yaw``); FC link down or stale RC → neutral command (``fc_link``); a
position mode on without a usable map pose (:mod:`quadd.control.posegate`: stale, σ beyond the
limits, or a withdrawn claim that lasts or disagrees with the odometry) → nick/roll part zero
on that very tick (``position_lost``; height and yaw hold go on).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from quadd.config.control import ControlConfig
from quadd.control.altitude import AltitudePid
from quadd.control.mixer import Demand, Mixer, MixResult
from quadd.control.posegate import PoseGate
from quadd.control.position import NavDemand, NavState, PositionHold
from quadd.control.pushback import ScanMargins
from quadd.control.yaw import YawFusion, YawOutput, YawP, yaw_rate
from quadd.msg.control import MAX_GOAL_M, MODES, ControlStatus, NavSetpoint, Setpoint
from quadd.msg.fc import FcCommand, FcRc, FcStatus
from quadd.msg.sensors import ImuSample
from quadd.msg.state import Height, Odometry, PlanarScan, Pose, Velocity

MAX_TARGET_M = 10.0  # same bound as control.altitude.target_m: a setpoint beyond is refused
# A yaw estimate is carried forward by the IMU rate only with an IMU sample this fresh [s]
# (5 samples at 100 Hz) and over at most PREDICT_MAX_S (the mixer's yaw age bounds it anyway).
PREDICT_IMU_AGE_S = 0.05
PREDICT_MAX_S = 0.3
# A go-to turns to face its path only where the path moves at least this fast [m/s] (a
# reference stopped before an obstacle, or at the goal, has no direction).
FACE_MIN_SPEED_MPS = 0.05


@dataclass(slots=True)  # a per-tick record: never mutated, not frozen (see quadd.control)
class ControlInputs:
    """The latest value of every input topic at one tick (None: nothing published yet).

    ``*_gen`` are the topics' generation counters: the core acts on a setpoint, and feeds the
    yaw fusion an odometry or pose, once per new message.
    """

    rc: FcRc | None = None
    fc_status: FcStatus | None = None
    height: Height | None = None
    odom: Odometry | None = None
    odom_gen: int = 0
    pose: Pose | None = None
    pose_gen: int = 0
    imu: ImuSample | None = None
    setpoint: Setpoint | None = None
    setpoint_gen: int = 0
    velocity: Velocity | None = None
    nav: NavSetpoint | None = None
    scan: PlanarScan | None = None


@dataclass(slots=True)  # a per-tick record: never mutated, not frozen (see quadd.control)
class TickTiming:
    """The shell's timing of this tick: ``period_s`` since the previous tick, ``lateness_s``
    after its deadline, ``dt_s`` the clamped step for the controllers, the cumulative
    ``overruns`` and ``late_ticks``, and ``inhibit`` (the overrun-storm failsafe)."""

    period_s: float
    lateness_s: float
    dt_s: float
    overruns: int = 0
    late_ticks: int = 0
    inhibit: bool = False


@dataclass(frozen=True, slots=True)
class Event:
    """A log line the shell writes: ``level`` (``info``/``warning``), event ``name``, fields;
    ``counter`` names a counter the shell increments with it ("" for none)."""

    level: str
    name: str
    fields: dict[str, Any] = field(default_factory=dict)
    counter: str = ""


@dataclass(slots=True)  # a per-tick record: never mutated, not frozen (see quadd.control)
class TickResult:
    """What one tick produced: the command and status to publish (``status.compute_s`` is
    left 0 for the shell to fill), alarm name → active, and the events to log."""

    command: FcCommand
    status: ControlStatus
    alarms: dict[str, bool]
    events: tuple[Event, ...]


class ControlCore:
    """Controllers and mixer behind the 50 Hz loop (pure: see the module docstring).

    Args:
        cfg: the ``[control]`` section.
        mixer: the mixer (the only producer of ``fc.command``).
    """

    def __init__(self, cfg: ControlConfig, mixer: Mixer) -> None:
        self.cfg, self.mixer = cfg, mixer
        self.pid = AltitudePid.from_config(cfg.altitude)
        self.yaw = YawP(cfg.yaw.kp, math.radians(cfg.yaw.target_deg), limit=1.0)
        self.fusion = YawFusion(cfg.yaw.fusion_tau_s) if cfg.yaw.fusion_tau_s > 0 else None
        self.height_target_m = cfg.altitude.target_m
        self.position = PositionHold(cfg.position, mixer.max_fraction)
        self.pose_gate = PoseGate(cfg.position)
        self._odom_gen = self._pose_gen = 0
        self._setpoint_gen = 0
        self.cmd_seq = 0
        self.status_seq = 0
        self._engaged = False
        self._goal_yaw: float | None = None  # the go-to goal's own yaw [rad], map frame
        self._events: list[Event] = []
        self._margins: tuple[object, ScanMargins] | None = None  # (scan, its margins)

    def neutral(self, now: float) -> FcCommand:
        """The neutral command (the pilot has full authority), with the next sequence number."""
        cmd = self.mixer.neutral(now, self.cmd_seq)
        self.cmd_seq += 1
        return cmd

    def tick(self, now: float, inp: ControlInputs, timing: TickTiming) -> TickResult:
        """Run the controllers and the mixer for the tick at ``now`` [s]."""
        self._events = []
        mixer = self.mixer
        self._apply_setpoint(inp)
        rc = inp.rc
        rc_ok = mixer.rc_usable(now, rc)
        want = rc_ok and rc is not None and rc.autonomy and not timing.inhibit
        st = inp.fc_status
        alarms = {"fc_link": not rc_ok or st is None or not st.link_ok}
        h = inp.height
        h_ok = (h is not None and math.isfinite(h.z_m) and math.isfinite(h.vz_mps)
                and mixer.fresh("gas", now, h.stamp))
        alarms["stale_height"] = not h_ok
        gas, gas_stamp = self._altitude(now, rc, h, want and h_ok, timing.dt_s)
        yout, yaw, yaw_stamp = self._yaw(now, inp, want, timing.dt_s)
        alarms["stale_yaw"] = yout is None
        centred = rc is not None and max(abs(rc.nick), abs(rc.roll)) <= (
            self.cfg.position.stick_deadband)
        nav = self._position(now, inp, want and centred, timing.dt_s)
        if want and nav.nick is None:  # the pilot flies nick/roll: push back near walls
            nav = self._pushback(now, inp, nav)
        alarms["position_lost"] = nav.lost
        res = mixer.mix(now, self.cmd_seq, rc,
                        Demand(nick=nav.nick, nick_stamp=nav.stamp, roll=nav.roll,
                               roll_stamp=nav.stamp, yaw=yaw, yaw_stamp=yaw_stamp, gas=gas,
                               gas_stamp=gas_stamp),
                        inhibit=timing.inhibit, rc_ok=rc_ok)
        self.cmd_seq += 1
        stale = list(res.stale)
        if not h_ok and "height" not in stale:
            stale.append("height")
        if yout is None and "yaw" not in stale:
            stale.append("yaw")
        if res.engaged != self._engaged:
            self._engaged = res.engaged
            self._events.append(Event("info", "control.engaged" if res.engaged
                                      else "control.disengaged", {"stale": list(res.stale)}))
        h_err = (h.z_m - self.height_target_m) if h is not None else math.nan
        status = self._status(now, timing, res, yout, h_err, tuple(stale), nav)
        return TickResult(res.command, status, alarms, tuple(self._events))

    def _apply_setpoint(self, inp: ControlInputs) -> None:
        """Take a new ``control.setpoint`` (once per generation); refuse a bad one whole."""
        if inp.setpoint_gen == self._setpoint_gen:
            return
        self._setpoint_gen = inp.setpoint_gen
        sp = inp.setpoint
        if sp is None:
            return
        why = _setpoint_error(sp)
        if why:
            self._events.append(Event("warning", "control.bad_setpoint", {
                "why": why, "height_m": sp.height_m, "yaw_rad": sp.yaw_rad, "mode": sp.mode,
                "goal_x_m": sp.goal_x_m, "goal_y_m": sp.goal_y_m}, counter="bad_setpoints"))
            return
        h, y = sp.height_m, sp.yaw_rad
        before = (self.height_target_m, self.yaw.target_rad)
        if h is not None:
            self.height_target_m = h
        if y is not None:
            self.yaw.set_target(y)
        if sp.goal_yaw_rad is not None and self.yaw.frame == "map":
            self.yaw.set_target(sp.goal_yaw_rad)
        if sp.goal_x_m is not None:  # a go-to faces its path, then this yaw at the goal
            self._goal_yaw = sp.goal_yaw_rad
        if (self.height_target_m, self.yaw.target_rad) != before:  # a peer may repeat itself
            self._events.append(Event("info", "control.setpoint", {
                "height_m": self.height_target_m, "yaw_rad": self.yaw.target_rad,
                "frame": self.yaw.frame}))
        goal = (sp.goal_x_m, sp.goal_y_m) if sp.goal_x_m is not None else None
        if sp.mode or goal is not None:
            mode = sp.mode or self.position.mode
            mode = "hold" if mode == "off" and goal is not None and not sp.mode else mode
            if (mode, goal) != (self.position.mode, self.position.goal):
                self.position.set_mode(mode, goal)  # type: ignore[arg-type]
                self._events.append(Event("info", "control.position_mode", {
                    "mode": mode, "goal_x_m": sp.goal_x_m, "goal_y_m": sp.goal_y_m}))

    def _position(self, now: float, inp: ControlInputs, want: bool, dt_s: float) -> NavDemand:
        """Position hold / go-to on the map pose carried to now by ``state.velocity``."""
        po, v = inp.pose, inp.velocity
        pose_state = self.pose_gate.check(now, po, v)
        nav = None if v is None else NavState(
            stamp=v.stamp, x_m=v.map_x_m, y_m=v.map_y_m, vx_mps=v.map_vx_mps,
            vy_mps=v.map_vy_mps, yaw_rad=v.map_yaw_rad, valid=v.valid,
            converged=v.map_converged, pose_age_s=v.pose_age_s)
        goal = self.position.goal
        out = self.position.step(now, want, pose_state, nav, dt_s, inp.nav)
        self._face_path(now, inp.nav, out)
        if out.event:
            level = "info" if out.event == "reached" else "warning"
            self._events.append(Event(level, f"control.goal_{out.event}", {
                "goal": goal, "error_m": out.error_m,
                "reason": inp.nav.reason if inp.nav is not None else ""}))
        return out

    def _face_path(self, now: float, ref: NavSetpoint | None, out: NavDemand) -> None:
        """While a go-to flies its path, the yaw target (map frame) is the path's direction,
        so the laser's field of view looks where the vehicle goes; once the goal is reached,
        the goal's own yaw if it had one."""
        if out.event == "reached" and self._goal_yaw is not None:
            self.yaw.set_target(self._goal_yaw)
            return
        if (not out.engaged or self.position.mode != "goto" or ref is None
                or ref.state != "following" or self.yaw.frame != "map"
                or (ref.goal_x_m, ref.goal_y_m) != self.position.goal
                or not 0.0 <= now - ref.stamp <= self.cfg.position.max_reference_age_s
                or math.hypot(ref.vx_mps, ref.vy_mps) < FACE_MIN_SPEED_MPS):
            return
        self.yaw.set_target(math.atan2(ref.vy_mps, ref.vx_mps))

    def _pushback(self, now: float, inp: ControlInputs, nav: NavDemand) -> NavDemand:
        """Collision prevention against the pilot (:mod:`quadd.control.pushback`) on a fresh
        planar scan and velocity; ``nav`` unchanged when either is missing or stale."""
        pc, sc, v = self.cfg.position, inp.scan, inp.velocity
        if (pc.pushback_gain_per_s <= 0 or sc is None or v is None or not v.valid
                or not 0.0 <= now - sc.stamp <= pc.max_scan_age_s
                or not 0.0 <= now - v.stamp <= pc.max_velocity_age_s):
            return nav
        c, s = math.cos(v.yaw_rad), math.sin(v.yaw_rad)  # odom frame → heading frame
        if self._margins is None or self._margins[0] is not sc:  # once per scan
            self._margins = (sc, ScanMargins(sc.points_m, pc.pushback_radius_m,
                                             pc.pushback_safety_m, pc.pushback_decel_mps2))
        pb = self._margins[1].pushback(c * v.vx_mps + s * v.vy_mps, -s * v.vx_mps + c * v.vy_mps,
                                       pc.pushback_gain_per_s, self.position.ctrl.per_stick,
                                       self.mixer.max_fraction)
        if pb.excess_mps <= 0.0:
            return nav
        return dataclasses.replace(nav, nick=pb.nick, roll=pb.roll, stamp=v.stamp)

    def _altitude(self, now: float, rc: FcRc | None, h: Height | None, engage: bool,
                  dt_s: float) -> tuple[float | None, float]:
        """Eq. 6: the gas demand and the stamp of the height it came from."""
        if not engage:
            self.pid.disengage()
            return None, math.nan
        assert rc is not None and h is not None
        if not self.pid.engaged:
            self.pid.engage(h.z_m, h.vz_mps, rc.gas)
        lo, hi = self.mixer.gas_window(now, rc.gas)
        out = self.pid.step(h.z_m, h.vz_mps, self.height_target_m, dt_s, lo, hi)
        return out.gas, h.stamp

    def _yaw(self, now: float, inp: ControlInputs, want: bool, dt_s: float
             ) -> tuple[YawOutput | None, float | None, float]:
        """Eq. 7 on the odometry or map yaw; frames are tracked even while disengaged so the
        target stays consistent. Returns the output, the yaw demand and its estimate's stamp."""
        mixer = self.mixer
        od, po = inp.odom, inp.pose
        self._feed_fusion(inp)
        odom_yaw = od.yaw_rad if (od is not None and math.isfinite(od.yaw_rad)
                                  and mixer.fresh("yaw", now, od.stamp)) else None
        map_yaw = po.yaw_rad if (self.cfg.yaw.use_pose and po is not None and po.converged
                                 and math.isfinite(po.yaw_rad)
                                 and mixer.fresh("yaw", now, po.stamp)) else None
        po_stamp = po.stamp if po is not None else math.nan  # the map yaw's stamp
        if map_yaw is not None and odom_yaw is not None and self.fusion is not None:
            fused = self.fusion.yaw(odom_yaw)
            if fused is not None:
                map_yaw = fused
                assert od is not None
                po_stamp = od.stamp
        rate = self._imu_rate(now, inp.imu)
        if rate is not None:
            if odom_yaw is not None and od is not None:
                odom_yaw += rate * min(max(now - od.stamp, 0.0), PREDICT_MAX_S)
            if map_yaw is not None and po is not None:
                map_yaw += rate * min(max(now - po_stamp, 0.0), PREDICT_MAX_S)
        yout = self.yaw.step(odom_yaw, map_yaw, dt_s)
        if yout is None or not want:
            return yout, None, math.nan
        assert od is not None or po is not None
        stamp = po_stamp if (yout.frame == "map" and po is not None) else (
            od.stamp if od is not None else math.nan)
        return yout, yout.offset, stamp

    def _imu_rate(self, now: float, m: ImuSample | None) -> float | None:
        """The latest IMU yaw rate [rad/s] if prediction is on and the sample is fresh."""
        if (not self.cfg.yaw.predict_with_gyro or m is None
                or not 0.0 <= now - m.stamp <= PREDICT_IMU_AGE_S):
            return None
        r = yaw_rate(m.gyro_radps, m.roll_rad, m.pitch_rad)
        return r if math.isfinite(r) else None

    def _feed_fusion(self, inp: ControlInputs) -> None:
        """Give the yaw fusion each new odometry and converged pose once (by generation)."""
        f = self.fusion
        if f is None:
            return
        od, po = inp.odom, inp.pose
        if inp.odom_gen != self._odom_gen and od is not None and math.isfinite(od.yaw_rad):
            f.add_odometry(od.stamp, od.yaw_rad)
        self._odom_gen = inp.odom_gen
        if inp.pose_gen != self._pose_gen and po is not None:
            if po.converged and math.isfinite(po.yaw_rad):
                f.add_pose(po.stamp, po.yaw_rad)
            else:
                f.reset()
        self._pose_gen = inp.pose_gen

    def _status(self, now: float, timing: TickTiming, res: MixResult, yout: YawOutput | None,
                h_err: float, stale: tuple[str, ...], nav: NavDemand) -> ControlStatus:
        tgt = nav.target or (math.nan, math.nan)
        status = ControlStatus(
            stamp=now, seq=self.status_seq, period_s=timing.period_s,
            lateness_s=timing.lateness_s, overruns=timing.overruns, engaged=res.engaged,
            height_target_m=self.height_target_m, height_error_m=h_err,
            yaw_target_rad=yout.target_rad if yout else math.nan,
            yaw_error_rad=yout.error_rad if yout else math.nan,
            program_nick=res.nick, program_roll=res.roll, program_yaw=res.yaw,
            program_gas=res.gas, program_fraction=res.fraction, stale=stale,
            late_ticks=timing.late_ticks, compute_s=0.0,
            yaw_frame=yout.frame if yout else "", storm=timing.inhibit,
            position_mode=self.position.mode, position_engaged=nav.engaged,
            target_x_m=tgt[0], target_y_m=tgt[1], position_error_m=nav.error_m,
        )
        self.status_seq += 1
        return status


def _setpoint_error(sp: Setpoint) -> str:
    """Why ``sp`` is refused ("" if it is good): every field is checked before any is used."""
    h, y = sp.height_m, sp.yaw_rad
    if h is not None and not (math.isfinite(h) and 0 < h <= MAX_TARGET_M):
        return "height_m"
    if y is not None and not math.isfinite(y):
        return "yaw_rad"
    if sp.mode and sp.mode not in MODES:
        return "mode"
    gx, gy = sp.goal_x_m, sp.goal_y_m
    if (gx is None) != (gy is None):
        return "goal needs both goal_x_m and goal_y_m"
    if gx is not None and gy is not None and not (math.isfinite(gx) and math.isfinite(gy)
                                                  and abs(gx) <= MAX_GOAL_M
                                                  and abs(gy) <= MAX_GOAL_M):
        return "goal"
    if sp.goal_yaw_rad is not None and not math.isfinite(sp.goal_yaw_rad):
        return "goal_yaw_rad"
    if sp.mode == "goto" and gx is None:
        return "goto needs a goal"
    return ""
