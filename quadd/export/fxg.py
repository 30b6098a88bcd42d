"""A flight's messages as Foxglove channels (the ``foxglove-sdk`` extra), for MCAP and live.

:class:`FoxgloveChannels` opens the channels on a ``foxglove.Context``; whatever sinks the
context has (an MCAP writer, a WebSocket server) get the messages. Log time is the message's
stamp (``stamp`` seconds → nanoseconds), and so is each message's own ``timestamp``.

| channel | schema | from |
| --- | --- | --- |
| ``/scan`` | ``foxglove.LaserScan`` (frame ``laser``; no echo = NaN) | ``laser.scan`` |
| ``/pose`` | ``foxglove.PoseInFrame`` (frame ``map``) | ``state.pose`` |
| ``/odom`` | ``foxglove.PoseInFrame`` (frame ``odom``) | ``state.odometry`` |
| ``/truth`` | ``foxglove.PoseInFrame`` (frame ``map``) | ``sim.truth`` |
| ``/particles`` | ``foxglove.PosesInFrame`` (frame ``map``) | ``mcl.particles`` |
| ``/map`` | ``foxglove.Grid`` (frame ``map``; int8: 0 free, 100 occupied, −1 unknown) | the map |
| ``/tf`` | ``foxglove.FrameTransform`` (:mod:`quadd.export.frames`) | the transform tree |
| ``/state/height``, ``/health``, … | JSON (``/`` + the topic, ``.`` → ``/``) | every other topic |

The JSON channels carry a message's scalar fields (arrays up to :data:`JSON_MAX_ARRAY`
elements as nested lists, larger ones left out, non-finite floats as null), which is what
Foxglove's plots read: ``/state/height.z_m``, ``/imu/sample.yaw_rad.@degrees``.
"""

from __future__ import annotations

import math
import typing
from collections.abc import Callable
from typing import Any

import foxglove
import numpy as np
from foxglove.channels import (
    FrameTransformChannel,
    GridChannel,
    LaserScanChannel,
    PoseInFrameChannel,
    PosesInFrameChannel,
)
from foxglove.messages import (
    FrameTransform,
    Grid,
    LaserScan,
    PackedElementField,
    PackedElementFieldNumericType,
    Pose,
    PoseInFrame,
    PosesInFrame,
    Quaternion,
    Timestamp,
    Vector2,
    Vector3,
)

from quadd.export.frames import LASER, MAP, ODOM, FrameTree, Transform, quat_zyx, stamp_ns
from quadd.gridmap import GridMap
from quadd.msg.base import Message
from quadd.msg.sensors import LaserScan as QLaserScan
from quadd.msg.sim import SimTruth
from quadd.msg.state import Odometry, Particles
from quadd.msg.state import Pose as QPose
from quadd.topics import TOPICS

#: Arrays up to this many elements go into the JSON channels (a 3×3 covariance); scans and
#: particle sets have their own schemas.
JSON_MAX_ARRAY = 16
#: Topics with a Foxglove schema of their own (and no JSON channel).
SCHEMA_ONLY = frozenset({"laser.scan", "laser.planar", "mcl.particles"})
#: Channel → Foxglove schema name of the schema'd channels.
SCHEMAS = {"/scan": "foxglove.LaserScan", "/pose": "foxglove.PoseInFrame",
           "/odom": "foxglove.PoseInFrame", "/truth": "foxglove.PoseInFrame",
           "/particles": "foxglove.PosesInFrame", "/map": "foxglove.Grid",
           "/tf": "foxglove.FrameTransform"}


def json_topic(topic: str) -> str:
    """The JSON channel of bus topic ``topic`` (``state.height`` → ``/state/height``)."""
    return "/" + topic.replace(".", "/")


def timestamp(stamp_s: float) -> Timestamp:
    ns = stamp_ns(stamp_s)
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _pose(x: float, y: float, z: float, q: tuple[float, float, float, float]) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z),
                orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))


def json_value(v: Any) -> Any:
    """A field value as JSON (None for an array too large for a plot)."""
    if isinstance(v, np.ndarray):
        return None if v.size > JSON_MAX_ARRAY else json_value(v.tolist())
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, (list, tuple)):
        return [json_value(x) for x in v]
    if isinstance(v, dict):
        return {str(k): json_value(x) for k, x in v.items()}
    return v


