"""Bad input through the readers: CARMEN and BreezySLAM logs, TUM files, map_server maps.

Each case is a real file made bad the way a user or another producer makes it; the reader
must raise its documented error naming the file (and line or key), never another exception,
and a good file's content must read as before.
"""

from __future__ import annotations

import gzip
import itertools
import zlib
from pathlib import Path

import numpy as np
import pytest

from quadd.datasets.carmen import LogFormatError, SkippedLines, read_breezyslam, read_scans
from quadd.datasets.tum import read_tum
from quadd.gridmap import DEFAULT_MAP, MapError, load_map, read_pgm
from tests.conftest import data_file

MAPS = Path(__file__).resolve().parent.parent / "quadd" / "data" / "maps"


def _flaser_lines(n: int = 3) -> list[str]:
    """The first ``n`` FLASER lines of the Intel lab log."""
    out = []
    with gzip.open(data_file("intel-lab/intel-corrected.log.gz"), "rt") as f:
        for line in f:
            if line.startswith("FLASER"):
                out.append(line)
                if len(out) == n:
                    return out
    raise AssertionError("the Intel log has fewer FLASER lines than expected")


def _edit(line: str, index: int, value: str) -> str:
    tok = line.split()
    tok[index] = value
    return " ".join(tok) + "\n"


@pytest.mark.parametrize(("edit", "message"), [
    (lambda t: _edit(t, 1, "-1"), "negative beam count -1"),
    (lambda t: _edit(t, 1, "170"), "FLASER with 170 beams needs 179 or 181 tokens, got 191"),
    (lambda t: _edit(t, 1, "181"), "FLASER with 181 beams needs 190 or 192 tokens, got 191"),
    (lambda t: _edit(t, 1, "178"), "FLASER with 178 beams needs 187 or 189 tokens, got 191"),
    (lambda t: _edit(t, 1, "182"), "FLASER with 182 beams: 'pippo' where a number is"),
    (lambda t: _edit(t, 182, "nan"), "pose not finite"),
    (lambda t: _edit(t, 184, "inf"), "pose not finite"),
])
def test_flaser_count_or_pose_that_disagrees_names_the_line(tmp_path: Path, edit: object,
                                                            message: str) -> None:
    good = _flaser_lines()
    assert len(good[1].split()) == 180 + 11
    log = tmp_path / "bad.log"
    log.write_text(good[0] + edit(good[1]) + good[2])  # type: ignore[operator]
    with pytest.raises(LogFormatError, match=rf"bad\.log:2: bad FLASER line: {message}"):
        list(read_scans(log))


def test_flaser_without_host_and_logger_stamp_still_reads(tmp_path: Path) -> None:
    good = _flaser_lines()
    short = ["FLASER " + " ".join(t.split()[1:-2]) + "\n" for t in good]
    (tmp_path / "full.log").write_text("".join(good))
    (tmp_path / "short.log").write_text("".join(short))
    full, cut = list(read_scans(tmp_path / "full.log")), list(read_scans(tmp_path / "short.log"))
    assert [s.stamp_s for s in full] == [s.stamp_s for s in cut]
    assert all(np.array_equal(a.ranges_m, b.ranges_m) for a, b in zip(full, cut, strict=True))


def test_robotlaser_count_that_disagrees_names_the_line(tmp_path: Path) -> None:
    n, m = 4, 0
    line = ["ROBOTLASER1", "0", "-1.57", "3.14", "1.05", "8.0", "0.01", "0", str(n),
            *["1.5"] * n, str(m), *["0"] * 6, *["0"] * 5, "12.5", "host", "12.5"]
    log = tmp_path / "r.log"
    log.write_text(" ".join(line) + "\n")
    assert len(list(read_scans(log))) == 1
    line[8] = "3"  # one beam fewer than the values: a range is taken for the count after
    log.write_text(" ".join(line) + "\n")
    with pytest.raises(LogFormatError, match=r"r\.log:1: bad ROBOTLASER1 line: remission "
                       r"count '1\.5' is not a whole number"):
        list(read_scans(log))
    line[8] = "5"
    log.write_text(" ".join(line) + "\n")
    with pytest.raises(LogFormatError, match=r"r\.log:1: bad ROBOTLASER1 line: ROBOTLASER1 "
                       r"with 5 beams, 0 remissions needs 27 or 29 tokens, got 28"):
        list(read_scans(log))


