"""Yaw P controller, eq. 7 of Grzonka et al. (2008): C_ψ = Kp·(ψ − ψ*), angles wrapped.

Pure code. The output is the program's yaw stick *offset* in normalised units; positive yaw
stick turns counter-clockwise (ψ increasing), so the offset opposes the error:

    yaw_offset = −Kp · wrap(ψ − ψ*),   wrap to (−π, π]

Choice of yaw estimate (:class:`YawP`): the MCL pose's yaw (map frame) while it is fresh and
converged, otherwise the scan matcher's odometry yaw (odom frame, 0 at start). The target ψ* is
held in the frame currently steered on. When the frame changes, the target is re-expressed in
the new frame with the offset between the frames (ψ_map − ψ_odom, taken from the latest tick
on which both were available), so the error — and the command — does not jump: the vehicle
keeps the heading it was holding. A target set with :meth:`YawP.set_target` (from config or
the ground peer) is in the frame steered on at that moment.

The *map goal*: the configured target (``control.yaw.target_deg``) is a map heading; until the
map frame is available it is held in the odometry frame (whose heading at start is taken as the
map's). After the bumpless switch the target then slews to the map goal at no more than
:data:`GOAL_SLEW_RADPS`, so the odometry's drift before MCL converged is not kept for the rest
of the flight, and the command still never jumps. A target set while steering on the map is
the new map goal; one set while steering on odometry is kept as it is (no map goal).

:class:`YawFusion` is the map yaw steered on: a complementary filter of the scan-matcher
odometry yaw (precise short-term: gyro-fused increments) and MCL's absolute yaw (unbiased but
noisy): ψ_map = ψ_odom + o, with the offset o low-passed towards wrap(ψ_MCL − ψ_odom) at each
pose (time constant ``tau_s``), so it neither drifts with the odometry nor jitters with MCL.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

TWO_PI = 2.0 * math.pi
ODOM, MAP = "odom", "map"
# The target moves towards the map goal at most this fast [rad/s] (5°/s): a drift of a degree
# is gone in 0.2 s, and a large difference becomes a slow turn, never a jump.
GOAL_SLEW_RADPS = math.radians(5.0)
# A pose whose yaw differs from the fused one by more than this [rad] (10°: far beyond MCL's
# noise) re-initialises the offset: a re-localisation or an odometry restart, not noise.
FUSION_RESET_RAD = math.radians(10.0)
# A pose farther than this [s] from every remembered odometry stamp cannot be paired with one.
FUSION_PAIR_S = 0.06
# Odometry (stamp, yaw) remembered to pair with poses: 32 scans ≈ 3 s at 10 Hz, longer than
# MCL's latency behind the scan it used.
FUSION_HISTORY = 32


def wrap_angle(a: float) -> float:
    """``a`` [rad] wrapped to (−π, π]. Raises ValueError for a non-finite angle."""
    if not math.isfinite(a):
        raise ValueError(f"non-finite angle {a!r}")
    r = math.remainder(a, TWO_PI)  # in [−π, π]; exact, no accumulated rounding
    return math.pi if r <= -math.pi else r


@dataclass(slots=True)  # a per-tick record: never mutated, not frozen (see quadd.control)
class YawOutput:
    """One step of the yaw controller.

    Attributes:
        offset: the program's yaw stick offset, normalised, clamped to ±limit.
        error_rad: wrap(ψ − ψ*) [rad].
        yaw_rad: the estimate steered on [rad], in ``frame``.
        target_rad: ψ* in ``frame`` [rad].
        frame: ``"odom"`` or ``"map"``.
    """

    offset: float
    error_rad: float
    yaw_rad: float
    target_rad: float
    frame: str


class YawP:
    """Eq. 7 with frame selection and a bumpless frame switch.

    Args:
        kp: proportional gain [stick/rad].
        target_rad: initial target ψ* [rad] (in the first frame steered on).
        limit: |offset| cap, normalised stick units (the mixer clamps again).

    Raises:
        ValueError: a negative or non-finite gain or limit.
    """

    def __init__(self, kp: float, target_rad: float = 0.0, limit: float = 1.0,
                 goal_slew_radps: float = GOAL_SLEW_RADPS) -> None:
        if not (math.isfinite(kp) and kp >= 0):
            raise ValueError(f"kp must be finite and ≥ 0, got {kp!r}")
        if not (math.isfinite(limit) and limit >= 0):
            raise ValueError(f"limit must be finite and ≥ 0, got {limit!r}")
        self.kp = kp
        self.limit = limit
        self.target_rad = wrap_angle(target_rad)
        self.goal_slew_radps = goal_slew_radps
        # the map heading the target slews to while steering on the map (None: none)
        self.map_goal_rad: float | None = self.target_rad
        self.frame = ""  # not yet steered on any frame
        self._map_minus_odom: float | None = None

    def set_target(self, target_rad: float) -> None:
        """New target ψ* [rad] in the frame steered on now (or the first one)."""
        self.target_rad = wrap_angle(target_rad)
        if self.frame == MAP or not self.frame:
            self.map_goal_rad = self.target_rad
        else:
            self.map_goal_rad = None

    def step(self, odom_yaw: float | None, map_yaw: float | None,
             dt_s: float = 0.0) -> YawOutput | None:
        """One control step.

        Args:
            odom_yaw: odometry yaw [rad] if fresh, else None.
            map_yaw: map yaw [rad] (fused or MCL's) if fresh and converged (and wanted), else
                None.
            dt_s: time since the previous step [s] (how far the target may slew to the goal).

        Returns:
            The output, or None when neither estimate is usable (the yaw part must be zero).
        """
        if odom_yaw is not None and map_yaw is not None:
            self._map_minus_odom = wrap_angle(map_yaw - odom_yaw)
        if map_yaw is not None:
            frame, yaw = MAP, map_yaw
        elif odom_yaw is not None:
            frame, yaw = ODOM, odom_yaw
        else:
            return None
        yaw = wrap_angle(yaw)
        was = self.frame
        if self.frame and frame != self.frame and self._map_minus_odom is not None:
            shift = self._map_minus_odom if frame == MAP else -self._map_minus_odom
            self.target_rad = wrap_angle(self.target_rad + shift)
        self.frame = frame
        if frame == MAP == was and self.map_goal_rad is not None and dt_s > 0:
            # (not on the switching step itself: that one is exactly bumpless)
            gap = wrap_angle(self.map_goal_rad - self.target_rad)
            step = max(-self.goal_slew_radps * dt_s, min(self.goal_slew_radps * dt_s, gap))
            self.target_rad = wrap_angle(self.target_rad + step)
        err = wrap_angle(yaw - self.target_rad)
        offset = max(-self.limit, min(self.limit, -self.kp * err))
        return YawOutput(offset=offset, error_rad=err, yaw_rad=yaw, target_rad=self.target_rad,
                         frame=frame)


class YawFusion:
    """Map yaw = odometry yaw + a low-passed map−odometry offset (complementary filter).

    Args:
        tau_s: time constant [s] of the offset's low pass (> 0).

    Raises:
        ValueError: ``tau_s`` not finite and > 0.
    """

    def __init__(self, tau_s: float) -> None:
        if not (math.isfinite(tau_s) and tau_s > 0):
            raise ValueError(f"tau_s must be finite and > 0, got {tau_s!r}")
        self.tau_s = tau_s
        self.offset_rad: float | None = None  # map − odom [rad]
        self._odom: collections.deque[tuple[float, float]] = collections.deque(
            maxlen=FUSION_HISTORY)
        self._last_pose_stamp: float | None = None

    def add_odometry(self, stamp: float, yaw_rad: float) -> None:
        """An odometry yaw [rad] at ``stamp`` [s] (stamps ascending; an older one is ignored)."""
        if self._odom and stamp <= self._odom[-1][0]:
            return
        self._odom.append((stamp, yaw_rad))

    def add_pose(self, stamp: float, yaw_rad: float) -> bool:
        """A converged MCL yaw [rad] at ``stamp`` [s]; False if no odometry pairs with it."""
        odom = self._odom_at(stamp)
        if odom is None:
            return False
        meas = wrap_angle(yaw_rad - odom)
        last = self._last_pose_stamp
        if (self.offset_rad is None or last is None
                or abs(wrap_angle(meas - self.offset_rad)) > FUSION_RESET_RAD):
            self.offset_rad = meas
        else:
            k = min(1.0, max(0.0, stamp - last) / self.tau_s)
            self.offset_rad = wrap_angle(self.offset_rad + k * wrap_angle(meas - self.offset_rad))
        self._last_pose_stamp = stamp
        return True

    def reset(self) -> None:
        """Forget the offset (MCL lost convergence)."""
        self.offset_rad = None
        self._last_pose_stamp = None

    def yaw(self, odom_yaw: float) -> float | None:
        """The fused map yaw [rad] for the current odometry yaw, or None before any pose."""
        if self.offset_rad is None:
            return None
        return wrap_angle(odom_yaw + self.offset_rad)

    def _odom_at(self, stamp: float) -> float | None:
        """Odometry yaw at ``stamp``: the remembered one nearest in time (MCL runs on the same
        scans as the odometry, so the stamps normally coincide)."""
        # the first nearest, as min(…, key=|Δt|) would give, without a key call per entry
        it = iter(self._odom)
        best = next(it, None)
        if best is None:
            return None
        best_dt = abs(best[0] - stamp)
        for p in it:
            dt = abs(p[0] - stamp)
            if dt < best_dt:
                best, best_dt = p, dt
        if best_dt > FUSION_PAIR_S:
            return None
        return best[1]


def yaw_rate(gyro_radps: tuple[float, float, float], roll_rad: float, pitch_rad: float) -> float:
    """ψ̇ [rad/s] from body rates (p, q, r) at roll φ, pitch θ: (q·sin φ + r·cos φ) / cos θ
    (Z-Y-X Euler kinematics)."""
    _, q, r = gyro_radps
    return (q * math.sin(roll_rad) + r * math.cos(roll_rad)) / math.cos(pitch_rad)
