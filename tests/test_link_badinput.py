"""Bad input on the link: every decoder raises only CodecError, every record is checked against
its message type before a bus sees it, and Inbound.handle never raises (it counts and drops)."""

from __future__ import annotations

import contextlib
import math
import os

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadd.bus import Bus
from quadd.clock import ManualClock
from quadd.component import Context
from quadd.config.link import LinkConfig
from quadd.link.auth import seal
from quadd.link.codec import CodecError, decode, encode, encode_fields
from quadd.link.inbound import Inbound
from quadd.logsetup import get_logger
from quadd.msg.control import Setpoint
from quadd.msg.state import Pose
from quadd.topics import TOPICS

KEY = os.urandom(32)
POSE = Pose(stamp=1.0, seq=0, x_m=1.0, y_m=2.0, yaw_rad=0.5, covariance=np.eye(3) * 0.01,
            converged=True, n_particles=500)


def record(topic: str, fields: dict, stamp: object = 1.0, seq: object = 0) -> bytes:
    return msgpack.packb({"v": 1, "topic": topic, "stamp": stamp, "seq": seq,
                          "fields": fields}, use_bin_type=True)


def pose_fields(**over: object) -> dict:
    f = encode_fields(POSE)
    f.update(over)
    return f


def arr(dtype: str, shape: list[int], data: bytes | None = None) -> dict:
    n = math.prod(shape)
    return {"dtype": dtype, "shape": shape,
            "data": bytes(n * np.dtype(dtype).itemsize) if data is None else data}


def test_huge_zero_size_shape_is_a_codec_error():
    """[0, 2**64 - 1] multiplies to 0 elements, but numpy's reshape refuses the dimension."""
    rec = record("state.pose", pose_fields(covariance=arr("<f8", [0, 2**64 - 1], b"")))
    with pytest.raises(CodecError, match="bad shape"):
        decode(rec)


@pytest.mark.parametrize("cov", [
    arr("<f8", [9]), arr("<f8", [0]), arr("<f8", [1, 1, 3, 3]), arr("|u1", [3, 3]),
    arr("|b1", [3, 3]), arr("<i8", [3, 3]), arr("<f8", [3, 3], np.full(9, np.nan).tobytes()),
    arr("<f8", [3, 3], (-np.eye(3)).tobytes()),
    arr("<f8", [3, 3], (np.eye(3) + np.diag([0.5, 0.0], 1)).tobytes()),  # not symmetric
    arr("<f4", [3, 3], np.diag(np.full(3, np.inf, dtype="<f4")).tobytes()),  # infinite
])
def test_pose_covariance_must_be_a_3x3_float_covariance(cov):
    with pytest.raises(CodecError, match="covariance"):
        decode(record("state.pose", pose_fields(covariance=cov)))


@pytest.mark.parametrize("topic, fields, why", [
    ("control.setpoint", {"yaw_rad": math.inf}, "yaw_rad"),
    ("control.setpoint", {"yaw_rad": math.nan}, "yaw_rad"),
    ("control.setpoint", {"height_m": -1.0}, "height_m"),
    ("control.setpoint", {"height_m": 1e6}, "height_m"),
    ("state.pose", pose_fields(x_m=math.nan), "x_m"),
    ("state.pose", pose_fields(yaw_rad=-math.inf), "yaw_rad"),
    ("state.pose", pose_fields(n_particles=-3), "n_particles"),
])
def test_non_finite_or_absurd_fields_are_refused(topic, fields, why):
    with pytest.raises(CodecError, match=why):
        decode(record(topic, fields))


@pytest.mark.parametrize("stamp", [math.nan, math.inf, -math.inf])
def test_stamp_must_be_finite(stamp):
    with pytest.raises(CodecError, match="stamp"):
        decode(record("control.setpoint", {"height_m": 1.0}, stamp=stamp))


def test_seq_must_be_non_negative():
    with pytest.raises(CodecError, match="seq"):
        decode(record("control.setpoint", {"height_m": 1.0}, seq=-1))