def test_param_max_range_not_a_positive_number(tmp_path: Path) -> None:
    log = tmp_path / "p.log"
    log.write_text("PARAM robot_front_laser_max nan nohost 0\n" + "".join(_flaser_lines()))
    with pytest.raises(LogFormatError, match=r"p\.log:1: bad PARAM line: max range"):
        list(read_scans(log))


@pytest.mark.parametrize("cut", [0, 10, 100, 1000, 5000])
def test_truncated_or_fake_gzip_is_a_format_error(tmp_path: Path, cut: int) -> None:
    real = data_file("intel-lab/intel-corrected.log.gz").read_bytes()
    bad = tmp_path / "cut.log.gz"
    bad.write_bytes(real[:cut] if cut else b"plain text, not gzip\n")
    with pytest.raises(LogFormatError, match=r"cut\.log\.gz:\d+: unreadable gzip data"):
        list(read_scans(bad))


def test_breezyslam_truncated_gzip_is_a_format_error(tmp_path: Path) -> None:
    raw = data_file("breezyslam-urg04lx/exp1.dat").read_bytes()
    bad = tmp_path / "exp1.dat.gz"
    bad.write_bytes(gzip.compress(raw)[:20000])
    with pytest.raises(LogFormatError, match=r"exp1\.dat\.gz:\d+: unreadable gzip data"):
        list(read_breezyslam(bad))


def _whole_flaser_lines(gz_prefix: bytes) -> int:
    """FLASER lines that end (with their newline) inside the data a cut gzip file holds."""
    text = zlib.decompressobj(16 + zlib.MAX_WBITS).decompress(gz_prefix)
    return sum(1 for line in text.split(b"\n")[:-1] if line.startswith(b"FLASER"))


@pytest.mark.parametrize("cut", [20000, 100000, 400000])
def test_a_lenient_read_of_a_cut_gzip_keeps_every_whole_line(tmp_path: Path, cut: int) -> None:
    """A log cut short (the logger killed) gives every scan whose line its data holds, the same
    as the whole file's first scans, and says where the data broke."""
    real = data_file("intel-lab/intel-corrected.log.gz")
    bad = tmp_path / "cut.log.gz"
    bad.write_bytes(real.read_bytes()[:cut])
    skipped = SkippedLines()
    scans = list(read_scans(bad, skipped))
    assert len(scans) == _whole_flaser_lines(real.read_bytes()[:cut]) > 0
    full = list(itertools.islice(read_scans(real), len(scans)))
    assert all(a.stamp_s == b.stamp_s and np.array_equal(a.ranges_m, b.ranges_m)
               for a, b in zip(scans, full, strict=True))
    assert skipped.count == 0 and skipped.cut is not None
    assert skipped.summary(bad).startswith(f"{bad}:")
    assert skipped.summary(bad).endswith("end-of-stream marker was reached; read the lines "
                                         "before it")
    bad_dat = tmp_path / "exp1.dat.gz"
    bad_dat.write_bytes(gzip.compress(data_file("breezyslam-urg04lx/exp1.dat").read_bytes())[:20000])
    dat_skipped = SkippedLines()
    assert len(list(read_breezyslam(bad_dat, dat_skipped))) > 0 and dat_skipped.cut is not None


@pytest.mark.parametrize("end", ["\n", "\r", "\r\n"])
def test_a_cut_gzip_keeps_its_whole_lines_whatever_ends_them(tmp_path: Path, end: str) -> None:
    """Lines that a lone CR ends are whole too: a cut file gives each before the cut, and a
    strict read names the line where the data broke, as for LF."""
    text = "".join(_flaser_lines(40)).replace("\n", end).encode()
    cut = tmp_path / "cut.log.gz"
    cut.write_bytes(gzip.compress(text)[:-20])
    skipped = SkippedLines()
    scans = list(read_scans(cut, skipped))
    assert len(scans) >= 38 and skipped.cut is not None
    assert f"cut.log.gz:{len(scans) + 1}:" in str(skipped.cut)


def test_a_lenient_read_skips_only_the_bad_lines(tmp_path: Path) -> None:
    good = _flaser_lines(6)
    log = tmp_path / "bad.log"
    log.write_text("".join([good[0], _edit(good[1], 1, "170"), *good[2:4], "FLASER 3 1 2\n",
                            _edit(good[4], 182, "nan"), good[5]]))
    skipped = SkippedLines()
    scans = list(read_scans(log, skipped))
    assert [s.line for s in scans] == [1, 3, 4, 7]
    assert skipped.count == 3 and skipped.cut is None
    assert skipped.summary(log) == (f"{log}: skipped 3 bad lines (the first: {log}:2: bad "
                                    "FLASER line: FLASER with 170 beams needs 179 or 181 "
                                    "tokens, got 191)")
    with pytest.raises(LogFormatError, match=r"bad\.log:2"):
        list(read_scans(log))  # a strict read (no ``skipped``) stops at the first
    assert not SkippedLines() and SkippedLines().summary(log) == ""


