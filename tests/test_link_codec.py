"""Codec: round trips of every topic, golden layout read with plain msgpack, strict rejection."""

from __future__ import annotations

import contextlib
import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadd.link.codec import CodecError, decode, encode, encode_config, unpack
from quadd.msg.control import ControlStatus, NavPath, NavSetpoint, Setpoint
from quadd.msg.fc import FcCommand, FcRc, FcStatus
from quadd.msg.health import Health
from quadd.msg.sensors import ImuSample, LaserScan
from quadd.msg.sim import SimTruth
from quadd.msg.state import (
    FloorRange,
    Height,
    Odometry,
    Particles,
    PlanarScan,
    Pose,
    Velocity,
)
from quadd.topics import TOPICS


def samples() -> dict[str, object]:
    """One message per declared topic, with every kind of field."""
    rng = np.random.default_rng(1)
    a = rng.normal(size=(3, 3))
    cov = a @ a.T  # a covariance: symmetric, non-negative diagonal
    return {
        "laser.scan": LaserScan(stamp=1.25, seq=7, ranges_m=rng.random(1081).astype(np.float32),
                                angles_rad=np.linspace(-2.1, 2.1, 1081),
                                intensity=rng.random(1081).astype(np.float32), model="UTM-30LX"),
        "imu.sample": ImuSample(stamp=1.0, seq=1, acc_mps2=(0.1, 0.2, 9.81),
                                gyro_radps=(0.0, -0.01, 0.3), mag=(1.0, 0.0, 0.0),
                                roll_rad=0.01, pitch_rad=-0.02, yaw_rad=3.1, sample_counter=65535),
        "fc.rc": FcRc(stamp=2.0, seq=3, nick=0.1, roll=-0.2, yaw=0.0, gas=0.5, autonomy=True,
                      channels=(0, 12, -120, 5)),
        "fc.status": FcStatus(stamp=2.0, seq=4, firmware="0.70d", link_ok=True,
                              analog={"AngleNick": -3, "Gas": 120}),
        "fc.command": FcCommand(stamp=2.0, seq=5, nick=0.05, active=True),
        "laser.planar": PlanarScan(stamp=3.0, seq=6, points_m=rng.random((500, 2)), scan_seq=6),
        "laser.floor": FloorRange(stamp=3.0, seq=6, distance_m=float("nan"), n_valid=0,
                                  spread_m=0.0, scan_seq=6),
        "state.height": Height(stamp=3.0, seq=9, z_m=0.8, vz_mps=-0.1, variance_m2=1e-4),
        "state.odometry": Odometry(stamp=3.0, seq=9, x_m=1.0, y_m=2.0, yaw_rad=0.3, dx_m=0.01,
                                   dy_m=0.0, dyaw_rad=0.001, covariance=cov, degenerate=False,
                                   n_points=400, iterations=7, score=0.9, scan_seq=6),
        "state.pose": Pose(stamp=3.5, seq=2, x_m=4.0, y_m=5.0, yaw_rad=-1.0, covariance=cov,
                           converged=True, n_particles=1000, source="ground"),
        "mcl.particles": Particles(stamp=3.5, seq=2, poses=rng.random((200, 3), np.float32),
                                   weights=np.full(200, 1 / 200, np.float32)),
        "control.setpoint": Setpoint(stamp=4.0, seq=0, height_m=1.0, mode="goto", goal_x_m=3.0,
                                     goal_y_m=-1.5, goal_yaw_rad=0.5),
        "nav.setpoint": NavSetpoint(stamp=4.0, seq=1, goal_x_m=3.0, goal_y_m=-1.5,
                                    state="following", x_m=1.0, y_m=0.5, vx_mps=0.3,
                                    speed_limit_mps=0.3, remaining_m=4.2),
        "nav.path": NavPath(stamp=4.0, seq=0, goal_x_m=3.0, goal_y_m=-1.5,
                            points_m=rng.random((5, 2)).astype(np.float32), length_m=5.5),
        "state.velocity": Velocity(stamp=3.0, seq=9, x_m=1.0, y_m=2.0, yaw_rad=0.3,
                                   vx_mps=0.1, vy_mps=-0.2, sigma_v_mps=0.02, valid=True,
                                   map_x_m=4.0, map_y_m=5.0, map_yaw_rad=-1.0,
                                   map_vx_mps=0.2, map_vy_mps=0.1, pose_age_s=0.15,
                                   map_converged=True),
        "control.status": ControlStatus(stamp=4.0, seq=11, period_s=0.02, lateness_s=1e-4,
                                        overruns=0, engaged=True, stale=("height",)),
        "health": Health(stamp=5.0, seq=1, components={"laser": {"restarts": 0.0, "running": 1.0}},
                         alarms=("fc.link_lost",), bus_drops={"laser.scan": 3}),
        "sim.truth": SimTruth(stamp=5.0, seq=1, x_m=1.0, y_m=2.0, z_m=0.5, roll_rad=0.0,
                              pitch_rad=0.0, yaw_rad=0.0, event="kidnap"),
    }


