"""Goals from the user to the vehicle: validated, turned into a ``control.setpoint`` and sent
over the authenticated inbound link (pure but for the send callback)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from quadd.msg.control import MAX_GOAL_M, MODES, Setpoint


class GoalError(ValueError):
    """A goal that is refused before it is sent; the message says why."""


def goal_setpoint(body: dict[str, Any], stamp: float, seq: int) -> Setpoint:
    """The setpoint of a goal request ``{"x_m", "y_m", ["yaw_deg"], ["mode"]}``.

    Raises:
        GoalError: a missing or non-numeric coordinate, an unknown key or mode.
    """
    unknown = sorted(set(body) - {"x_m", "y_m", "yaw_deg", "mode"})
    if unknown:
        raise GoalError(f"unknown keys {unknown}")
    mode = body.get("mode", "goto")
    if mode not in MODES:
        raise GoalError(f"mode must be one of {list(MODES)}, got {mode!r}")
    vals: dict[str, float] = {}
    for key in ("x_m", "y_m", "yaw_deg"):
        v = body.get(key)
        if v is None:
            if key != "yaw_deg" and mode != "off":
                raise GoalError(f"{key} is missing")
            continue
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise GoalError(f"{key} must be a finite number, got {v!r}")
        if key != "yaw_deg" and abs(v) > MAX_GOAL_M:
            raise GoalError(f"{key} beyond {MAX_GOAL_M:g} m")
        vals[key] = float(v)
    if mode == "off":
        return Setpoint(stamp=stamp, seq=seq, mode="off")
    yaw = math.radians(vals["yaw_deg"]) if "yaw_deg" in vals else None
    return Setpoint(stamp=stamp, seq=seq, mode=mode, goal_x_m=vals["x_m"],
                    goal_y_m=vals["y_m"], goal_yaw_rad=yaw)


class GoalSender:
    """Sends goal requests as setpoints (the ground peer's ``POST /goal``).

    Args:
        send: sends one setpoint to the vehicle, or None when there is no vehicle link.
        ready: whether the vehicle's clock is known (the inbound link checks send times).
        now: the vehicle's time now [s].
    """

    def __init__(self, send: Callable[[Setpoint], None] | None, ready: Callable[[], bool],
                 now: Callable[[], float]) -> None:
        self._send, self._ready, self._now = send, ready, now
        self._seq = 0
        self.sent = 0

    def handle(self, body: dict[str, Any]) -> tuple[int, dict[str, Any]]:
        """HTTP status and JSON answer for one goal request."""
        if self._send is None:
            return 503, {"error": "no vehicle link (start quadd ground with --vehicle and "
                                  "--key)"}
        if not self._ready():
            return 503, {"error": "no telemetry from the vehicle yet (its clock is unknown)"}
        try:
            sp = goal_setpoint(body, self._now(), self._seq)
        except GoalError as exc:
            return 400, {"error": str(exc)}
        self._send(sp)
        self._seq += 1
        self.sent += 1
        return 202, {"sent": True, "mode": sp.mode, "x_m": sp.goal_x_m, "y_m": sp.goal_y_m,
                     "yaw_rad": sp.goal_yaw_rad}