def test_gzip_members_padding_and_line_ends_read_as_text_mode_does(tmp_path: Path) -> None:
    """Two gzip members one after the other (``cat a.gz b.gz``), zero padding after the last,
    and CRLF or CR line ends read as the plain file does, line numbers included."""
    text = "".join(_flaser_lines(5))
    plain = tmp_path / "a.log"
    plain.write_text(text)
    want = [(s.line, s.stamp_s) for s in read_scans(plain)]
    half = len(text) // 2
    cases = {"members.log.gz": gzip.compress(text[:half].encode()) + gzip.compress(
                 text[half:].encode()) + b"\0" * 512,
             "crlf.log.gz": gzip.compress(text.replace("\n", "\r\n").encode()),
             "cr.log.gz": gzip.compress(text.replace("\n", "\r").encode())}
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        assert [(s.line, s.stamp_s) for s in read_scans(tmp_path / name)] == want, name
    (tmp_path / "crlf.log").write_bytes(text.replace("\n", "\r\n").encode())
    assert [(s.line, s.stamp_s) for s in read_scans(tmp_path / "crlf.log")] == want


def _tum(tmp_path: Path, lines: list[bytes]) -> Path:
    p = tmp_path / "ref.tum"
    p.write_bytes(b"".join(lines))
    return p


def test_tum_comments_blank_lines_and_crlf_read(tmp_path: Path) -> None:
    ts, ps = read_tum(_tum(tmp_path, [b"# t x y z qx qy qz qw\r\n", b"\r\n",
                                      b"1.0 2 3 0 0 0 0 1\r\n", b"   \n",
                                      b"2.0 2 3 0 0 0 0 1\n"]))
    assert ts.tolist() == [1.0, 2.0] and ps.shape == (2, 3)


