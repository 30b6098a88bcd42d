"""SCIP 2.0 codec: golden frames from scip2.md (whole and byte by byte), round trips,
random split points, and 10,000 corrupted inputs."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadd.drivers import scip2
from quadd.drivers.scip2 import (
    Geometry,
    ReplyParser,
    ScanRequest,
    ScipError,
    decode_scan,
    encode_scan,
)

# -- golden bytes, copied by hand from shared/protocols/scip2.md §2, §3, §4, §6 -----------------
GOLDEN_GD = b"GD0384038800\n00P\n0:_=6\n0?X0?Y1Dh00D0CB5\n\n"
GOLDEN_MD_ACK = b"MD0044010000003\n00P\n\n"
GOLDEN_MD_SCAN = (
    b"MD0044010000002\n99b\n4SAF>\n"
    b"0?X0?Y0?Z0?[0?\\0?]0?^0?_0?`0?a0?b0?c0?d0?e0?f0?g0?h0?i0?j0?k0?l0E\n"
    b"?m0?n0?o0@00@10@20@30@40@50@60@70@80@90@:0@;0@<0@=0@>0@?0@@0@A0@`\n"
    b"B0@C0@D0@E0@F0@G0@H0@I0@J0@K0@L0@M0@N0@O0@PW\n\n"
)
GOLDEN_MS = b"MS0384038601000\n99b\n00?Xg\nCBoo0DG\n\n"
GOLDEN_TM1 = b"TM1\n00P\nm2@0?\n\n"
GOLDEN_GD_OFF = b"GD0044072500\n10Q\n\n"
GOLDEN_BM_TAG = b"BM;abc\n00P\n\n"
GOLDEN_VV = (
    b"VV\n00P\nVEND:Hokuyo Automatic Co.,Ltd.;[\n"
    b"PROD:SOKUIKI Sensor URG-04LX-UG01(Simple-URG);[\nFIRM:3.4.03(17/Dec./2012);T\n"
    b"PROT:SCIP 2.0;N\nSERI:H1510998;V\n\n"
)
GOLDEN_PP_URG = (
    b"PP\n00P\nMODL:URG-04LX(Hokuyo Automatic Co.,Ltd.);N\nDMIN:20;4\nDMAX:5600;_\n"
    b"ARES:1024;\\\nAMIN:44;7\nAMAX:725;o\nAFRT:384;6\nSCAN:600;e\n\n"
)
GOLDEN_PP_UTM = (
    b"PP\n00P\nMODL:UTM-30LX-EW;I\nDMIN:23;7\nDMAX:60000;J\nARES:1440;^\nAMIN:0;?\n"
    b"AMAX:1080;Z\nAFRT:540;0\nSCAN:2400;U\n\n"
)
GOLDEN_STATUS = (b"00P 99b 01Q 02R 03S 04T 05U 06V 07W 0Aa 0Bb 0Cc 0Dd 0Ee 0Ff 0Gg 0Hh 0Ii "
                 b"0Ll 0Mm 10Q")

GD_REQ = ScanRequest("GD", 384, 388, 0)
MD_REQ = ScanRequest("MD", 44, 100, 0, 0, 3)
MS_REQ = ScanRequest("MS", 384, 386, 1, 0, 0)


def feed_whole(data: bytes) -> list[scip2.Reply]:
    return ReplyParser().feed(data)


def feed_bytewise(data: bytes) -> list[scip2.Reply]:
    p = ReplyParser()
    out = []
    for i in range(len(data)):
        out += p.feed(data[i:i + 1])
    return out


@pytest.mark.parametrize("feed", [feed_whole, feed_bytewise])
def test_golden_scans_decode(feed):
    (gd,) = feed(GOLDEN_GD)
    s = decode_scan(gd, GD_REQ)
    assert s.timestamp_ms == 0x00ABCD and s.values.tolist() == [1000, 1001, 5432, 20, 1234]

    ack, md = feed(GOLDEN_MD_ACK + GOLDEN_MD_SCAN)
    assert (ack.echo, ack.status, ack.lines) == (b"MD0044010000003", b"00", ())
    s = decode_scan(md, MD_REQ)
    assert s.timestamp_ms == 0x123456 and s.remaining == 2
    assert s.values.tolist() == list(range(1000, 1057))
    assert [len(x) for x in md.lines[1:]] == [64, 64, 43]

    (ms,) = feed(GOLDEN_MS)
    s = decode_scan(ms, MS_REQ)
    assert s.timestamp_ms == 1000 and s.values.tolist() == [1234, 4095, 20]


def test_golden_scans_encode_exactly():
    assert encode_scan(GD_REQ, 0x00ABCD, np.array([1000, 1001, 5432, 20, 1234])) == GOLDEN_GD
    assert encode_scan(MD_REQ, 0x123456, np.arange(1000, 1057), remaining=2) == GOLDEN_MD_SCAN
    assert encode_scan(MS_REQ, 1000, np.array([1234, 4095, 20])) == GOLDEN_MS
    assert scip2.encode_reply(b"MD0044010000003", b"00") == GOLDEN_MD_ACK
    assert scip2.encode_reply(b"TM1", b"00", [b"m2@0"]) == GOLDEN_TM1
    assert scip2.encode_reply(b"GD0044072500", b"10") == GOLDEN_GD_OFF
    assert scip2.encode_reply(b"BM;abc", b"00") == GOLDEN_BM_TAG
    assert MD_REQ.encode() == b"MD0044010000003\n"
    assert scip2.encode_command("BM", tag="abc") == b"BM;abc\n"


@pytest.mark.parametrize("feed", [feed_whole, feed_bytewise])
def test_golden_info_replies(feed):
    (vv,) = feed(GOLDEN_VV)
    info = scip2.parse_info(vv)
    assert info["PROD"] == "SOKUIKI Sensor URG-04LX-UG01(Simple-URG)"
    assert info["SERI"] == "H1510998" and info["PROT"] == "SCIP 2.0"
    assert scip2.encode_reply(b"VV", b"00", list(vv.lines), info=True) == GOLDEN_VV

    (pp,) = feed(GOLDEN_PP_URG)
    g = Geometry.from_info(scip2.parse_info(pp))
    assert g == Geometry("URG-04LX(Hokuyo Automatic Co.,Ltd.)", 20, 5600, 1024, 44, 725, 384, 600)
    assert scip2.encode_reply(b"PP", b"00", g.info_lines(), info=True) == GOLDEN_PP_URG
    assert g.scan_period_s == pytest.approx(0.1)
    assert g.step_time_s == pytest.approx(97.66e-6, rel=1e-3)
    assert np.degrees(g.step_angle_rad(np.array([44, 725]))) == pytest.approx(
        [-119.53, 119.88], abs=0.01)

    (pp,) = feed(GOLDEN_PP_UTM)
    g = Geometry.from_info(scip2.parse_info(pp))
    assert (g.model, g.dmax_mm, g.ares, g.amin, g.amax, g.afrt, g.scan_rpm) == (
        "UTM-30LX-EW", 60000, 1440, 0, 1080, 540, 2400)
    assert scip2.encode_reply(b"PP", b"00", g.info_lines(), info=True) == GOLDEN_PP_UTM


@pytest.mark.parametrize("feed", [feed_whole, feed_bytewise])
def test_golden_small_replies(feed):
    (tm,) = feed(GOLDEN_TM1)
    assert scip2.decode_int(tm.lines[0]) == 16000000
    (off,) = feed(GOLDEN_GD_OFF)
    assert off.status == b"10" and off.lines == ()
    (bm,) = feed(GOLDEN_BM_TAG)
    assert (bm.echo, bm.command, bm.status) == (b"BM;abc", b"BM", b"00")
    (sw,) = feed(b"SCIP2.0\n0\n\n")  # the mode switch: one status char, no sum (§4)
    assert (sw.command, sw.status) == (b"SCIP2.0", b"0")


def test_golden_characters_and_status_sums():
    assert scip2.encode_int(1234, 2) == b"CB" and scip2.decode_int(b"CB") == 1234
    assert scip2.encode_int(5432, 3) == b"1Dh" and scip2.decode_int(b"1Dh") == 5432
    assert scip2.encode_int(16000000, 4) == b"m2@0" and scip2.decode_int(b"m2@0") == 16000000
    for item in GOLDEN_STATUS.split():
        assert scip2.with_sum(item[:2]) == item
    with pytest.raises(ScipError):
        scip2.encode_int(4096, 2)
    with pytest.raises(ScipError):
        scip2.decode_int(b"0p")  # 'p' = 0x70 is above the 6-bit range


def test_bad_inputs_raise_clear_errors():
    (md,) = feed_whole(GOLDEN_MD_SCAN)
    with pytest.raises(ScipError, match="does not answer"):
        decode_scan(md, ScanRequest("MD", 44, 101, 0, 0, 3))
    with pytest.raises(ScipError, match="remaining"):
        decode_scan(md, ScanRequest("MD", 44, 100, 0, 0, 2))  # 2 left of 2 wanted: impossible
    with pytest.raises(ScipError, match="not a multiple"):
        scip2.decode_values(b"0?X0", 3)
    with pytest.raises(ScipError):
        ScanRequest("MD", 100, 44)
    with pytest.raises(ScipError):
        scip2.encode_command("BM", tag="x" * 17)
    (off,) = feed_whole(GOLDEN_GD_OFF)
    with pytest.raises(ScipError, match="status"):
        decode_scan(off, ScanRequest("GD", 44, 725, 0))
    with pytest.raises(ScipError, match="DMIN"):
        Geometry.from_info({"MODL": "x"})


# -- round trips -----------------------------------------------------------------------------------
requests = st.builds(
    lambda cmd, start, n, cluster, tag: ScanRequest(cmd, start, start + n, cluster, 0, 0, tag),
    st.sampled_from(["MD", "MS", "GD", "GS", "ME"]), st.integers(0, 1000), st.integers(0, 1100),
    st.integers(0, 99), st.sampled_from(["", "abc", "Q.1_+@ z"]),
)


@settings(max_examples=200, deadline=None)
@given(req=requests, ts=st.integers(0, 2**24 - 1), seed=st.integers(0, 2**32 - 1),
       cuts=st.lists(st.integers(0, 10_000), max_size=8))
def test_scan_round_trip_with_random_split_points(req, ts, seed, cuts):
    rng = np.random.default_rng(seed)
    top = 4096 if req.nchars == 2 else 1 << 18
    values = rng.integers(0, top, req.n_values * req.per_step)
    frame = encode_scan(req, ts, values, remaining=0)
    p = ReplyParser()
    got = []
    edges = sorted({c % (len(frame) + 1) for c in cuts} | {0, len(frame)})
    for a, b in itertools.pairwise(edges):
        got += p.feed(frame[a:b])
    assert len(got) == 1 and p.buffered == 0
    s = decode_scan(got[0], req)
    assert s.timestamp_ms == ts and np.array_equal(s.values, values)


@given(v=st.integers(0, 2**24 - 1))
def test_int_round_trip(v):
    assert scip2.decode_int(scip2.encode_int(v, 4)) == v
    assert scip2.decode_values(scip2.encode_values(np.array([v]), 4), 4)[0] == v


@given(name=st.sampled_from(["VV", "PP", "II"]),
       pairs=st.lists(st.tuples(st.from_regex(r"[A-Z]{4}", fullmatch=True),
                                st.from_regex(r"[ -9<-~]{0,40}", fullmatch=True)), max_size=8))
def test_info_round_trip(name, pairs):
    lines = [f"{k}:{v}".encode() for k, v in pairs]
    (r,) = ReplyParser().feed(scip2.encode_reply(name.encode(), b"00", lines, info=True))
    assert r.lines == tuple(lines)
    assert scip2.parse_info(r) == dict(pairs)


# -- corruption ----------------------------------------------------------------------------------
REQ = ScanRequest("MD", 44, 725, 1)  # the driver's continuous URG-04LX request
N_CORRUPT = 10_000


def _corrupt(frame: bytes, rng: np.random.Generator) -> bytes:
    """One random fault: substitute, delete or insert a byte, truncate, or a garbage burst."""
    kind = rng.integers(0, 5)
    i = int(rng.integers(0, len(frame)))
    if kind == 0:
        new = (frame[i] + int(rng.integers(1, 256))) % 256  # always a different byte
        return frame[:i] + bytes((new,)) + frame[i + 1:]
    if kind == 1:
        return frame[:i] + frame[i + 1:]
    if kind == 2:
        return frame[:i] + bytes((int(rng.integers(0, 256)),)) + frame[i:]
    if kind == 3:
        return frame[:max(1, i)]
    return frame[:i] + rng.integers(0, 256, 37, dtype=np.uint8).tobytes() + frame[i:]


def test_10000_corrupted_frames_never_accepted_next_one_decoded():
    rng = np.random.default_rng(20260101)
    p = ReplyParser()
    accepted_bad = 0
    missed_next = 0
    for k in range(N_CORRUPT):
        # distinct content per frame, so an accepted frame can be told from its neighbours
        bad_vals = rng.integers(20, 5600, REQ.n_values)
        good_vals = rng.integers(20, 5600, REQ.n_values)
        bad = encode_scan(REQ, 2 * k, bad_vals)
        good = encode_scan(REQ, 2 * k + 1, good_vals)
        stream = _corrupt(bad, rng) + good
        cut = int(rng.integers(0, len(stream)))  # and a random split point
        replies = p.feed(stream[:cut]) + p.feed(stream[cut:])
        scans = []
        for r in replies:
            try:
                scans.append(decode_scan(r, REQ))
            except ScipError:
                continue
        for s in scans:  # anything accepted must be exactly one of the frames sent
            if not ((s.timestamp_ms == 2 * k and np.array_equal(s.values, bad_vals))
                    or (s.timestamp_ms == 2 * k + 1 and np.array_equal(s.values, good_vals))):
                accepted_bad += 1
        if not any(s.timestamp_ms == 2 * k + 1 and np.array_equal(s.values, good_vals)
                   for s in scans):
            missed_next += 1
        assert p.buffered == 0
    assert accepted_bad == 0
    assert missed_next == 0
    assert p.checksum_errors + p.malformed > 0.9 * N_CORRUPT


def test_buffer_is_capped_and_parser_recovers():
    p = ReplyParser()
    junk = bytes(np.random.default_rng(1).integers(0x30, 0x70, 100_000, dtype=np.uint8))
    for i in range(0, len(junk), 1000):
        assert p.feed(junk[i:i + 1000]) == []
        assert p.buffered <= scip2.MAX_REPLY_BYTES
    assert p.feed(b"\n" + junk[:20_000]) == []  # a single over-long partial line
    assert p.buffered <= scip2.MAX_REPLY_BYTES
    assert p.overflows >= 2
    (r,) = p.feed(b"\n" + GOLDEN_GD)
    assert decode_scan(r, GD_REQ).values[0] == 1000
    assert p.resyncs == 1


def test_bad_checksum_frame_dropped_and_counted():
    p = ReplyParser()
    bad = GOLDEN_GD.replace(b"0:_=6", b"0:_=7")
    assert p.feed(bad) == []
    assert (p.checksum_errors, p.resyncs) == (1, 0)
    assert len(p.feed(GOLDEN_GD)) == 1
    assert (p.checksum_errors, p.resyncs, p.replies) == (1, 1, 1)


def test_truncated_frame_glued_to_next_is_recovered():
    p = ReplyParser()
    (r,) = p.feed(GOLDEN_MD_SCAN[:100] + GOLDEN_MD_SCAN)
    assert decode_scan(r, MD_REQ).remaining == 2
    assert p.resyncs == 1


def test_commands_split_and_parsed():
    buf = bytearray(b"VV\nPP\rMD0044072501000;x\r\nQ")
    assert scip2.split_commands(buf) == [b"VV", b"PP", b"MD0044072501000;x"]
    assert buf == b"Q"
    c = scip2.parse_command(b"MD0044072501000;x")
    assert (c.symbol, c.params, c.tag) == ("MD", "0044072501000", "x")
    assert scip2.parse_command(b"SCIP2.0").symbol == "SCIP2.0"
    with pytest.raises(ScipError):
        scip2.parse_command(b"??")
