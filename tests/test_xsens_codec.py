"""The Xbus codec against the spec's verified frames, round-trips and random corruption."""

from __future__ import annotations

import itertools
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadd.drivers import xbus
from quadd.drivers.xbus import (
    DEVICE_MIDS,
    MID,
    Configuration,
    Frame,
    MtData,
    MtLayout,
    XbusError,
    XbusParser,
    decode_configuration,
    decode_mtdata,
    encode_configuration,
    encode_frame,
    encode_mtdata,
)

# Verified frames, copied by hand from protocols/xsens-mt.md §8: (hex, MID, data hex).
GOLDEN = [
    ("FA FF 30 00 D1", 0x30, ""),                      # GoToConfig
    ("FA FF 31 00 D0", 0x31, ""),                      # GoToConfigAck
    ("FA FF 10 00 F1", 0x10, ""),                      # GoToMeasurement
    ("FA FF 11 00 F0", 0x11, ""),                      # GoToMeasurementAck
    ("FA FF 3E 00 C3", 0x3E, ""),                      # WakeUp
    ("FA FF 3F 00 C2", 0x3F, ""),                      # WakeUpAck
    ("FA FF 40 00 C1", 0x40, ""),                      # Reset
    ("FA FF 41 00 C0", 0x41, ""),                      # ResetAck
    ("FA FF 00 00 01", 0x00, ""),                      # ReqDID
    ("FA FF 01 04 00 50 03 22 87", 0x01, "00 50 03 22"),  # DeviceID 0x00500322
    ("FA FF 1C 00 E5", 0x1C, ""),                      # ReqProductCode
    ("FA FF 12 00 EF", 0x12, ""),                      # ReqFWRev
    ("FA FF 13 03 02 05 00 E4", 0x13, "02 05 00"),     # FirmwareRev 2.5.0
    ("FA FF 0C 00 F5", 0x0C, ""),                      # ReqConfiguration
    ("FA FF D0 00 31", 0xD0, ""),                      # ReqOutputMode
    ("FA FF D1 00 30", 0xD1, ""),                      # SetOutputModeAck
    ("FA FF D0 02 00 06 29", 0xD0, "00 06"),           # SetOutputMode 0x0006
    ("FA FF D2 04 00 00 00 05 26", 0xD2, "00 00 00 05"),  # SetOutputSettings 0x05
    ("FA FF D3 00 2E", 0xD3, ""),                      # SetOutputSettingsAck
    ("FA FF 04 02 04 80 77", 0x04, "04 80"),           # SetPeriod 1152
    ("FA FF 05 00 FC", 0x05, ""),                      # SetPeriodAck
    ("FA FF 04 00 FD", 0x04, ""),                      # ReqPeriod
    ("FA FF 05 02 04 80 76", 0x05, "04 80"),           # ReqPeriodAck 1152
    ("FA FF 18 01 02 E6", 0x18, "02"),                 # SetBaudrate 115200
    ("FA FF 18 00 E9", 0x18, ""),                      # ReqBaudrate
    ("FA FF 34 00 CD", 0x34, ""),                      # ReqData
    ("FA FF 42 01 04 BA", 0x42, "04"),                 # Error 0x04
]

# §8 MTData, mode 0x0006, settings 0x05, 55 bytes.
GOLDEN_MTDATA = bytes.fromhex(
    "FA FF 32 32"
    "3D CC CC CD BE 4C CC CD 41 1C F5 C3"
    "3C 23 D7 0A 3C A3 D7 0A BC F5 C2 8F"
    "3F 00 00 00 3D CC CC CD BF 4C CC CD"
    "3F C0 00 00 C0 10 00 00 42 B4 00 00"
    "12 34"
    "B1"
)
GOLDEN_VALUES = dict(acc=(0.1, -0.2, 9.81), gyr=(0.01, 0.02, -0.03), mag=(0.5, 0.1, -0.8),
                     euler_deg=(1.5, -2.25, 90.0), sample_counter=0x1234)


def f32(x: float) -> float:
    return struct.unpack(">f", struct.pack(">f", x))[0]


def f32t(xs) -> tuple[float, ...]:
    return tuple(f32(x) for x in xs)