@pytest.mark.parametrize(("line", "message"), [
    (b"1.0 2 3 0 0 0 1\n", r"ref\.tum:2: not a TUM pose line \(7 fields\)"),
    (b"1.0 nan 3 0 0 0 0 1\n", r"ref\.tum:2: not a TUM pose line \(a value is not finite\)"),
    (b"1.0 2 3 0 0 0 0 inf\n", r"ref\.tum:2: not a TUM pose line \(a value is not finite\)"),
    (b"1.0 2 3 0 0 0 0 1 \xff\n", r"ref\.tum:2: not a TUM pose line \(byte 0xff is not ASCII"),
])
def test_tum_bad_line_names_file_and_line(tmp_path: Path, line: bytes, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        read_tum(_tum(tmp_path, [b"0.5 0 0 0 0 0 0 1\n", line]))


def _map_dir(tmp_path: Path, pgm: bytes, yaml_extra: str = "", **keys: str) -> Path:
    """The bundled map's YAML with ``keys`` replaced and ``pgm`` as its image."""
    (tmp_path / "m.pgm").write_bytes(pgm)
    lines = []
    for raw in (MAPS / DEFAULT_MAP).read_text().splitlines():
        key = raw.split(":", 1)[0]
        lines.append(f"{key}: {keys.pop(key)}" if key in keys else raw)
    lines += [f"{k}: {v}" for k, v in keys.items()]
    yaml = tmp_path / "m.yaml"
    yaml.write_text("\n".join(lines).replace(f"image: {Path(DEFAULT_MAP).stem}.pgm",
                                             "image: m.pgm") + "\n" + yaml_extra)
    return yaml


def _bundled_pixels() -> np.ndarray:
    img, maxval = read_pgm(MAPS / DEFAULT_MAP.replace(".yaml", ".pgm"))
    assert maxval == 255 and img.dtype == np.uint8
    return img


def test_16_bit_and_ascii_pgm_give_the_8_bit_map(tmp_path: Path) -> None:
    """The occupancy comes from the header's maxval, not the image's largest pixel: a map
    saved as 16-bit P5 or as P2 is the same map."""
    img = _bundled_pixels()
    h, w = img.shape
    ref = load_map(MAPS / DEFAULT_MAP).occupancy
    assert (ref == -1).any()  # the map has unknown cells for the maxval to matter
    p5_16 = b"P5\n%d %d\n65535\n" % (w, h) + (img.astype(">u2") * 257).tobytes()
    p2 = (b"P2\n# ascii\n%d %d\n255\n" % (w, h)
          + b"\n".join(b" ".join(b"%d" % v for v in row) for row in img.tolist()) + b"\n")
    for i, pgm in enumerate((p5_16, p2)):
        d = tmp_path / str(i)
        d.mkdir()
        assert np.array_equal(load_map(_map_dir(d, pgm)).occupancy, ref)


@pytest.mark.parametrize(("pgm", "message"), [
    (b"", r"truncated PGM header \(0 of 4 fields\)"),
    (b"P5\n623", r"truncated PGM header \(2 of 4 fields\)"),
    (b"P5\n# a comment without its end", r"truncated PGM header \(in a comment\)"),
    (b"P5\n2 2\n255\n\x00\x00", r"truncated PGM \(2 of 4 bytes\)"),
    (b"P5\nab 2\n255\n\x00\x00\x00\x00", r"must be whole numbers"),
    (b"P5\n0 2\n255\n", r"0 × 2 pixels"),
    (b"P5\n2 2\n0\n\x00\x00\x00\x00", r"maxval 0: must be 1 … 65535"),
    (b"P5\n2 2\n70000\n" + b"\x00" * 8, r"maxval 70000"),
    (b"P5\n1 1\n1000\n\x10\x00", r"pixel 4096 above its maxval 1000"),
    (b"P2\n2 2\n255\n-1 0 0 0\n", r"negative pixel"),
    (b"P2\n2 2\n255\n300 0 0 0\n", r"pixel 300 above its maxval 255"),
    (b"P2\n2 2\n255\n1 x 0 0\n", r"not a whole number"),
    (b"P2\n2 2\n255\n1 0 0\n", r"truncated PGM \(3 of 4 pixels\)"),
    (b"P6\n2 2\n255\n" + b"\x00" * 12, r"not a PGM \(magic b'P6'\)"),
])
def test_bad_pgm_is_a_map_error(tmp_path: Path, pgm: bytes, message: str) -> None:
    with pytest.raises(MapError, match=r"m\.pgm: (.* )?" + message):
        load_map(_map_dir(tmp_path, pgm))


@pytest.mark.parametrize(("keys", "message"), [
    ({"resolution": "abc"}, r"resolution: expected a number, got 'abc'"),
    ({"resolution": "inf"}, r"resolution: expected a finite number"),
    ({"resolution": "-0.05"}, r"resolution must be > 0"),
    ({"origin": "[nan, 0, 0]"}, r"origin: expected finite numbers"),
    ({"occupied_thresh": "high"}, r"occupied_thresh: expected a number, got 'high'"),
    ({"occupied_thresh": "0.1", "free_thresh": "0.9"}, r"need 0 ≤ free_thresh ≤ occupied"),
    ({"occupied_thresh": "1.5"}, r"need 0 ≤ free_thresh ≤ occupied_thresh ≤ 1"),
    ({"mode": "fancy"}, r"mode: unsupported 'fancy'"),
    ({"image": "missing.pgm"}, r"image .*missing\.pgm: cannot read"),
])
def test_bad_map_yaml_names_the_key(tmp_path: Path, keys: dict[str, str], message: str) -> None:
    pgm = (MAPS / DEFAULT_MAP.replace(".yaml", ".pgm")).read_bytes()
    with pytest.raises(MapError, match=r"m\.yaml: (.* )?" + message):
        load_map(_map_dir(tmp_path, pgm, **keys))


def test_map_yaml_not_utf8(tmp_path: Path) -> None:
    yaml = tmp_path / "m.yaml"
    yaml.write_bytes(b"image: m.pgm\n# caf\xe9\n")
    with pytest.raises(MapError, match=r"m\.yaml: not UTF-8 text \(byte 0xe9 at offset 18\)"):
        load_map(yaml)


def test_negate_and_origin_yaw_are_read(tmp_path: Path) -> None:
    pgm = (MAPS / DEFAULT_MAP.replace(".yaml", ".pgm")).read_bytes()
    ref = load_map(MAPS / DEFAULT_MAP)
    neg = load_map(_map_dir(tmp_path, pgm, negate="1", origin="[1.0, 2.0, 0.5]"))
    assert neg.origin == (1.0, 2.0, 0.5)
    # negate swaps what the pixels mean: the free cells become occupied
    assert (neg.occupancy[ref.occupancy == 0] == 100).all()
