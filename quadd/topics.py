"""Every bus topic, declared once with its message type (docs/design.md, rule 3).

Publishing or subscribing to a topic that is not here, or with a different type, fails when the
component starts (:class:`quadd.bus.Bus` checks it), not in flight.
"""

from __future__ import annotations

from types import MappingProxyType

from quadd.msg.base import Message
from quadd.msg.control import ControlStatus, Setpoint
from quadd.msg.fc import FcCommand, FcRc, FcStatus
from quadd.msg.health import Health
from quadd.msg.sensors import ImuSample, LaserScan
from quadd.msg.sim import SimTruth
from quadd.msg.state import FloorRange, Height, Odometry, Particles, PlanarScan, Pose

TOPICS: MappingProxyType[str, type[Message]] = MappingProxyType(
    {
        # drivers
        "laser.scan": LaserScan,
        "imu.sample": ImuSample,
        "fc.rc": FcRc,
        "fc.status": FcStatus,
        "fc.command": FcCommand,
        # estimation
        "laser.planar": PlanarScan,
        "laser.floor": FloorRange,
        "state.height": Height,
        "state.odometry": Odometry,
        "state.pose": Pose,
        "mcl.particles": Particles,
        # control
        "control.setpoint": Setpoint,
        "control.status": ControlStatus,
        # daemon
        "health": Health,
        # simulator ground truth (only published by `quadd sim`)
        "sim.truth": SimTruth,
    }
)