@pytest.mark.parametrize(("hexframe", "mid", "data"), GOLDEN)
def test_golden_frames_decode_whole_and_bytewise_and_encode(hexframe, mid, data):
    raw = bytes.fromhex(hexframe)
    want = Frame(0xFF, mid, bytes.fromhex(data))
    assert XbusParser().feed(raw) == [want]
    p = XbusParser()
    got = [f for b in raw for f in p.feed(bytes((b,)))]
    assert got == [want]
    assert p.buffered == 0 and p.checksum_errors == 0 and p.resyncs == 0
    assert encode_frame(mid, bytes.fromhex(data)) == raw


def test_golden_error_frame_names_the_code():
    (frame,) = XbusParser().feed(bytes.fromhex("FA FF 42 01 04 BA"))
    assert xbus.error_message(frame.data) == (4, "message invalid or not implemented")
    assert xbus.error_message(b"\x77")[1] == "unknown error 0x77"
    assert xbus.error_message(b"")[0] == -1


def test_golden_builders_match_spec():
    assert xbus.period_ticks(100.0) == 1152
    assert xbus.period_ticks(50.0) == 2304 and xbus.period_ticks(120.0) == 960
    assert xbus.set_period(1152) == bytes.fromhex("FA FF 04 02 04 80 77")
    assert xbus.set_output_mode(0x0006) == bytes.fromhex("FA FF D0 02 00 06 29")
    assert xbus.set_output_settings(0x05) == bytes.fromhex("FA FF D2 04 00 00 00 05 26")
    with pytest.raises(XbusError):
        xbus.period_ticks(0.0)
    with pytest.raises(XbusError):
        xbus.period_ticks(1.0)  # 115200 does not fit a u16


def test_golden_mtdata_decodes_whole_and_bytewise():
    layout = MtLayout(0x0006, 0x00000005)
    assert layout.length == 50
    p = XbusParser()
    frames = [f for b in GOLDEN_MTDATA for f in p.feed(bytes((b,)))]
    assert len(frames) == 1 and frames[0].mid == MID.MTDATA
    assert XbusParser().feed(GOLDEN_MTDATA) == frames
    d = decode_mtdata(layout, frames[0].data)
    assert d.acc == f32t(GOLDEN_VALUES["acc"])
    assert d.gyr == f32t(GOLDEN_VALUES["gyr"])
    assert d.mag == f32t(GOLDEN_VALUES["mag"])
    assert d.euler_deg == (1.5, -2.25, 90.0)
    assert d.sample_counter == 0x1234
    assert d.quaternion is None and d.temperature_c is None


def test_golden_mtdata_encodes_exactly():
    layout = MtLayout(0x0006, 0x00000005)
    payload = encode_mtdata(layout, MtData(**GOLDEN_VALUES))
    assert encode_frame(MID.MTDATA, payload) == GOLDEN_MTDATA


def test_spec_layout_lengths():
    assert MtLayout(0x0837, 0x05).length == 79  # §8 MTi-G full set
    assert MtLayout(0x0004, 0x01).length == 18  # default: quaternion + counter
    assert MtLayout(0x0006, 0x09).length == 36 + 36 + 2  # rotation matrix
    assert MtLayout(0x0006, 0x75).length == 12 + 2  # acc/gyr/mag omitted
    assert MtLayout(0x4000, 0x00).length == 20
    assert MtLayout(0x1000, 0x02).length == 44 + 12
    assert MtLayout(0x0008, 0x400).length == 2


@pytest.mark.parametrize(("mode", "settings"), [
    (0x0006, 0x0100),      # fixed 12.20
    (0x0006, 0x0300),      # double
    (0x4002, 0x0000),      # raw inertial with calibrated
    (0x0004, 0x000C),      # reserved orientation code
    (0x0004, 0x0003),      # reserved timestamp code
    (0x10000, 0),          # not a u16
])
def test_layout_refuses_unsupported(mode, settings):
    with pytest.raises(XbusError):
        MtLayout(mode, settings)