def same(a: object, b: object) -> bool:
    """Field-wise equality that treats arrays by value and NaN as equal to NaN."""
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            if not (isinstance(y, np.ndarray) and x.dtype == y.dtype and x.shape == y.shape
                    and x.tobytes() == y.tobytes()):
                return False
        elif isinstance(x, float) and math.isnan(x):
            if not (isinstance(y, float) and math.isnan(y)):
                return False
        elif x != y or type(x) is not type(y):
            return False
    return True


def test_every_topic_has_a_sample():
    assert set(samples()) == set(TOPICS)


@pytest.mark.parametrize("topic", sorted(TOPICS))
def test_round_trip_every_topic(topic):
    msg = samples()[topic]
    t, back = decode(encode(topic, msg))
    assert t == topic and type(back) is type(msg) and same(msg, back)


def test_layout_with_plain_msgpack():
    msg = samples()["laser.scan"]
    rec = msgpack.unpackb(encode("laser.scan", msg))
    assert set(rec) == {"v", "topic", "stamp", "seq", "fields"}
    assert (rec["v"], rec["topic"], rec["stamp"], rec["seq"]) == (1, "laser.scan", 1.25, 7)
    r = rec["fields"]["ranges_m"]
    assert r["dtype"] == "<f4" and r["shape"] == [1081]
    assert np.array_equal(np.frombuffer(r["data"], r["dtype"]).reshape(r["shape"]), msg.ranges_m)
    assert rec["fields"]["model"] == "UTM-30LX"


def test_golden_bytes_setpoint():
    # Written out by hand from the msgpack spec: fixmap(5) of fixstr keys …
    golden = (b"\x85\xa1v\x01\xa5topic\xb0control.setpoint\xa5stamp\xcb\x3f\xf8\x00\x00\x00\x00"
              b"\x00\x00\xa3seq\x02\xa6fields\x86\xa8height_m\xcb\x3f\xe0\x00\x00\x00\x00\x00\x00"
              b"\xa7yaw_rad\xc0\xa4mode\xa0\xa8goal_x_m\xc0\xa8goal_y_m\xc0\xacgoal_yaw_rad\xc0")
    msg = Setpoint(stamp=1.5, seq=2, height_m=0.5)
    assert encode("control.setpoint", msg) == golden
    assert decode(golden) == ("control.setpoint", msg)
    # a sender that knows only the height and yaw fields (fixmap(2)) is still understood
    older = golden[:golden.index(b"\x86")] + b"\x82" + golden[golden.index(b"\x86") + 1:
                                                             golden.index(b"\xa4mode")]
    assert decode(older) == ("control.setpoint", msg)


def _rec(topic: str, fields: dict, **env) -> bytes:
    obj = {"v": 1, "topic": topic, "stamp": 1.0, "seq": 0, "fields": fields, **env}
    return msgpack.packb(obj)


