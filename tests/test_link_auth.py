"""Key files and the verifier: permissions, forgery, replay, staleness, size."""

from __future__ import annotations

import os

import msgpack
import pytest

from quadd.clock import ManualClock
from quadd.config import ConfigError
from quadd.link.auth import KeyFileError, Reject, Verifier, load_key, seal, write_key
from quadd.link.codec import decode
from quadd.link.inbound import InboundSender
from quadd.msg.control import Setpoint

KEY = bytes(range(32))


def test_keygen_writes_0600_and_reads_back(tmp_path):
    p = tmp_path / "k"
    key = write_key(p)
    assert os.stat(p).st_mode & 0o777 == 0o600
    assert load_key(p) == key and len(key) == 32
    with pytest.raises(FileExistsError):
        write_key(p)
    os.chmod(p, 0o644)
    assert write_key(p, force=True) != key
    assert os.stat(p).st_mode & 0o777 == 0o600


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o660, 0o606])
def test_refuses_key_readable_by_others(tmp_path, mode):
    p = tmp_path / "k"
    write_key(p)
    os.chmod(p, mode)
    with pytest.raises(KeyFileError, match="chmod 600"):
        load_key(p)


def test_key_errors_are_config_errors_naming_the_key(tmp_path):
    with pytest.raises(ConfigError) as e:
        load_key(tmp_path / "missing")
    assert e.value.key == "link.key_file"
    short = tmp_path / "short"
    write_key(short, key=b"x" * 8)
    with pytest.raises(KeyFileError, match="need"):
        load_key(short)
    junk = tmp_path / "junk"
    junk.write_text("not hex\n")
    os.chmod(junk, 0o600)
    with pytest.raises(KeyFileError, match="hex"):
        load_key(junk)


def _dgram(seq=1, sent_at=10.0, key=KEY, sender="ground", record=b"r"):
    return seal(key, sender, seq, sent_at, record)


def test_accepts_fresh_authentic_then_rejects_replay():
    v = Verifier(KEY, 1472, window_s=2.0)
    assert v.open(_dgram(seq=5), now=10.5) == ("ground", b"r")
    for seq in (5, 4):
        with pytest.raises(Reject) as r:
            v.open(_dgram(seq=seq), now=10.5)
        assert r.value.reason == "replay"
    assert v.open(_dgram(seq=6), now=10.5)[0] == "ground"
    assert v.open(_dgram(seq=1, sender="other"), now=10.5)[0] == "other"  # per sender


@pytest.mark.parametrize("data, reason", [
    (_dgram(key=bytes(32)), "bad_mac"),
    (_dgram()[:-1] + b"\x00", "bad_mac"),
    (b"\x01" * 10, "short"),
    (b"\x01" * 1473, "oversize"),
    (_dgram(sent_at=7.9), "stale"),
    (_dgram(sent_at=12.1), "stale"),
    (_dgram(sent_at=float("nan")), "stale"),
    (seal(KEY, "g", 1, 10.0, b"r")[:-32] + b"\x00" + seal(KEY, "g", 1, 10.0, b"r")[-32:],
     "bad_mac"),
])
def test_rejects(data, reason):
    v = Verifier(KEY, 1472, window_s=2.0)
    with pytest.raises(Reject) as r:
        v.open(data, now=10.0)
    assert r.value.reason == reason


def test_rejects_authentic_but_malformed_body():
    import hashlib
    import hmac
    v = Verifier(KEY, 1472, window_s=2.0)
    for body in (b"\xc1", msgpack.packb([1, 2, 3]), msgpack.packb(["g", "1", 10.0, b"r"]),
                 msgpack.packb(["", 1, 10.0, b"r"])):
        with pytest.raises(Reject) as r:
            v.open(body + hmac.new(KEY, body, hashlib.sha256).digest(), now=10.0)
        assert r.value.reason == "malformed"


def test_sender_makes_increasing_verifiable_datagrams():
    clock = ManualClock(start=100.0)
    s = InboundSender(KEY, "ground", clock)
    v = Verifier(KEY, 1472, window_s=2.0)
    msgs = [Setpoint(stamp=100.0, seq=i, height_m=1.0 + i) for i in range(3)]
    got = [decode(v.open(s.datagram("control.setpoint", m), now=100.0)[1])[1] for m in msgs]
    assert got == msgs
    # a restarted sender (new object, later clock) continues above the old sequence
    clock.advance(0.5)
    s2 = InboundSender(KEY, "ground", clock)
    assert v.open(s2.datagram("control.setpoint", msgs[0]), now=100.5)[0] == "ground"
    with pytest.raises(ValueError):
        s.datagram("fc.command", msgs[0])