def test_extended_length_header_from_spec():
    data = bytes(range(256)) + bytes(44)
    raw = encode_frame(MID.MTDATA, data)
    assert raw[:6] == bytes.fromhex("FA FF 32 FF 01 2C") and len(raw) == 307
    assert sum(raw[1:]) & 0xFF == 0
    p = XbusParser()
    assert [f for b in raw for f in p.feed(bytes((b,)))] == [Frame(0xFF, 0x32, data)]


def test_encode_refuses_bad_input():
    with pytest.raises(XbusError):
        encode_frame(0x32, bytes(xbus.MAX_DATA_LEN + 1))
    with pytest.raises(XbusError):
        encode_frame(0x100)
    layout = MtLayout(0x0006, 0x05)
    with pytest.raises(XbusError):
        encode_mtdata(layout, MtData(acc=(0.0, 0.0, 0.0)))
    with pytest.raises(XbusError):
        encode_mtdata(layout, MtData(**{**GOLDEN_VALUES, "sample_counter": 70000}))
    with pytest.raises(XbusError):
        encode_mtdata(layout, MtData(**{**GOLDEN_VALUES, "acc": (1.0, 2.0)}))
    with pytest.raises(XbusError):
        decode_mtdata(layout, bytes(49))


def test_configuration_round_trip():
    c = Configuration(master_id=0x00500322, period=1152, skip_factor=0, device_id=0x00500322,
                      data_length=50, mode=6, settings=5)
    raw = encode_configuration(c)
    assert len(raw) == 118
    assert raw[102:104] == b"\x00\x32" and raw[104:106] == b"\x00\x06"  # §7 offsets
    assert raw[106:110] == b"\x00\x00\x00\x05" and raw[4:6] == b"\x04\x80"
    assert decode_configuration(raw) == c
    with pytest.raises(XbusError):
        decode_configuration(raw[:-1])


# -- property tests ----------------------------------------------------------------------------
@settings(max_examples=300, deadline=None)
@given(frames=st.lists(st.tuples(st.integers(0, 255), st.binary(max_size=600)), max_size=6),
       cuts=st.lists(st.integers(0, 4000), max_size=10))
def test_round_trip_any_split(frames, cuts):
    stream = b"".join(encode_frame(m, d) for m, d in frames)
    bounds = sorted({0, len(stream), *(c for c in cuts if c < len(stream))})
    p = XbusParser()
    got = [f for a, b in itertools.pairwise(bounds) for f in p.feed(stream[a:b])]
    assert got == [Frame(0xFF, m, d) for m, d in frames]
    assert p.buffered == 0 and p.checksum_errors == 0


LAYOUTS = [(0x0006, 0x05), (0x0006, 0x01), (0x0837, 0x05), (0x0004, 0x09), (0x003F, 0x02),
           (0x4000, 0x01), (0x1800, 0x01), (0x000E, 0x75)]
_f32 = st.floats(width=32, allow_nan=False)


def _sample_for(layout: MtLayout, draw) -> MtData:
    kw = {}
    for name, _, count in layout.slices:
        if name in ("temperature_c",):
            kw[name] = draw(_f32)
        elif name == "status":
            kw[name] = draw(st.integers(0, 255))
        elif name == "sample_counter":
            kw[name] = draw(st.integers(0, 0xFFFF))
        elif name == "utc":
            kw[name] = (draw(st.integers(0, 2**32 - 1)), draw(st.integers(0, 0xFFFF)),
                        *draw(st.lists(st.integers(0, 255), min_size=6, max_size=6)))
        elif name == "raw_gps":
            fmt = ">HBI6i3IB"
            kw[name] = struct.unpack(fmt, draw(st.binary(min_size=44, max_size=44)))
        elif name in ("raw_inertial", "analog"):
            kw[name] = tuple(draw(st.lists(st.integers(0, 0xFFFF), min_size=count,
                                           max_size=count)))
        else:
            kw[name] = tuple(draw(st.lists(_f32, min_size=count, max_size=count)))
    return MtData(**kw)


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_mtdata_round_trip(data):
    layout = MtLayout(*data.draw(st.sampled_from(LAYOUTS)))
    sample = _sample_for(layout, data.draw)
    payload = encode_mtdata(layout, sample)
    assert len(payload) == layout.length
    (frame,) = XbusParser().feed(encode_frame(MID.MTDATA, payload))
    assert decode_mtdata(layout, frame.data) == sample