@pytest.mark.parametrize("data, why", [
    (b"", "not msgpack"),
    (b"\xc1", "not msgpack"),
    (msgpack.packb([1, 2]), "not a map"),
    (_rec("control.setpoint", {}, v=2), "schema version"),
    (_rec("nope", {}), "unknown topic"),
    (_rec("control.setpoint", {"height_m": "1"}), "expected a number"),
    (_rec("control.setpoint", {"bogus": 1.0}), "unknown fields"),
    (_rec("state.height", {"z_m": 1.0}), "missing fields"),
    (_rec("fc.rc", {"nick": 0, "roll": 0, "yaw": 0, "gas": 0, "autonomy": 1}), "expected bool"),
    (_rec("imu.sample", {"acc_mps2": [1, 2], "gyro_radps": [1, 2, 3], "mag": [1, 2, 3],
                         "roll_rad": 0, "pitch_rad": 0, "yaw_rad": 0}), "array of 3"),
    (_rec("mcl.particles", {"poses": {"dtype": "<f4", "shape": [2, 3], "data": b"\0" * 20},
                            "weights": {"dtype": "<f4", "shape": [2], "data": b"\0" * 8}}),
     "bytes for shape"),
    (_rec("mcl.particles", {"poses": {"dtype": "|O", "shape": [1], "data": b"\0" * 8},
                            "weights": {"dtype": "<f4", "shape": [1], "data": b"\0" * 4}}),
     "not allowed"),
    (_rec("mcl.particles", {"poses": {"dtype": "<f4", "shape": [1 << 16, 3], "data": b""},
                            "weights": {"dtype": "<f4", "shape": [0], "data": b""}}),
     "exceeds"),
    (_rec("mcl.particles", {"poses": {"dtype": "<f8", "shape": [0, 2**64 - 1], "data": b""},
                            "weights": {"dtype": "<f4", "shape": [0], "data": b""}}),
     "bad shape"),
])
def test_rejects_bad_records(data, why):
    with pytest.raises(CodecError, match=why):
        decode(data)


def test_config_record_is_not_a_message():
    data = encode_config({"link": {"peers": ["a:1"]}}, stamp=0.0)
    assert unpack(data)["fields"] == {"link": {"peers": ["a:1"]}}
    with pytest.raises(CodecError):
        decode(data)


def test_encode_refuses_wrong_type():
    with pytest.raises(CodecError):
        encode("state.pose", Setpoint(stamp=0, seq=0))
    with pytest.raises(CodecError):
        encode("no.such", Setpoint(stamp=0, seq=0))


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=400))
def test_garbage_raises_only_codec_error(data):
    """Any other exception type (or a crash) fails this test."""
    with contextlib.suppress(CodecError):
        topic, msg = decode(data)
        assert type(msg) is TOPICS[topic]


@settings(max_examples=150, deadline=None)
@given(topic=st.sampled_from(sorted(TOPICS)), pos=st.integers(0, 10**6), byte=st.integers(0, 255))
def test_corrupted_record_raises_only_codec_error(topic, pos, byte):
    data = bytearray(encode(topic, samples()[topic]))
    data[pos % len(data)] = byte
    with contextlib.suppress(CodecError):
        got, msg = decode(bytes(data))
        assert type(msg) is TOPICS[got]


@settings(max_examples=100, deadline=None)
@given(z=st.floats(allow_nan=False, allow_infinity=False),
       vz=st.floats(allow_nan=False, allow_infinity=False), seq=st.integers(0, 2**63 - 1),
       lc=st.booleans())
def test_height_round_trip_bit_exact(z, vz, seq, lc):
    msg = Height(stamp=z, seq=seq, z_m=z, vz_mps=vz, variance_m2=0.0, level_change=lc)
    assert decode(encode("state.height", msg)) == ("state.height", msg)


