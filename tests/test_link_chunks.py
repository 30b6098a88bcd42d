"""Chunking: every datagram fits, any order reassembles, a lost chunk loses one record only."""

from __future__ import annotations

import random
import zlib

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadd.link.chunks import MAX_DATAGRAM, Reassembler, parse_chunk, split


@settings(max_examples=60, deadline=None)
@given(size=st.integers(1, 60_000), mtu=st.integers(256, MAX_DATAGRAM), seed=st.integers(0, 99))
def test_split_fits_and_reassembles_in_any_order(size, mtu, seed):
    rng = random.Random(seed)
    # a record is one msgpack map (codec.encode), so it starts with a map header, never 0x95
    record = b"\xde" + rng.randbytes(size - 1) if size > 1 else b"\x80"
    dgrams = split(record, msg_id=2**32 + 5, max_datagram=mtu)
    assert all(len(d) <= mtu for d in dgrams)
    rng.shuffle(dgrams)
    r = Reassembler()
    out = [x for d in dgrams if (x := r.feed(d, now=0.0)) is not None]
    assert out == [record] and len(r) == 0


def test_chunk_layout_is_plain_msgpack():
    dgrams = split(bytes(5000), msg_id=7)
    parts = [msgpack.unpackb(d) for d in dgrams]
    assert [p[:3] for p in parts] == [[7, i, len(dgrams), ] for i in range(len(dgrams))]
    assert b"".join(p[3] for p in parts) == bytes(5000)
    assert {p[4] for p in parts} == {zlib.crc32(bytes(5000))}


def test_lost_chunk_loses_one_record_only():
    recs = [bytes([i]) * 4000 for i in range(5)]
    r = Reassembler(expiry_s=1.0)
    out = []
    for i, rec in enumerate(recs):
        dgrams = split(rec, msg_id=i)
        if i == 2:
            del dgrams[1]
        out += [x for d in dgrams if (x := r.feed(d, now=0.1 * i)) is not None]
    assert out == [recs[0], recs[1], recs[3], recs[4]]
    r.feed(b"\x80", now=5.0)  # time passes: the incomplete one expires
    assert len(r) == 0 and r.expired == 1


def test_reassembly_table_is_bounded():
    r = Reassembler(max_pending=4)
    for i in range(100):
        r.feed(split(bytes(3000), msg_id=i)[0], now=0.0)
    assert len(r) == 4 and r.expired == 96


@pytest.mark.parametrize("bad", [
    msgpack.packb([1, 0, 1, b"x", 0]),        # count 1 is never chunked
    msgpack.packb([1, 3, 3, b"x", 0]),        # index ≥ count
    msgpack.packb([-1, 0, 2, b"x", 0]),       # negative id
    msgpack.packb([1, 0, 2, "x", 0]),         # data not bin
    msgpack.packb([1, 0, 5000, b"x", 0]),     # too many chunks
    msgpack.packb([1, 0, 2, b"x", -1]),       # crc not a uint32
    b"\x95\xc1",                              # garbage after the array header
])
def test_bad_chunks_are_counted(bad):
    r = Reassembler()
    assert r.feed(bad, now=0.0) is None and r.bad == 1
    with pytest.raises(ValueError):
        parse_chunk(bad)


def test_duplicate_chunk_is_ignored():
    d = split(bytes(3000), msg_id=1)
    r = Reassembler()
    assert r.feed(d[0], 0.0) is None and r.feed(d[0], 0.0) is None and r.duplicates == 1
    assert r.feed(d[1], 0.0) is None
    assert r.feed(d[2], 0.0) == bytes(3000)


def test_two_records_reusing_one_msg_id_are_not_mixed():
    """Record B reuses A's id while A is pending: A is lost, B arrives whole, nothing mixed."""
    a, b = bytes([1]) * 4000, bytes([2]) * 4000
    da, db = split(a, msg_id=9), split(b, msg_id=9)
    assert len(da) == len(db) == 3
    r = Reassembler()
    out = [x for d in (da[0], da[1], db[2], db[0], db[1]) if (x := r.feed(d, 0.0)) is not None]
    assert out == [b] and r.reused == 1


def test_reassembled_record_with_wrong_crc_is_dropped():
    d = split(bytes(3000), msg_id=4)
    mid, idx, count, data, crc = msgpack.unpackb(d[1])
    d[1] = msgpack.packb([mid, idx, count, bytes([7]) + data[1:], crc])
    r = Reassembler()
    assert [r.feed(x, 0.0) for x in d] == [None, None, None] and r.crc_errors == 1


@settings(max_examples=100, deadline=None)
@given(order=st.permutations(range(6)), seed=st.integers(0, 99))
def test_interleaved_records_of_one_id_never_mix(order, seed):
    """Any interleaving of the chunks of two records with one id yields only whole records."""
    rng = random.Random(seed)
    a, b = rng.randbytes(3000), rng.randbytes(3000)
    chunks = split(a, msg_id=1) + split(b, msg_id=1)
    r = Reassembler()
    out = [x for i in order if (x := r.feed(chunks[i], 0.0)) is not None]
    assert all(x in (a, b) for x in out)
