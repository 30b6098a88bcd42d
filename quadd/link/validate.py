"""What a decoded message must satisfy beyond its field types, per message type.

:func:`check_message` runs on every record :mod:`quadd.link.codec` decodes, before the message
can reach a bus: array shapes and dtypes (a pose covariance is a (3, 3) float array), finite
numbers where a consumer computes with them (poses, setpoints, odometry, IMU samples; every
stamp), and ranges a real vehicle can produce (a stick in [−1, 1], a setpoint height in
[1 mm, 10 m]). Fields that legitimately carry NaN ("unknown": a control-status error before the
first estimate, a laser range without echo) are not required to be finite.

Pure: :class:`ValueError` with the field's name for anything that does not hold.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from quadd.msg.base import Message
from quadd.msg.control import ControlStatus, Setpoint
from quadd.msg.fc import FcCommand, FcRc, FcStatus
from quadd.msg.health import Health
from quadd.msg.sensors import ImuSample, LaserScan
from quadd.msg.sim import SimTruth
from quadd.msg.state import FloorRange, Height, Odometry, Particles, PlanarScan, Pose

#: Largest |coordinate| of a position in any frame [m]: far beyond any building or map.
MAX_POSITION_M = 1e5
#: Largest |angle| [rad]: angles are wrapped or accumulate a few turns at most.
MAX_ANGLE_RAD = 1e4
#: Largest setpoint height [m], the bound of ``control.altitude.target_m``.
MAX_SETPOINT_HEIGHT_M = 10.0
#: Largest |seq|: a 63-bit counter.
MAX_SEQ = (1 << 63) - 1

#: Arrays up to this many elements are checked finite as Python floats (faster than numpy's
#: per-call overhead there: a 3 × 3 covariance), larger ones with numpy.
SMALL_ARRAY = 32

_POS = (-MAX_POSITION_M, MAX_POSITION_M)
_ANG = (-MAX_ANGLE_RAD, MAX_ANGLE_RAD)
_STICK = (-1.0, 1.0)
_UNIT = (0.0, 1.0)
_NONNEG = (0.0, math.inf)


@dataclass(frozen=True)
class ArraySpec:
    """An array field: dtype kinds (``"f"`` float, ``"b"`` bool …) and shape, where an int is a
    fixed length and a str names a length shared by the fields that use the same name."""

    kinds: str
    shape: tuple[int | str, ...]
    finite: bool = False


@dataclass(frozen=True)
class Rules:
    """The checks of one message type: arrays, finite floats, closed ranges [lo, hi]."""

    arrays: dict[str, ArraySpec]
    finite: tuple[str, ...] = ()
    ranges: dict[str, tuple[float, float]] | None = None
    extra: Callable[[Any], None] | None = None


def _covariance(name: str, cov: np.ndarray) -> None:
    """A square covariance (already checked finite): a non-negative diagonal, symmetric to
    1e-6 of its largest entry. On the 9 values as Python floats: numpy's per-call overhead is
    most of the time of such small arrays."""
    c = cov.tolist()
    n = len(c)
    if n and min([c[i][i] for i in range(n)]) < 0:
        raise ValueError(f"{name}: negative variance on the diagonal")
    scale = max([abs(x) for row in c for x in row], default=0.0)
    asym = max([abs(c[i][j] - c[j][i]) for i in range(n) for j in range(i + 1, n)],
               default=0.0)
    if asym > 1e-6 * scale:
        raise ValueError(f"{name}: not symmetric")


def _pose_extra(m: Any) -> None:
    _covariance("covariance", m.covariance)


_F = "f"
RULES: dict[type[Message], Rules] = {
    LaserScan: Rules({"ranges_m": ArraySpec(_F, ("n",)),
                      "angles_rad": ArraySpec(_F, ("n",), finite=True),
                      "intensity": ArraySpec(_F, ("n",))},
                     ("range_min_m", "range_max_m", "scan_time_s"),
                     {"range_min_m": _NONNEG, "range_max_m": _NONNEG,
                      "scan_time_s": (0.0, 10.0), "device_stamp_ms": (0, 1 << 32)}),
    ImuSample: Rules({}, ("acc_mps2", "gyro_radps", "mag", "roll_rad", "pitch_rad", "yaw_rad"),
                     {"roll_rad": _ANG, "pitch_rad": _ANG, "yaw_rad": _ANG,
                      "sample_counter": (0, 65535)}),
    FcRc: Rules({}, ("nick", "roll", "yaw", "gas"),
                {"nick": _STICK, "roll": _STICK, "yaw": _STICK, "gas": _UNIT}),
    FcStatus: Rules({}),
    FcCommand: Rules({}, ("nick", "roll", "yaw", "gas"),
                     {"nick": _STICK, "roll": _STICK, "yaw": _STICK, "gas": _UNIT}),
    PlanarScan: Rules({"points_m": ArraySpec(_F, ("n", 2), finite=True)},
                      ("roll_rad", "pitch_rad"), {"roll_rad": _ANG, "pitch_rad": _ANG}),
    FloorRange: Rules({}, (), {"n_valid": (0, 1 << 20)}),
    Height: Rules({}, ("z_m", "vz_mps", "variance_m2"), {"variance_m2": _NONNEG}),
    Odometry: Rules({"covariance": ArraySpec(_F, (3, 3), finite=True)},
                    ("x_m", "y_m", "yaw_rad", "dx_m", "dy_m", "dyaw_rad", "score"),
                    {"x_m": _POS, "y_m": _POS, "yaw_rad": _ANG, "dx_m": _POS, "dy_m": _POS,
                     "dyaw_rad": _ANG, "score": _UNIT, "n_points": (0, 1 << 20),
                     "iterations": (0, 1 << 20)}, _pose_extra),
    Pose: Rules({"covariance": ArraySpec(_F, (3, 3), finite=True)},
                ("x_m", "y_m", "yaw_rad"),
                {"x_m": _POS, "y_m": _POS, "yaw_rad": _ANG, "n_particles": (0, 1 << 24)},
                _pose_extra),
    Particles: Rules({"poses": ArraySpec(_F, ("m", 3), finite=True),
                      "weights": ArraySpec(_F, ("m",), finite=True)}),
    Setpoint: Rules({}, ("height_m", "yaw_rad"),
                    {"height_m": (1e-3, MAX_SETPOINT_HEIGHT_M), "yaw_rad": _ANG}),
    ControlStatus: Rules({}),
    Health: Rules({}),
    SimTruth: Rules({}, ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad", "vx_mps",
                         "vy_mps", "vz_mps", "surface_z_m")),
}


def _check_arrays(m: Message, arrays: dict[str, ArraySpec]) -> None:
    lengths: dict[str, int] = {}
    for name, spec in arrays.items():
        a = getattr(m, name)
        if a is None:
            continue
        if a.dtype.kind not in spec.kinds:
            raise ValueError(f"{name}: dtype {a.dtype.str} (expected kind {spec.kinds!r})")
        if a.ndim != len(spec.shape):
            raise ValueError(f"{name}: shape {a.shape} (expected {len(spec.shape)} axes)")
        for axis, (want, got) in enumerate(zip(spec.shape, a.shape, strict=True)):
            if isinstance(want, int):
                if got != want:
                    raise ValueError(f"{name}: shape {a.shape}, axis {axis} must be {want}")
            elif lengths.setdefault(want, got) != got:
                raise ValueError(f"{name}: length {got} differs from {lengths[want]}")
        if spec.finite and not (all(map(math.isfinite, a.ravel().tolist()))
                                if a.size <= SMALL_ARRAY else np.isfinite(a).all()):
            raise ValueError(f"{name}: not finite")


def _floats(v: Any) -> tuple[float, ...]:
    if v is None:
        return ()
    return tuple(v) if isinstance(v, tuple) else (v,)


def check_message(m: Message) -> None:
    """Raise :class:`ValueError` naming the field unless ``m`` satisfies its type's rules."""
    if not math.isfinite(m.stamp):
        raise ValueError("stamp: not finite")
    if not 0 <= m.seq <= MAX_SEQ:
        raise ValueError(f"seq: {m.seq} out of range")
    rules = RULES.get(type(m))
    if rules is None:
        return
    _check_arrays(m, rules.arrays)
    for name in rules.finite:
        v = getattr(m, name)
        if not (math.isfinite(v) if type(v) is float else all(map(math.isfinite, _floats(v)))):
            raise ValueError(f"{name}: not finite")
    for name, (lo, hi) in (rules.ranges or {}).items():
        v = getattr(m, name)
        if v is not None and not lo <= v <= hi:
            raise ValueError(f"{name}: {v!r} outside [{lo}, {hi}]")
    if rules.extra is not None:
        rules.extra(m)