# -- random corruption -------------------------------------------------------------------------
LAYOUT = MtLayout(0x0006, 0x05)


def _random_frame(rng: np.random.Generator, counter: int) -> bytes:
    v = rng.normal(0.0, 3.0, 12)
    sample = MtData(acc=tuple(v[0:3]), gyr=tuple(v[3:6]), mag=tuple(v[6:9]),
                    euler_deg=tuple(v[9:12] * 30), sample_counter=counter & 0xFFFF)
    return encode_frame(MID.MTDATA, encode_mtdata(LAYOUT, sample))


def _driver_parser() -> XbusParser:
    # what the driver uses once measuring: device MIDs, short frames, MTData length pinned
    return XbusParser(mids=DEVICE_MIDS, max_data_len=512, lengths={MID.MTDATA: LAYOUT.length})


def _feed_split(p: XbusParser, stream: bytes, rng: np.random.Generator) -> list[Frame]:
    cuts = np.sort(rng.integers(0, len(stream) + 1, rng.integers(0, 6)))
    bounds = [0, *cuts.tolist(), len(stream)]
    return [f for a, b in itertools.pairwise(bounds) for f in p.feed(stream[a:b])]


#: Most bytes the driver parser holds: a pinned MTData candidate while a frame starting in it
#: (up to 512 data bytes, the parser's limit) may still prove it a splice.
HOLD_CAP = LAYOUT.length + 5 + 512 + 7


def _check_stream(p: XbusParser, rng: np.random.Generator, got: list[bytes],
                  want: list[bytes], per_input: int) -> None:
    """``got`` + what 12 more good frames release is ``want`` in order, nothing else."""
    n = len(want)
    tail = [_random_frame(rng, i) for i in range(12)]  # > HOLD_CAP bytes: decides any hold
    got += [f.data for f in p.feed(b"".join(tail))]
    want += [f[4:-1] for f in tail]
    bad = next((i for i, (g, w) in enumerate(zip(got, want, strict=False)) if g != w), None)
    assert bad is None, f"input {bad // per_input}: frame {bad % per_input} differs"
    assert n <= len(got) <= len(want) and p.frames == len(got)


def test_single_byte_corruption_is_never_accepted():
    """10,000 inputs: good A, B with one byte replaced, good C — exactly A and C come out.

    The additive checksum detects every single-byte change of BID/MID/DATA/CS; a changed LEN
    or BID is refused by the header check; a changed preamble leaves no candidate. The inputs
    are one continuous stream (a frame may be held until the next bytes arrive).
    """
    rng = np.random.default_rng(1)
    p = _driver_parser()
    got: list[bytes] = []
    want: list[bytes] = []
    for k in range(10_000):
        a, b, c = (_random_frame(rng, 3 * k + i) for i in range(3))
        pos = int(rng.integers(0, len(b)))
        bad = bytearray(b)
        bad[pos] = (bad[pos] + int(rng.integers(1, 256))) & 0xFF
        got += [f.data for f in _feed_split(p, a + bytes(bad) + c, rng)]
        want += [a[4:-1], c[4:-1]]
        assert p.buffered <= HOLD_CAP
    _check_stream(p, rng, got, want, 2)
    assert p.resyncs == 10_000
    assert p.spliced == 0


