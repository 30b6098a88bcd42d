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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

TWO_PI = 2.0 * math.pi
ODOM, MAP = "odom", "map"


def wrap_angle(a: float) -> float:
    """``a`` [rad] wrapped to (−π, π]. Raises ValueError for a non-finite angle."""
    if not math.isfinite(a):
        raise ValueError(f"non-finite angle {a!r}")
    r = math.remainder(a, TWO_PI)  # in [−π, π]; exact, no accumulated rounding
    return math.pi if r <= -math.pi else r


@dataclass(frozen=True, slots=True)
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

    def __init__(self, kp: float, target_rad: float = 0.0, limit: float = 1.0) -> None:
        if not (math.isfinite(kp) and kp >= 0):
            raise ValueError(f"kp must be finite and ≥ 0, got {kp!r}")
        if not (math.isfinite(limit) and limit >= 0):
            raise ValueError(f"limit must be finite and ≥ 0, got {limit!r}")
        self.kp = kp
        self.limit = limit
        self.target_rad = wrap_angle(target_rad)
        self.frame = ""  # not yet steered on any frame
        self._map_minus_odom: float | None = None

    def set_target(self, target_rad: float) -> None:
        """New target ψ* [rad] in the frame steered on now (or the first one)."""
        self.target_rad = wrap_angle(target_rad)

    def step(self, odom_yaw: float | None, map_yaw: float | None) -> YawOutput | None:
        """One control step.

        Args:
            odom_yaw: odometry yaw [rad] if fresh, else None.
            map_yaw: MCL pose yaw [rad] if fresh and converged (and wanted), else None.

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
        if self.frame and frame != self.frame and self._map_minus_odom is not None:
            shift = self._map_minus_odom if frame == MAP else -self._map_minus_odom
            self.target_rad = wrap_angle(self.target_rad + shift)
        self.frame = frame
        err = wrap_angle(yaw - self.target_rad)
        offset = max(-self.limit, min(self.limit, -self.kp * err))
        return YawOutput(offset=offset, error_rad=err, yaw_rad=yaw, target_rad=self.target_rad,
                         frame=frame)
