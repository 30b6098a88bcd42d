"""The user's view as data: what the web page draws, kept as plain JSON-able state.

Pure: :class:`ViewState` takes bus messages and produces the JSON snapshot the page renders,
so it is tested without a browser or a socket.
"""

from __future__ import annotations

import base64
import collections
import math
from typing import Any

import numpy as np

from quadd.gridmap import FREE, OCCUPIED, GridMap
from quadd.msg.base import Message
from quadd.msg.sim import SimTruth
from quadd.msg.state import Height, Odometry, Particles, Pose

#: Seconds of height and yaw history the page shows (the paper's Fig. 4 spans ~30 s).
TRACE_S = 40.0
#: Particles drawn at most: more adds nothing visible and costs WebSocket bandwidth.
MAX_DRAWN_PARTICLES = 1500


def map_payload(grid: GridMap) -> dict[str, Any]:
    """The map as the page wants it: cells 0 free / 1 unknown / 2 occupied, row 0 at the bottom."""
    cells = np.ones(grid.shape, dtype=np.uint8)
    cells[grid.occupancy == FREE] = 0
    cells[grid.occupancy == OCCUPIED] = 2
    return {
        "width": grid.shape[1], "height": grid.shape[0], "resolution_m": grid.resolution_m,
        "origin": list(grid.origin),
        "cells_b64": base64.b64encode(cells.tobytes()).decode("ascii"),
    }


class ViewState:
    """Latest estimate, particles, truth and the height/yaw traces."""

    def __init__(self) -> None:
        self.pose: Pose | None = None
        self.particles: Particles | None = None
        self.truth: SimTruth | None = None
        self.height: collections.deque[tuple[float, float]] = collections.deque(maxlen=4000)
        self.yaw: collections.deque[tuple[float, float]] = collections.deque(maxlen=4000)
        self.truth_yaw: collections.deque[tuple[float, float]] = collections.deque(maxlen=4000)
        self.messages = 0
        self.updates = 0

    def on_message(self, topic: str, msg: Message) -> None:
        """Take one telemetry (or local MCL) message."""
        self.messages += 1
        if topic == "state.pose" and isinstance(msg, Pose):
            self.pose = msg
            self.updates += 1
        elif topic == "mcl.particles" and isinstance(msg, Particles):
            self.particles = msg
        elif topic == "sim.truth" and isinstance(msg, SimTruth):
            self.truth = msg
            self.truth_yaw.append((msg.stamp, math.degrees(msg.yaw_rad)))
        elif topic == "state.height" and isinstance(msg, Height):
            self.height.append((msg.stamp, msg.z_m))
        elif topic == "state.odometry" and isinstance(msg, Odometry):
            self.yaw.append((msg.stamp, math.degrees(msg.yaw_rad)))

    @staticmethod
    def _trace(points: collections.deque[tuple[float, float]], now: float) -> list[list[float]]:
        return [[round(t - now, 3), round(v, 4)] for t, v in points if now - t <= TRACE_S]

    def snapshot(self) -> dict[str, Any]:
        """The JSON state the page draws now."""
        now = max((d[-1][0] for d in (self.height, self.yaw, self.truth_yaw) if d), default=0.0)
        out: dict[str, Any] = {"t": now, "messages": self.messages, "updates": self.updates}
        if self.pose is not None:
            p = self.pose
            cov = np.asarray(p.covariance, dtype=np.float64)
            out["estimate"] = {
                "x": p.x_m, "y": p.y_m, "yaw": p.yaw_rad, "converged": bool(p.converged),
                "cov_xy": cov[:2, :2].round(6).tolist(), "n": p.n_particles,
                "sigma_xy_m": float(math.sqrt(max(0.0, cov[0, 0] + cov[1, 1]))),
            }
        if self.particles is not None:
            poses = np.asarray(self.particles.poses, dtype=np.float64)
            if len(poses) > MAX_DRAWN_PARTICLES:
                poses = poses[:: math.ceil(len(poses) / MAX_DRAWN_PARTICLES)]
            out["particles"] = poses[:, :2].round(3).tolist()
            # robust spread: the few random particles of augmented MCL must not hide convergence
            if len(poses):
                centre = np.median(poses[:, :2], axis=0)
                out["spread_m"] = float(np.median(np.hypot(*(poses[:, :2] - centre).T)))
            else:
                out["spread_m"] = None
        if self.truth is not None:
            t = self.truth
            out["truth"] = {"x": t.x_m, "y": t.y_m, "yaw": t.yaw_rad, "z": t.z_m}
        out["height"] = self._trace(self.height, now)
        out["yaw"] = self._trace(self.yaw, now)
        out["truth_yaw"] = self._trace(self.truth_yaw, now)
        return out