@pytest.mark.parametrize("seed", [2, 5, 11])
def test_truncation_and_garbage_cost_only_their_frame(seed):
    """10,000 inputs: good A, B truncated or replaced by garbage, good C, D: A, C, D come out.

    Truncation keeps B's real header, so only the 8-bit checksum guards the candidate made of
    B's prefix and C's first bytes: it passes 1 time in 256. The splice rule drops it because
    C, complete and valid, starts inside it and ends beyond it; then C is decoded. No fake
    frame is accepted and no good frame is lost (the inputs are one continuous stream).
    """
    rng = np.random.default_rng(seed)
    p = _driver_parser()
    got: list[bytes] = []
    want: list[bytes] = []
    for k in range(10_000):
        a, b, c, d = (_random_frame(rng, 4 * k + i) for i in range(4))
        if k % 2:
            bad = b[: int(rng.integers(1, len(b)))]
        else:
            bad = rng.integers(0, 256, int(rng.integers(1, 80)), dtype=np.uint8).tobytes()
        got += [f.data for f in _feed_split(p, a + bad + c + d, rng)]
        want += [a[4:-1], c[4:-1], d[4:-1]]
        assert p.buffered <= HOLD_CAP
    _check_stream(p, rng, got, want, 3)
    # ≈ 5000/256 splices passed the checksum: the rule was exercised, not just idle
    assert p.spliced >= 5


def _splice_case(rng: np.random.Generator) -> tuple[bytes, bytes, bytes, bytes]:
    """(B's truncated prefix, C, D, B) whose splice B[:t] + C[:len(B)-t] passes the checksum."""
    while True:
        b, c, d = (_random_frame(rng, i) for i in range(3))
        for t in range(5, len(b) - 4):
            if not sum(b[1:t] + c[:len(b) - t]) & 0xFF:
                return b[:t], c, d, b


def test_splice_is_dropped_whole_and_bytewise():
    cut, c, d, _ = _splice_case(np.random.default_rng(7))
    stream = GOLDEN_MTDATA + cut + c + d
    want = [GOLDEN_MTDATA[4:-1], c[4:-1], d[4:-1]]
    p = _driver_parser()
    assert [f.data for f in p.feed(stream)] == want
    q = _driver_parser()
    assert [f.data for b in stream for f in q.feed(bytes((b,)))] == want
    for r in (p, q):
        assert (r.spliced, r.resyncs, r.checksum_errors, r.buffered) == (1, 1, 0, 0)
    # without the pinned length (a reply MID: never held, never checked) the splice passes
    loose = XbusParser(mids=DEVICE_MIDS)
    assert [f.data for f in loose.feed(stream)][1] != c[4:-1]


def test_frame_ending_in_0xfa_is_held_for_one_byte():
    rng = np.random.default_rng(8)
    frame = next(f for f in (_random_frame(rng, k) for k in range(5000)) if f[-1] == 0xFA)
    p = _driver_parser()
    assert p.feed(frame) == [] and p.buffered == len(frame)  # could be C's preamble
    (out,) = p.feed(GOLDEN_MTDATA[:1])  # the next frame's 0xFA is no BID: decided
    assert out.data == frame[4:-1] and p.buffered == 1
    assert p.feed(GOLDEN_MTDATA[1:])[0].data == GOLDEN_MTDATA[4:-1]
    assert (p.frames, p.spliced, p.buffered) == (2, 0, 0)
    # an unpinned parser is not held
    assert XbusParser().feed(frame)[0].data == frame[4:-1]


def test_buffer_is_capped():
    rng = np.random.default_rng(3)
    p = XbusParser()
    junk = rng.integers(0, 256, 200_000, dtype=np.uint8).tobytes()
    p.feed(junk)
    assert p.buffered < 2 * xbus.MAX_FRAME_LEN
    # a header announcing the longest frame, then a megabyte without its end
    p.reset()
    p.feed(b"\xfa\xff\x32\xff\x20\x00" + bytes(1_000_000))
    assert p.buffered < 2 * xbus.MAX_FRAME_LEN
    # and the stream recovers
    assert p.feed(GOLDEN_MTDATA)[-1].data == GOLDEN_MTDATA[4:-1]


def test_parser_rejects_headers_without_waiting():
    p = _driver_parser()
    # MTData with another length, an unknown MID, another BID: refused at the header, the
    # following good frame comes out at once
    for head in (b"\xfa\xff\x32\x10", b"\xfa\xff\x77\x00", b"\xfa\x01\x32\x32",
                 b"\xfa\xff\x32\xff\x00\x10"):
        got = p.feed(head + GOLDEN_MTDATA)
        assert [f.data for f in got] == [GOLDEN_MTDATA[4:-1]]
    assert p.header_errors == 4 and p.resyncs == 4 and p.checksum_errors == 0