@pytest.mark.parametrize("topic", sorted(TOPICS))
def test_encode_is_the_plain_data_of_encode_fields(topic):
    """encode() lets msgpack walk the fields; the bytes must be those of the generic plain
    data, numpy scalars and non-str dict keys included."""
    import dataclasses

    from quadd.link.codec import encode_fields

    msg = samples()[topic]
    numpyish = {}
    for f in dataclasses.fields(msg):
        v = getattr(msg, f.name)
        if type(v) is float and f.name != "stamp":
            numpyish[f.name] = np.float32(v) if f.name.endswith("_m") else np.float64(v)
        elif type(v) is int and f.name != "seq":
            numpyish[f.name] = np.int64(v)
        elif type(v) is bool:
            numpyish[f.name] = np.bool_(v)
        elif isinstance(v, dict):
            numpyish[f.name] = {**v, 7: {1: 2.0}} if f.name == "components" else v
    for m in (msg, dataclasses.replace(msg, **numpyish)):
        plain = {"v": 1, "topic": topic, "stamp": float(m.stamp), "seq": int(m.seq),
                 "fields": encode_fields(m)}
        assert encode(topic, m) == msgpack.packb(plain, use_bin_type=True)


def test_encode_refuses_a_value_of_no_supported_type():
    import dataclasses

    msg = dataclasses.replace(samples()["control.status"], stale={"height"})
    with pytest.raises(CodecError, match="cannot encode a set"):
        encode("control.status", msg)


def test_a_kept_record_serves_the_next_encoding_of_that_message_once():
    from quadd.link import codec

    a = Height(stamp=1.0, seq=1, z_m=0.5, vz_mps=0.0, variance_m2=0.01)
    b = Height(stamp=1.0, seq=1, z_m=0.5, vz_mps=0.0, variance_m2=0.01)  # equal, not the same
    first = encode("state.height", a, keep=True)  # the telemetry's
    assert encode("state.height", b) == first and encode("state.height", b) is not first
    assert encode("state.height", a) is first  # the flight log's batch: the kept bytes
    again = encode("state.height", a)  # taken out: encoded anew
    assert again == first and again is not first
    assert id(a) not in codec._kept
    encode("state.height", b, keep=True)
    with pytest.raises(CodecError):  # another topic is checked, not served from the memo
        encode("state.odometry", b)


def test_kept_records_are_bounded_oldest_forgotten_first():
    from quadd.link import codec

    codec._kept.clear()
    msgs = [Height(stamp=float(i), seq=i, z_m=0.5, vz_mps=0.0, variance_m2=0.01)
            for i in range(codec.KEPT_MAX + 3)]
    records = [encode("state.height", m, keep=True) for m in msgs]
    assert len(codec._kept) == codec.KEPT_MAX
    assert id(msgs[0]) not in codec._kept and id(msgs[-1]) in codec._kept
    assert encode("state.height", msgs[-1]) is records[-1]
    assert encode("state.height", msgs[0]) == records[0]  # forgotten: the same bytes again
    codec._kept.clear()


def test_a_failed_encode_leaves_the_reused_packer_clean():
    good = Height(stamp=2.0, seq=3, z_m=0.4, vz_mps=0.1, variance_m2=0.02)
    expected = encode("state.height", good)
    bad = Height(stamp=2.0, seq=4, z_m=0.4, vz_mps=0.1, variance_m2=object())  # type: ignore[arg-type]
    with pytest.raises(CodecError):
        encode("state.height", bad)
    again = Height(stamp=2.0, seq=3, z_m=0.4, vz_mps=0.1, variance_m2=0.02)
    assert encode("state.height", again) == expected


_INT_EDGES = (0, 1, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**63 - 1, -1, -32,
              -33, -128, -129, -32768, -32769, -(2**31), -(2**31) - 1, -(2**63))


@pytest.mark.parametrize("v", _INT_EDGES)
def test_packed_int_len_is_msgpacks(v):
    from quadd.link.packing import packed_int_len

    assert packed_int_len(v) == len(msgpack.packb(v))


@pytest.mark.parametrize("seq", [s for s in _INT_EDGES if s >= 0])
def test_encode_splices_every_seq_width_like_msgpack(seq):
    """The record's bytes around ``seq`` (whose width varies) are msgpack's, for every topic."""
    import dataclasses

    from quadd.link.codec import encode_fields

    for topic, msg in samples().items():
        m = dataclasses.replace(msg, seq=seq)
        plain = {"v": 1, "topic": topic, "stamp": float(m.stamp), "seq": seq,
                 "fields": encode_fields(m)}
        assert encode(topic, m) == msgpack.packb(plain, use_bin_type=True), topic
