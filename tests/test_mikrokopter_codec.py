"""MikroKopter codec: golden frames from the protocol document, round-trips, corruption."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadd.drivers import mkproto as mk

# Every frame below is copied from shared/protocols/mikrokopter.md §7 / §9 (the document's
# frames were checked against two real captures); payloads are the document's hex bytes.
# (frame, addr, cmd, payload bytes — the document's payload, before padding)
GOLDEN = [
    (b"#av@w\r", "a", "v", b""),
    (b"#bv@x\r", "b", "v", b""),
    (b"#bV=AUG==I=========PZ\r", "b", "V", bytes.fromhex("00460A00030000000000")),
    (b"#bb====?li@o===>mA=R{\r", "b", "b", bytes.fromhex("0000000AFB03C800000701")),
    (b"#ab====?li@o===>mA=Rz\r", "a", "b", bytes.fromhex("0000000AFB03C800000701")),
    (b"#bB>m==Di\r", "b", "B", bytes.fromhex("07")),
    (b"#bb================Ot\r", "b", "b", bytes(11)),
    (b"#bd>M==Dk\r", "b", "d", bytes.fromhex("05")),
    (b"#ad>M==Dj\r", "a", "d", bytes.fromhex("05")),
    (b"#aa====DV\r", "a", "a", bytes.fromhex("00")),
    (b"#bA=ABkVsnbPcb`Wo=]E?=]E?==^x\r", "b", "A", b"\x00AngleNick       "),
    (b"#bg@i\r", "b", "g", b""),
    (b"#bp@r\r", "b", "p", b""),
    (b"#cu====Dl\r", "c", "u", bytes.fromhex("00")),
    (b"#cV=>]H==A=========PY\r", "c", "V", bytes.fromhex("00180B00010000000000")),
    (b"#bb?li@V=Y>====NV\r", "b", "b", bytes.fromhex("0AFB0364070100")),
]

GOLDEN_DEBUG = (b"#bD==>x=JL|========{]========>p=Hu============================================"
                b"=============Yj\r")


def _payload_ok(data: bytes, payload: bytes) -> bool:
    pad = data[len(payload):]
    return data[:len(payload)] == payload and len(pad) <= 2 and not any(pad)


@pytest.mark.parametrize(("frame", "addr", "cmd", "payload"), GOLDEN)
def test_golden_frame_decodes_and_encodes(frame, addr, cmd, payload):
    f = mk.parse_frame(frame)
    assert (f.addr, f.cmd) == (addr, cmd)
    assert _payload_ok(f.data, payload)
    assert mk.build_frame(addr, cmd, payload) == frame


def test_golden_frames_whole_and_byte_by_byte():
    stream = b"".join(g[0] for g in GOLDEN) + GOLDEN_DEBUG
    whole = mk.FrameParser().feed(stream)
    p = mk.FrameParser()
    single = [f for i in range(len(stream)) for f in p.feed(stream[i:i + 1])]
    assert whole == single
    assert [(f.addr, f.cmd) for f in whole] == [(g[1], g[2]) for g in GOLDEN] + [("b", "D")]
    assert p.frames == len(GOLDEN) + 1
    assert p.checksum_errors == p.resyncs == p.malformed == 0


def test_golden_payload_structs():
    v = mk.Version.unpack(mk.parse_frame(GOLDEN[2][0]).data)
    assert (v.sw_major, v.sw_minor, v.proto_major, v.proto_minor, v.sw_patch) == (0, 70, 10, 0, 3)
    assert v.text == "0.70d"
    assert mk.Version.unpack(mk.parse_frame(GOLDEN[14][0]).data).text == "0.24b"
    ec = mk.ExternControl.unpack(mk.parse_frame(GOLDEN[3][0]).data)
    assert (ec.nick, ec.roll, ec.gier, ec.gas, ec.hight, ec.frame, ec.config) == (
        10, -5, 3, 200, 0, 7, 1)
    assert mk.build_frame("b", "b", mk.ExternControl(nick=10, roll=-5, gier=3, gas=200,
                                                     frame=7, config=1).pack()) == GOLDEN[3][0]
    assert mk.build_frame("b", "b", mk.ExternControl().pack()) == GOLDEN[6][0]
    assert mk.decode_confirm(mk.parse_frame(GOLDEN[5][0]).data) == 7
    lab = mk.DebugLabel.unpack(mk.parse_frame(GOLDEN[10][0]).data)
    assert (lab.index, lab.text) == (0, "AngleNick")
    assert mk.build_frame("b", "A", mk.DebugLabel(0, "AngleNick").pack()) == GOLDEN[10][0]
    new = mk.ExternControl210.unpack(mk.parse_frame(GOLDEN[15][0]).data)
    assert (new.nick, new.roll, new.gier, new.gas, new.frame, new.config) == (10, -5, 3, 100, 7, 1)
    assert mk.build_frame("b", "b", mk.ExternControl210(
        nick=10, roll=-5, gier=3, gas=100, frame=7, config=1).pack()) == GOLDEN[15][0]


def test_golden_debug_frame():
    assert len(GOLDEN_DEBUG) == 94
    f = mk.parse_frame(GOLDEN_DEBUG)
    d = mk.DebugData.unpack(f.data)
    assert d.status == (0, 0)
    expect = [0] * 32
    expect[0], expect[1], expect[5], expect[9], expect[10] = 123, -45, 250, 115, 190
    assert list(d.analog) == expect
    assert mk.build_frame("b", "D", d.pack()) == GOLDEN_DEBUG


def test_crc_example_from_spec():
    # §4: '#av' sums to 250 → '@' (0x3D+3), 'w' (0x3D+58)
    assert sum(b"#av") == 250
    assert mk.crc(b"#av") == b"@w"


def test_rc_channels_decode_floor_half():
    ch = tuple(range(-17, 18))  # 35 entries as V2.00a sends
    f = mk.parse_frame(mk.build_frame("b", "P", mk.encode_rc_channels(ch)))
    assert len(f.data) == 72  # 70 bytes + 2 padding (§6.3)
    got = mk.decode_rc_channels(f.data)
    assert got[:35] == ch and got[35:] == (0,)


@pytest.mark.parametrize("bad", [
    b"", b"#", b"#av@", b"bv@x\r", b"#Av@w\r", b"#a1@w\r", b"#bb===?li@o===>mA=R{\r",
    b"#bb====?li@o===>mA=R\x7f\r", b"#bb====?l\x01@o===>mA=R{\r",
])
def test_parse_frame_rejects_malformed(bad):
    with pytest.raises(mk.ProtocolError):
        mk.parse_frame(bad)


def test_parse_frame_checksum_error_is_distinct():
    with pytest.raises(mk.ChecksumError):
        mk.parse_frame(b"#av@x\r")


def test_build_frame_refuses_bad_input():
    with pytest.raises(mk.ProtocolError):
        mk.build_frame("B", "v")
    with pytest.raises(mk.ProtocolError):
        mk.build_frame("b", "1")
    with pytest.raises(mk.ProtocolError):
        mk.build_frame("b", "P", bytes(120))  # 160 chars of data: over the FC's buffer
    with pytest.raises(mk.ProtocolError):
        mk.ExternControl(nick=200).pack()
    with pytest.raises(mk.ProtocolError):
        mk.ExternControl210(gas=200).pack()


def test_parser_buffer_is_capped_and_recovers():
    p = mk.FrameParser()
    junk = b"#b" + b"=" * 10_000  # a frame that never ends
    for i in range(0, len(junk), 97):
        assert p.feed(junk[i:i + 97]) == []
        assert len(p._buf) <= mk.MAX_FRAME_LEN
    assert p.overflows >= 1
    out = p.feed(b"\r" + GOLDEN[0][0])
    assert [(f.addr, f.cmd) for f in out] == [("a", "v")]
    assert p.resyncs == 1


def test_parser_counts_truncation_garbage_and_checksum_exactly():
    good = GOLDEN[3][0]
    bad_crc = good[:-2] + b"|\r"
    stream = (good + good[:9] + good + b"\x00\r\x7fxyz" + good + bad_crc + good)
    p = mk.FrameParser()
    out = p.feed(stream)
    assert len(out) == 4
    assert (p.frames, p.checksum_errors, p.resyncs) == (4, 1, 2)


# -- hypothesis -----------------------------------------------------------------------------------
addrs = st.sampled_from("abcdf")
cmds = st.sampled_from("vVbBdDaAgGpPcC")
payloads = st.binary(max_size=60)


@given(st.binary(max_size=200))
def test_base64_round_trip(data):
    coded = mk.encode64(data)
    assert len(coded) == 4 * -(-len(data) // 3)
    assert all(mk.CHAR_MIN <= c <= mk.CHAR_MAX for c in coded)
    assert _payload_ok(mk.decode64(coded), data)


@given(addrs, cmds, payloads)
def test_frame_round_trip(addr, cmd, payload):
    frame = mk.build_frame(addr, cmd, payload)
    assert frame.count(b"#") == 1 and frame.count(b"\r") == 1
    f = mk.parse_frame(frame)
    assert (f.addr, f.cmd) == (addr, cmd) and _payload_ok(f.data, payload)


@given(addrs, cmds, st.binary(max_size=140))
def test_frame_encoder_gives_build_frames_bytes(addr, cmd, payload):
    encode = mk.FrameEncoder(addr, cmd)
    try:
        want = mk.build_frame(addr, cmd, payload)
    except mk.ProtocolError:  # too long for the FC's buffers: refused the same way
        with pytest.raises(mk.ProtocolError, match="exceeds"):
            encode(payload)
        return
    assert encode(payload) == want


def test_frame_encoder_refuses_bad_address_or_command():
    for addr, cmd in (("B", "b"), ("b", "1"), ("bb", "b"), ("b", "")):
        with pytest.raises(mk.ProtocolError):
            mk.FrameEncoder(addr, cmd)


@given(st.lists(st.tuples(addrs, cmds, payloads), min_size=1, max_size=8),
       st.lists(st.integers(min_value=0, max_value=2000), max_size=10))
def test_random_split_points(frames, cuts):
    stream = b"".join(mk.build_frame(*f) for f in frames)
    cuts = sorted({c % (len(stream) + 1) for c in cuts})
    p = mk.FrameParser()
    out = []
    for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True):
        out += p.feed(stream[a:b])
    assert [(f.addr, f.cmd) for f in out] == [(a, c) for a, c, _ in frames]
    assert all(_payload_ok(f.data, pl) for f, (_, _, pl) in zip(out, frames, strict=True))


@given(st.integers(-128, 127), st.integers(-128, 127), st.integers(-128, 127),
       st.integers(0, 255), st.integers(-128, 127), st.integers(0, 255), st.integers(0, 255))
def test_extern_control_round_trip(nick, roll, gier, gas, hight, frame, config):
    ec = mk.ExternControl(nick=nick, roll=roll, gier=gier, gas=gas, hight=hight, frame=frame,
                          config=config)
    assert mk.ExternControl.unpack(mk.parse_frame(mk.build_frame("b", "b", ec.pack())).data) == ec
    new = mk.ExternControl210(nick=nick, roll=roll, gier=gier, gas=hight, frame=frame,
                              config=config)
    assert mk.ExternControl210.unpack(
        mk.parse_frame(mk.build_frame("b", "b", new.pack())).data) == new


@given(st.integers(-128, 127), st.integers(-128, 127), st.integers(-128, 127),
       st.integers(-128, 255), st.integers(0, 255), st.integers(0, 255))
def test_pack_extern_is_the_structs_pack(nick, roll, gier, gas, frame, config):
    if gas >= 0:
        assert mk.pack_extern(nick, roll, gier, gas, frame, config) == mk.ExternControl(
            nick=nick, roll=roll, gier=gier, gas=gas, frame=frame, config=config).pack()
    if gas <= 127:
        assert mk.pack_extern(nick, roll, gier, gas, frame, config, "2.10a") == (
            mk.ExternControl210(nick=nick, roll=roll, gier=gier, gas=gas, frame=frame,
                                config=config).pack())


def test_pack_extern_refuses_out_of_range():
    with pytest.raises(mk.ProtocolError):
        mk.pack_extern(128, 0, 0, 0, 1, 1)
    with pytest.raises(mk.ProtocolError):
        mk.pack_extern(0, 0, 0, 200, 1, 1, "2.10a")


@given(st.lists(st.integers(-32768, 32767), min_size=32, max_size=32),
       st.integers(0, 255), st.integers(0, 255))
def test_debug_round_trip(analog, s0, s1):
    d = mk.DebugData(status=(s0, s1), analog=tuple(analog))
    assert mk.DebugData.unpack(mk.parse_frame(mk.build_frame("b", "D", d.pack())).data) == d


@settings(max_examples=300)
@given(st.binary(max_size=400))
def test_arbitrary_bytes_never_raise(data):
    with contextlib.suppress(mk.ProtocolError):
        mk.parse_frame(data)
    p = mk.FrameParser()
    p.feed(data)
    assert len(p._buf) <= mk.MAX_FRAME_LEN
    # whatever came before, the next good frame is decoded
    out = p.feed(GOLDEN[3][0])
    assert out and out[-1] == mk.parse_frame(GOLDEN[3][0])


def _counts(p: mk.FrameParser) -> tuple[int, ...]:
    return p.frames, p.checksum_errors, p.resyncs, p.malformed, p.overflows


@settings(max_examples=300)
@given(st.lists(st.one_of(st.tuples(addrs, cmds, st.binary(max_size=130)).map(
    lambda f: mk.build_frame(*f) if len(mk.encode64(f[2])) <= 150 else b"#bb" + b"=" * 170
    + b"\r"), st.binary(max_size=12), st.sampled_from([b"#", b"\r", b"#b", b"=\r#"])),
    max_size=12), st.integers(1, 40))
def test_parser_gives_the_same_whole_or_byte_by_byte(pieces, chunk):
    """A read holding whole frames (parsed from the read) and one cut anywhere (parsed from the
    buffer) give the same frames and the same counts, on any mix of frames and junk."""
    stream = b"".join(pieces)
    whole, single, chunked = mk.FrameParser(), mk.FrameParser(), mk.FrameParser()
    a = whole.feed(stream)
    b = [f for i in range(len(stream)) for f in single.feed(stream[i:i + 1])]
    c = [f for i in range(0, len(stream), chunk) for f in chunked.feed(stream[i:i + chunk])]
    assert a == b == c
    assert _counts(whole) == _counts(single) == _counts(chunked)
    assert whole._buf == single._buf == chunked._buf


# -- 10,000 random corruptions ---------------------------------------------------------------------
def _corrupt(frame: bytes, rng: np.random.Generator) -> bytes:
    """One byte flipped, deleted or inserted at a random position (always a change)."""
    pos = int(rng.integers(0, len(frame)))
    kind = int(rng.integers(0, 3))
    if kind == 0:
        b = frame[pos] ^ int(rng.integers(1, 256))
        return frame[:pos] + bytes((b,)) + frame[pos + 1:]
    if kind == 1:
        return frame[:pos] + frame[pos + 1:]
    # inside the frame: a byte before its '#' (or a second '#' right after it) is junk
    # between frames, and the intact frame after it is rightly decoded
    pos = max(pos, 2)
    return frame[:pos] + bytes((int(rng.integers(0, 256)),)) + frame[pos:]


def test_ten_thousand_corruptions():
    rng = np.random.default_rng(20260312)
    before = mk.build_frame("b", "B", b"\x01")
    after = GOLDEN_DEBUG
    bodies = [mk.build_frame(a, c, bytes(rng.integers(0, 256, n, dtype=np.uint8)))
              for a, c, n in [("b", "D", 66), ("b", "b", 11), ("b", "V", 10), ("b", "A", 17),
                              ("b", "P", 70), ("a", "v", 0), ("b", "b", 7)]]
    accepted_wrong = 0
    for i in range(10_000):
        victim = bodies[i % len(bodies)]
        bad = _corrupt(victim, rng)
        stream = before + bad + after
        p = mk.FrameParser()
        out: list[mk.Frame] = []
        cut = np.sort(rng.integers(0, len(stream) + 1, 3))
        for a, b in zip([0, *cut], [*cut, len(stream)], strict=True):
            out += p.feed(stream[a:b])
        if len(out) != 2:
            accepted_wrong += 1
            continue
        assert out[0] == mk.parse_frame(before)
        assert out[1] == mk.parse_frame(after)
    assert accepted_wrong == 0


def _spec_decode64(chars: bytes) -> bytes:
    """§3 written out: four chars of 6 bits ('=' + value) → three bytes."""
    out = bytearray()
    for i in range(0, len(chars), 4):
        c0, c1, c2, c3 = (c - 0x3D for c in chars[i:i + 4])
        out += bytes((((c0 << 2) | (c1 >> 4)) & 0xFF, (((c1 & 0x0F) << 4) | (c2 >> 2)) & 0xFF,
                      (((c2 & 0x03) << 6) | c3) & 0xFF))
    return bytes(out)


def test_base64_variant_matches_the_spec_arithmetic():
    import random

    from quadd.drivers.mkproto.framing import ProtocolError, decode64, encode64

    rng = random.Random(7)
    for n in range(0, 100):
        payload = bytes(rng.randrange(256) for _ in range(n))
        chars = encode64(payload)
        assert len(chars) == 4 * -(-n // 3) and all(0x3D <= c <= 0x7C for c in chars)
        assert _spec_decode64(chars) == decode64(chars)
        assert decode64(chars)[:n] == payload and not any(decode64(chars)[n:])
    every = bytes(range(0x3D, 0x7D))  # each of the 64 chars
    assert decode64(every) == _spec_decode64(every)
    for bad in (0x3C, 0x7D, 0x23, 0x0D, 0xFF):
        with pytest.raises(ProtocolError, match="out of range at 4"):
            decode64(b"====" + bytes((0x3D, bad, 0x3D, 0x3D)))