def json_fields(msg: Message) -> dict[str, Any]:
    """The message's fields as a JSON object (large arrays left out)."""
    out = {}
    for name in msg.__dataclass_fields__:
        v = json_value(getattr(msg, name))
        if v is not None or not isinstance(getattr(msg, name), np.ndarray):
            out[name] = v
    return out


_JSON_TYPES = {float: "number", int: "integer", bool: "boolean", str: "string"}


_SCHEMAS: dict[type, dict[str, Any]] = {}


def json_schema(cls: type[Message]) -> dict[str, Any]:
    """A JSON schema of ``cls``'s fields (numbers may be null: NaN has no JSON form)."""
    if cls in _SCHEMAS:
        return _SCHEMAS[cls]
    props: dict[str, Any] = {}
    for name, tp in typing.get_type_hints(cls).items():
        if name.startswith("__"):
            continue
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        base = tp if tp in _JSON_TYPES else (args[0] if len(args) == 1 else None)
        if base in _JSON_TYPES:
            kind = _JSON_TYPES[base]
            props[name] = {"type": [kind, "null"] if kind == "number" else kind}
        elif typing.get_origin(tp) is dict or tp is dict:
            props[name] = {"type": "object"}
        else:
            props[name] = {"type": ["array", "null"]}
    schema = {"title": f"quadd.{cls.__name__}", "type": "object", "properties": props}
    _SCHEMAS[cls] = schema
    return schema


def grid_message(grid: GridMap, stamp_s: float) -> Grid:
    """The map as a ``foxglove.Grid``: row 0 at the origin, int8 cells as in ROS."""
    w = grid.shape[1]
    ox, oy, oyaw = grid.origin
    return Grid(timestamp=timestamp(stamp_s), frame_id=MAP,
                pose=_pose(ox, oy, 0.0, quat_zyx(0.0, 0.0, oyaw)), column_count=w,
                cell_size=Vector2(x=grid.resolution_m, y=grid.resolution_m),
                row_stride=w, cell_stride=1,
                fields=[PackedElementField(name="occupancy", offset=0,
                                           type=PackedElementFieldNumericType.Int8)],
                data=np.ascontiguousarray(grid.occupancy, dtype=np.int8).tobytes())


def laser_message(msg: QLaserScan) -> LaserScan:
    """A scan as a ``foxglove.LaserScan`` in the ``laser`` frame (no echo: NaN)."""
    r = np.asarray(msg.ranges_m, dtype=np.float64)
    r = np.where((r > 0) & np.isfinite(r), r, np.nan)
    a = msg.angles_rad
    inten = [] if msg.intensity is None else np.asarray(msg.intensity, np.float64).tolist()
    return LaserScan(timestamp=timestamp(msg.stamp), frame_id=LASER,
                     pose=_pose(0.0, 0.0, 0.0, (0.0, 0.0, 0.0, 1.0)),
                     start_angle=float(a[0]) if len(a) else 0.0,
                     end_angle=float(a[-1]) if len(a) else 0.0,
                     ranges=r.tolist(), intensities=inten)


def transform_message(t: Transform) -> FrameTransform:
    q = t.rotation
    return FrameTransform(timestamp=timestamp(t.stamp), parent_frame_id=t.parent,
                          child_frame_id=t.child, translation=Vector3(x=t.translation[0],
                          y=t.translation[1], z=t.translation[2]),
                          rotation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))


