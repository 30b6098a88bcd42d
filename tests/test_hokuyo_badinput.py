"""SCIP 2.0 under bad input: a reply cut short never swallows the next one (the next echo
resynchronises the parser), and decoded sensor parameters are checked for plausibility."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadd.drivers import scip2
from quadd.drivers.scip2 import Geometry, ReplyParser, ScipError
from tests.test_hokuyo_codec import (
    GOLDEN_BM_TAG,
    GOLDEN_GD,
    GOLDEN_MD_ACK,
    GOLDEN_MD_SCAN,
    GOLDEN_MS,
    GOLDEN_PP_URG,
    GOLDEN_PP_UTM,
    GOLDEN_TM1,
    GOLDEN_VV,
)

SWITCH = b"SCIP2.0\n0\n\n"
QT = b"QT\n00P\n\n"
BM = b"BM\n00P\n\n"
#: Replies the driver's handshake waits for: each must survive any cut reply before it.
SHORT = [SWITCH, QT, BM, GOLDEN_TM1, b"TM0\n00P\n\n", b"TM2\n00P\n\n", GOLDEN_MD_ACK]
#: Replies that may be cut short (a reset mid-reply, a cable glitch).
CUT = [GOLDEN_GD, GOLDEN_MD_SCAN, GOLDEN_MS, GOLDEN_VV, GOLDEN_PP_URG, GOLDEN_PP_UTM,
       GOLDEN_TM1, QT, SWITCH, b"BM;t12\n00P\n\n"]


def replies(data: bytes, tagged: bool) -> list[scip2.Reply]:
    return ReplyParser(tagged=tagged).feed(data)


@pytest.mark.parametrize("tagged", [True, False])
def test_cut_reply_then_scip2_switch(tagged):
    assert replies(b"XY" + SWITCH, tagged) == [scip2.Reply(b"SCIP2.0", b"0", ())]


@pytest.mark.parametrize("tagged", [True, False])
def test_reply_cut_inside_its_tag_does_not_absorb_the_next(tagged):
    got = replies(b"BM;t" + GOLDEN_TM1, tagged)
    assert got == [scip2.Reply(b"TM1", b"00", (b"m2@0",))]


def test_untagged_parser_finds_the_echo_after_a_cut_tag():
    """BM;t + BM would be a valid tagged echo; a host that sends no tags knows better."""
    assert replies(b"BM;t" + BM, tagged=False) == [scip2.Reply(b"BM", b"00", ())]


@pytest.mark.parametrize("tagged", [True, False])
def test_every_cut_of_every_reply_keeps_the_next_short_reply(tagged):
    """Each reply in CUT cut after 1 … len−1 bytes, then each short reply: the short one comes
    out whole. A parser that accepts tags cannot tell ``BM;`` + ``QT`` from the tag ``QT``
    (both are valid SCIP): there cuts inside an echo's tag are left out; the driver's parser
    (``tagged=False``) takes every cut."""
    n = 0
    for cut in CUT:
        for k in range(1, len(cut) - 1):
            head = cut[:k]
            if head.endswith(b"\n"):
                continue  # a cut right after a line end: the next reply starts a line
            if tagged and b"\n" not in head and b";" in head:
                continue  # cut inside the echo's tag: ambiguous for a tag-accepting parser
            for nxt in SHORT:
                if not tagged and nxt == GOLDEN_BM_TAG:
                    continue
                got = replies(head + nxt, tagged)
                want = replies(nxt, tagged)
                assert got[-1:] == want, (head, nxt, got)
                n += 1
    assert n > 2500


@settings(max_examples=150, deadline=None)
@given(stream=st.lists(st.sampled_from(CUT + SHORT), min_size=1, max_size=6),
       cuts=st.lists(st.integers(0, 10**6), max_size=3), garbage=st.binary(max_size=12),
       chunk=st.integers(1, 64))
def test_damaged_streams_give_only_replies_that_were_sent(stream, cuts, garbage, chunk):
    """Replies cut short, garbage between, fed in arbitrary chunks: the parser never raises,
    and every reply the driver's parser returns is one of the replies sent — or one of them
    cut at a line end, which is well-formed SCIP when the garbage after the cut begins with
    an LF (a shorter reply ends there: no parser can tell; the driver's checks of the
    reply's content, e.g. PP's keys, refuse it)."""
    data = bytearray()
    for i, r in enumerate(stream):
        if i < len(cuts):
            r = r[:cuts[i] % len(r)] + garbage
        data += r
    sent = {ReplyParser().feed(r)[0] for r in CUT + SHORT}
    p = ReplyParser(tagged=False)
    got = [x for i in range(0, len(data), chunk) for x in p.feed(bytes(data[i:i + chunk]))]
    assert all(r in sent or _cut_at_a_line_end(r, sent) for r in got), got


def _cut_at_a_line_end(r: scip2.Reply, sent: set[scip2.Reply]) -> bool:
    """``r`` is a sent reply's echo and status with the first of its lines (not all)."""
    return any(r.echo == s.echo and r.status == s.status and len(r.lines) < len(s.lines)
               and s.lines[:len(r.lines)] == r.lines for s in sent)


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=300))
def test_garbage_never_raises(data):
    for r in ReplyParser().feed(data + b"\n\n"):
        assert isinstance(r, scip2.Reply)