class _Harness:
    def __init__(self) -> None:
        self.clock = ManualClock(start=50.0)
        self.bus = Bus(TOPICS)
        self.inbound = Inbound(LinkConfig(), KEY, port=0)
        self.ctx = Context(name="inbound", bus=self.bus, clock=self.clock,
                           log=get_logger("inbound"))
        self.seq = 0

    def send(self, rec: bytes) -> None:
        self.seq += 1
        self.inbound.handle(self.ctx, seal(KEY, "g", self.seq, 50.0, rec), ("x", 1))


def test_ground_pose_source_is_set_and_a_bad_one_refused():
    h = _Harness()
    h.send(record("state.pose", pose_fields(source="onboard")))
    assert h.bus.latest("state.pose").value.source == "ground"
    h.send(record("state.pose", pose_fields(source=7)))
    assert h.ctx.counters["accepted"] == 1 and h.ctx.counters["rejected_bad_record"] == 1


def test_authentic_inf_setpoint_never_reaches_the_bus():
    h = _Harness()
    h.send(record("control.setpoint", {"yaw_rad": math.inf}))
    h.send(record("state.pose", pose_fields(covariance=arr("<f8", [0, 2**64 - 1], b""))))
    assert h.ctx.counters["rejected_bad_record"] == 2 and "accepted" not in h.ctx.counters
    assert h.bus.latest("control.setpoint").value is None
    h.send(encode("control.setpoint", Setpoint(stamp=50.0, seq=1, yaw_rad=0.3)))
    assert h.ctx.counters["accepted"] == 1


# -- fuzz: mutated records through decode and Inbound.handle --------------------------------------
_scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(),
    st.text(max_size=8), st.binary(max_size=16))
_dtypes = st.sampled_from(["<f8", "<f4", ">f8", "|u1", "|b1", "<i4", "<i8", "<c16", "|O", "<U3",
                           "|V8", "x", "<f2"])
_shapes = st.lists(st.one_of(st.integers(0, 4), st.sampled_from([2**64 - 1, 2**31, 1 << 20])),
                   max_size=5)
_arrays = st.builds(lambda d, s, b: {"dtype": d, "shape": s, "data": b}, _dtypes, _shapes,
                    st.one_of(st.binary(max_size=80), st.just(bytes(72))))
_values = st.one_of(_scalars, _arrays, st.lists(_scalars, max_size=4),
                    st.dictionaries(st.text(max_size=4), _scalars, max_size=3))


@settings(max_examples=150, deadline=None)
@given(topic=st.sampled_from(["state.pose", "control.setpoint"]), data=st.data())
def test_fuzzed_inbound_records_are_checked_or_counted(topic, data):
    base = pose_fields() if topic == "state.pose" else {"height_m": 1.0, "yaw_rad": 0.0}
    fields = dict(base)
    for name in data.draw(st.lists(st.sampled_from([*sorted(base), "bogus"]), max_size=3)):
        fields[name] = data.draw(_values)
    stamp = data.draw(st.one_of(st.just(50.0), _scalars))
    h = _Harness()
    h.send(record(topic, fields, stamp=stamp))  # never raises
    c = h.ctx.counters
    assert c["received"] == 1 and c.get("accepted", 0) + c.get("rejected", 0) == 1
    got = h.bus.latest(topic).value
    if got is None:
        return
    assert math.isfinite(got.stamp)
    if isinstance(got, Pose):
        assert got.covariance.shape == (3, 3) and got.covariance.dtype.kind == "f"
        assert np.all(np.isfinite(got.covariance))
        assert all(math.isfinite(v) for v in (got.x_m, got.y_m, got.yaw_rad))
        assert got.source == "ground"
    else:
        assert all(v is None or math.isfinite(v) for v in (got.height_m, got.yaw_rad))


@settings(max_examples=150, deadline=None)
@given(topic=st.sampled_from(sorted(TOPICS)), fields=st.dictionaries(
    st.text(max_size=12), _values, max_size=6))
def test_any_record_map_raises_only_codec_error(topic, fields):
    with contextlib.suppress(CodecError):
        got, msg = decode(record(topic, fields))
        assert type(msg) is TOPICS[got]


@settings(max_examples=100, deadline=None)
@given(data=st.binary(max_size=200))
def test_inbound_garbage_records_never_raise(data):
    h = _Harness()
    h.send(data)
    assert h.ctx.counters.get("rejected_bad_record", 0) + h.ctx.counters.get("accepted", 0) == 1