class FoxgloveChannels:
    """The channels of one flight on ``context``.

    Args:
        context: the sinks' context (``foxglove.Context()``).
        grid: the map for ``/map`` (None: no map channel).
        mount: the static ``base_link → laser`` transform, logged before the first message.
    """

    def __init__(self, context: foxglove.Context, grid: GridMap | None,
                 mount: Transform) -> None:
        self.context = context
        self.grid = grid
        self.mount = mount
        self.frames = FrameTree()
        self.counts: dict[str, int] = {}
        self._scan = LaserScanChannel("/scan", context=context)
        self._pose = PoseInFrameChannel("/pose", context=context)
        self._odom = PoseInFrameChannel("/odom", context=context)
        self._truth = PoseInFrameChannel("/truth", context=context)
        self._particles = PosesInFrameChannel("/particles", context=context)
        self._map = GridChannel("/map", context=context) if grid is not None else None
        self._tf = FrameTransformChannel("/tf", context=context)
        self._json: dict[str, foxglove.Channel] = {}
        self._started = False
        self._handlers: dict[str, Callable[[Any], None]] = {
            "laser.scan": self._on_scan, "state.pose": self._on_pose,
            "state.odometry": self._on_odom, "sim.truth": self._on_truth,
            "mcl.particles": self._on_particles}

    @property
    def started(self) -> bool:
        """Whether a message was published (and with it the map and the laser mount)."""
        return self._started

    def _count(self, channel: str) -> None:
        self.counts[channel] = self.counts.get(channel, 0) + 1

    def publish_map(self, stamp_s: float) -> None:
        """Log the map (once at the start of a file; again for a live client that joins)."""
        if self._map is not None and self.grid is not None:
            self._map.log(grid_message(self.grid, stamp_s), log_time=stamp_ns(stamp_s))
            self._count("/map")

    def _log_tf(self, t: Transform) -> None:
        self._tf.log(transform_message(t), log_time=stamp_ns(t.stamp))
        self._count("/tf")

    def publish(self, topic: str, msg: Message) -> None:
        """Log one bus message on its channels, with log time = ``msg.stamp``."""
        if not self._started:
            self._started = True
            self.publish_map(msg.stamp)
            self._log_tf(Transform(msg.stamp, self.mount.parent, self.mount.child,
                                   self.mount.translation, self.mount.rotation))
        handler = self._handlers.get(topic)
        if handler is not None:
            handler(msg)
        for t in self.frames.update(topic, msg):
            self._log_tf(t)
        if topic not in SCHEMA_ONLY:
            self._log_json(topic, msg)

    def _log_json(self, topic: str, msg: Message) -> None:
        ch = self._json.get(topic)
        if ch is None:
            cls = TOPICS.get(topic, type(msg))
            ch = self._json[topic] = foxglove.Channel(json_topic(topic), schema=json_schema(cls),
                                                      context=self.context)
        ch.log(json_fields(msg), log_time=stamp_ns(msg.stamp))
        self._count(json_topic(topic))

    def _on_scan(self, msg: QLaserScan) -> None:
        self._scan.log(laser_message(msg), log_time=stamp_ns(msg.stamp))
        self._count("/scan")

    def _planar_pose(self, ch: PoseInFrameChannel, name: str, frame: str, stamp: float,
                     x: float, y: float, z: float, q: tuple[float, float, float, float]) -> None:
        ch.log(PoseInFrame(timestamp=timestamp(stamp), frame_id=frame, pose=_pose(x, y, z, q)),
               log_time=stamp_ns(stamp))
        self._count(name)

    def _on_pose(self, msg: QPose) -> None:
        self._planar_pose(self._pose, "/pose", MAP, msg.stamp, msg.x_m, msg.y_m, 0.0,
                          quat_zyx(0.0, 0.0, msg.yaw_rad))

    def _on_odom(self, msg: Odometry) -> None:
        self._planar_pose(self._odom, "/odom", ODOM, msg.stamp, msg.x_m, msg.y_m, 0.0,
                          quat_zyx(0.0, 0.0, msg.yaw_rad))

    def _on_truth(self, msg: SimTruth) -> None:
        self._planar_pose(self._truth, "/truth", MAP, msg.stamp, msg.x_m, msg.y_m, msg.z_m,
                          quat_zyx(msg.roll_rad, msg.pitch_rad, msg.yaw_rad))

    def _on_particles(self, msg: Particles) -> None:
        poses = [_pose(float(x), float(y), 0.0, quat_zyx(0.0, 0.0, float(th)))
                 for x, y, th in np.asarray(msg.poses, dtype=np.float64)]
        self._particles.log(PosesInFrame(timestamp=timestamp(msg.stamp), frame_id=MAP,
                                         poses=poses), log_time=stamp_ns(msg.stamp))
        self._count("/particles")