# -- plausibility of PP, VV, II -------------------------------------------------------------------
def pp(**over: str) -> dict[str, str]:
    info = {"MODL": "UTM-30LX-EW", "DMIN": "23", "DMAX": "60000", "ARES": "1440", "AMIN": "0",
            "AMAX": "1080", "AFRT": "540", "SCAN": "2400"}
    info.update(over)
    return info


def test_real_pp_values_pass():
    assert Geometry.from_info(pp()).dmax_mm == 60000


@pytest.mark.parametrize("over, why", [
    ({"DMAX": "600000000"}, "DMAX"),  # a duplicated 0000 the line sum cannot see
    ({"DMIN": "0"}, "DMIN"),
    ({"ARES": "14400000"}, "ARES"),
    ({"SCAN": "24000000"}, "SCAN"),
    ({"SCAN": "0"}, "SCAN"),
    ({"AMAX": "1440"}, "AMAX ≤ ARES|< ARES"),
    ({"AFRT": "1081"}, "AFRT"),
    ({"AMIN": "1081"}, "AMIN"),
    ({"DMIN": "900", "DMAX": "600"}, "DMIN < DMAX"),
])
def test_implausible_pp_values_are_refused(over, why):
    with pytest.raises(ScipError, match=why):
        Geometry.from_info(pp(**over))


def test_pp_reply_with_duplicated_run_is_refused():
    """The sums of DMAX:600000000 check out: only plausibility catches it."""
    line = b"DMAX:600000000"
    bad = GOLDEN_PP_UTM.replace(b"DMAX:60000;J", line + b";" + bytes((scip2.checksum(line),)))
    (reply,) = ReplyParser().feed(bad)
    with pytest.raises(ScipError, match="implausible PP DMAX"):
        Geometry.from_info(scip2.parse_info(reply))


def test_vv_checked():
    (vv,) = ReplyParser().feed(GOLDEN_VV)
    assert scip2.check_version(scip2.parse_info(vv))["SERI"] == "H1510998"
    with pytest.raises(ScipError, match="lacks SERI"):
        scip2.check_version({k: v for k, v in scip2.parse_info(vv).items() if k != "SERI"})
    with pytest.raises(ScipError, match="PROT"):
        scip2.check_version({**scip2.parse_info(vv), "PROT": "SCIP 1.1"})


II = {"MODL": "UTM-30LX", "LASR": "OFF", "SCSP": "Initial(600[rpm])<-Default setting by user",
      "MESM": "IDLE", "SBPS": "19200[bps]<-Default setting by user", "TIME": "002AA9",
      "STAT": "Sensor works well."}


def test_ii_checked():
    s = scip2.parse_state(II)
    assert (s.laser_on, s.time_ms, s.bitrate) == (False, 0x2AA9, 19200)
    for key, value in (("LASR", "MAYBE"), ("TIME", "zz"), ("STAT", "x" * 500)):
        with pytest.raises(ScipError, match=key):
            scip2.parse_state({**II, key: value})
    usb = scip2.parse_state({**II, "SBPS": "USB only", "LASR": "ON"})  # as the emulator says
    assert usb.laser_on and usb.bitrate == 0
