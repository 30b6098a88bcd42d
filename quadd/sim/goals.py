"""A scenario's go-to goals, sent to the simulated daemon the way a ground peer sends them.

:class:`GoalSender` runs in the simulator's process beside the daemon, on the daemon's clock:
each goal of the scenario becomes an authenticated ``control.setpoint`` (mode ``goto``)
sealed with the run's key and sent as a UDP datagram to the daemon's inbound port on
loopback, so it takes the real path of a goal (MAC, replay window, codec, the inbound
component's checks) into the daemon. Goals go in list order: the first at its ``t_s``, each
next one ``dwell_s`` after the daemon's ``nav.setpoint`` said the previous one was
``reached`` (or ``timeout_s`` after it was sent, reached or not). A goal the daemon has not
answered (no ``nav.setpoint`` for it) is sent again every :data:`RESEND_S`.
"""

from __future__ import annotations

import socket
from collections.abc import Sequence

from quadd.bus import Bus
from quadd.clock import Clock
from quadd.ground.goals import goal_setpoint
from quadd.link.inbound import InboundSender
from quadd.logsetup import get_logger
from quadd.msg.control import NavSetpoint
from quadd.sim.scenario import Goal

#: Simulated seconds between two looks at the daemon's answer.
POLL_S = 0.1
#: Simulated seconds before an unanswered goal is sent again.
RESEND_S = 1.0


class GoalSender:
    """Sends ``goals`` to ``127.0.0.1:port`` sealed with ``key``; reads answers on ``bus``."""

    def __init__(self, goals: Sequence[Goal], key: bytes, port: int, clock: Clock,
                 bus: Bus) -> None:
        self.goals, self.port, self.clock, self.bus = tuple(goals), port, clock, bus
        self._sender = InboundSender(key, "scenario", clock)
        self.log = get_logger("sim.goals")
        self.sent = 0

    def _answer(self, goal: Goal) -> str | None:
        """The daemon's state for ``goal`` (``following``/``reached``/…), None if not its goal."""
        m = self.bus.latest("nav.setpoint").value
        if isinstance(m, NavSetpoint) and (m.goal_x_m, m.goal_y_m) == (goal.x_m, goal.y_m):
            return m.state
        return None

    async def run(self) -> None:
        """Send every goal in turn (returns after the last was reached or timed out)."""
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            for i, goal in enumerate(self.goals):
                await self.clock.sleep_until(goal.t_s)
                await self._fly_one(sock, i, goal)

    async def _fly_one(self, sock: socket.socket, i: int, goal: Goal) -> None:
        t_sent = self.clock.now()
        last_send, reached_at = -1e9, None
        while self.clock.now() - t_sent < goal.timeout_s:
            now = self.clock.now()
            state = self._answer(goal)
            if state is None and now - last_send >= RESEND_S:
                sp = goal_setpoint({"x_m": goal.x_m, "y_m": goal.y_m}, now, self.sent)
                sock.sendto(self._sender.datagram("control.setpoint", sp),
                            ("127.0.0.1", self.port))
                self.sent += 1
                last_send = now
                self.log.info("sim.goal_sent", index=i, x_m=goal.x_m, y_m=goal.y_m, t_s=now)
            if state == "reached" and reached_at is None:
                reached_at = now
                self.log.info("sim.goal_reached", index=i, t_s=now)
            if state == "unreachable":
                self.log.warning("sim.goal_unreachable", index=i)
                return
            if reached_at is not None and now - reached_at >= goal.dwell_s:
                return
            await self.clock.sleep(POLL_S)
        self.log.warning("sim.goal_timeout", index=i, timeout_s=goal.timeout_s)
