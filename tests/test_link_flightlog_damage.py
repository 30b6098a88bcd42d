"""Flight log version 2 under damage: bytes inserted, removed or flipped anywhere cost exactly
the records they touch; no damaged record is read as valid. Version 1 logs still read."""

from __future__ import annotations

import os
import random
import struct
import tempfile
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quadd.link.codec import encode, encode_config
from quadd.link.flightlog import ReadStats, read_messages, read_records
from quadd.link.logread import MAGIC, frame
from quadd.msg.sensors import LaserScan
from quadd.msg.state import Height, Pose

N_PLACES = 1000


def messages(n: int = 60) -> list[tuple[str, object]]:
    """A mix of small and chunk-sized records (heights, poses, 181-beam scans)."""
    rng = np.random.default_rng(3)
    out: list[tuple[str, object]] = []
    for i in range(n):
        t = 0.01 * i
        out.append(("state.height", Height(stamp=t, seq=i, z_m=float(rng.normal()), vz_mps=0.0,
                                           variance_m2=1e-4)))
        if i % 5 == 0:
            out.append(("state.pose", Pose(stamp=t, seq=i, x_m=float(rng.normal()), y_m=1.0,
                                           yaw_rad=0.1, covariance=np.eye(3), converged=True,
                                           n_particles=300)))
        if i % 10 == 0:
            out.append(("laser.scan", LaserScan(
                stamp=t, seq=i, ranges_m=rng.random(181).astype(np.float32),
                angles_rad=np.linspace(-2.0, 2.0, 181))))
    return out


def build_log() -> tuple[bytes, list[bytes], list[tuple[int, int]]]:
    """(file bytes, each record's msgpack bytes, each frame's [start, end) in the file)."""
    records = [encode_config({"log": {"rotate_mb": 64.0}}, 0.0)]
    records += [encode(t, m) for t, m in messages()]
    data, spans = bytearray(MAGIC), []
    for r in records:
        f = frame(r)
        spans.append((len(data), len(data) + len(f)))
        data += f
    return bytes(data), records, spans


DATA, RECORDS, SPANS = build_log()


def key(topic: str, stamp: float, seq: int, fields: object) -> tuple:
    return topic, struct.pack("<d", stamp), seq, msgpack.packb(fields, use_bin_type=True)


ORIGINAL = [key(**{k: v for k, v in msgpack.unpackb(r).items() if k != "v"}) for r in RECORDS]


def damage(rng: random.Random) -> tuple[bytes, set[int]]:
    """One random damage to DATA and the indices of the records it touches."""
    kind = rng.choice(("insert", "remove", "flip"))
    n = rng.randint(1, 64) if kind != "flip" else rng.randint(1, 4)
    if kind == "insert":
        p = rng.randint(0, len(DATA))
        out = DATA[:p] + rng.randbytes(n) + DATA[p:]
        hit = {i for i, (a, b) in enumerate(SPANS) if a < p < b}
    elif kind == "remove":
        p = rng.randrange(len(DATA) - n)
        out = DATA[:p] + DATA[p + n:]
        hit = {i for i, (a, b) in enumerate(SPANS) if a < p + n and p < b}
    else:
        buf = bytearray(DATA)
        where = [rng.randrange(len(DATA)) for _ in range(n)]
        for w in where:
            buf[w] ^= rng.randint(1, 255)
        out = bytes(buf)
        hit = {i for i, (a, b) in enumerate(SPANS) for w in where if a <= w < b}
    return out, hit


def read_keys(path: Path, stats: ReadStats) -> list[tuple]:
    return [key(r.topic, r.stamp, r.seq, r.fields) for r in read_records(path, stats)]


def check(path: Path, data: bytes, hit: set[int]) -> None:
    path.write_bytes(data)
    stats = ReadStats()
    got = read_keys(path, stats)
    want = [k for i, k in enumerate(ORIGINAL) if i not in hit]
    assert got == want, f"damaged records {sorted(hit)}"
    assert stats.version == 2 and stats.records == len(want)
    if hit:
        assert stats.corrupt_bytes + stats.unreadable_bytes > 0


def test_undamaged_log_reads_every_record(tmp_path):
    check(tmp_path / "f.qlog", DATA, set())


@pytest.fixture
def fast_dir(tmp_path):
    """A directory in memory when the machine has one (a thousand rewrites of one file)."""
    shm = Path("/dev/shm")
    if not (shm.is_dir() and os.access(shm, os.W_OK)):
        yield tmp_path
        return
    with tempfile.TemporaryDirectory(dir=shm) as d:
        yield Path(d)


def test_damage_at_1000_random_places_costs_only_the_damaged_records(fast_dir):
    rng = random.Random(16)
    path = fast_dir / "d.qlog"
    lost = 0
    for _ in range(N_PLACES):
        data, hit = damage(rng)
        check(path, data, hit)
        lost += len(hit)
    assert lost > 0.8 * N_PLACES  # most damage lands inside a record and costs it


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32), n=st.integers(2, 6))
def test_several_damages_cost_only_the_damaged_records(tmp_path_factory, seed, n):
    """Damage applied n times; the last version's spans are tracked through every edit."""
    rng = random.Random(seed)
    data, spans, hit = bytearray(DATA), list(SPANS), set()
    for _ in range(n):
        p = rng.randrange(len(data))
        k = rng.randint(1, 40)
        if rng.random() < 0.5:  # insert k bytes before p
            data[p:p] = rng.randbytes(k)
            hit |= {i for i, (a, b) in enumerate(spans) if a < p < b}
            spans = [(a + k * (a >= p), b + k * (b > p)) for a, b in spans]
        else:  # flip the byte at p
            data[p] ^= rng.randint(1, 255)
            hit |= {i for i, (a, b) in enumerate(spans) if a <= p < b}
    check(tmp_path_factory.mktemp("h") / "h.qlog", bytes(data), hit)


def test_array16_header_inserted_at_a_boundary_loses_nothing(tmp_path):
    """The v1 reproducer: ``dc ff ff`` swallowed every later record."""
    p = SPANS[40][0]
    check(tmp_path / "a.qlog", DATA[:p] + b"\xdc\xff\xff" + DATA[p:], set())


def test_version_1_log_still_reads(tmp_path):
    v1 = b"".join(RECORDS)
    path = tmp_path / "v1.qlog"
    path.write_bytes(v1)
    stats = ReadStats()
    assert read_keys(path, stats) == ORIGINAL and stats.version == 1
    assert len(list(read_messages(path))) == len(RECORDS) - 1
    # the array16 header at a record boundary: the reader resynchronises on the next record
    p = sum(map(len, RECORDS[:40]))
    path.write_bytes(v1[:p] + b"\xdc\xff\xff" + v1[p:])
    stats = ReadStats()
    assert read_keys(path, stats) == ORIGINAL and stats.corrupt_bytes == 3
