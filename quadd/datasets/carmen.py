"""Readers of real laser logs: CARMEN (``FLASER``, ``ROBOTLASER1``) and BreezySLAM ``.dat``.

CARMEN logs are text, one message per line, optionally gzip-compressed (``.gz``). Two laser
line types are read:

* ``FLASER n r_1 … r_n x y theta odom_x odom_y odom_theta ipc_stamp host logger_stamp`` — the
  old front-laser message; beams span 180° (CARMEN's convention: 181/361 beams cover exactly
  180°, 180/360 beams 179°/179.5°, i.e. 1° or 0.5° steps starting at −90°).
* ``ROBOTLASER1 type start_angle fov resolution max_range accuracy remission_mode n r_1 … r_n
  m rem_1 … rem_m laser_x laser_y laser_theta x y theta tv rv forward side turn ipc_stamp host
  logger_stamp`` — the geometry is in the line.

The pose ``(x, y, theta)`` is the robot pose of the line; in the *corrected* logs it is the
reference (SLAM-corrected) pose. BreezySLAM's ``.dat`` files (Hokuyo URG-04LX, 682 beams over
240°, ranges in mm, 0 = no echo) carry wheel encoders but no pose.

Every reader (these and :mod:`quadd.datasets.rosbag`) yields a scan as a
``sensor_msgs/LaserScan`` carries it, so a log and a bag written from it are the same input:
ranges are float32 values (held in float64 arrays; the lasers resolve 1 mm, float32 holds that
to 1e-7 relative), the beam angles are ``angle_min + i · angle_increment`` from float32
``angle_min`` and ``angle_increment`` (:func:`beam_angles`), the max range is a float32 value,
and the stamp is a whole number of nanoseconds in seconds (:func:`stamp_s_of_ns`). A CARMEN
line maps to a LaserScan as ``angle_min`` = start angle (FLASER: −90°), ``angle_increment`` =
resolution (FLASER: fov / (n − 1)), ``range_max`` = max range.
"""

from __future__ import annotations

import io
import math
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from decimal import Decimal
from pathlib import Path

import numpy as np

# SICK LMS reports "no return" as 81.91 m; logs without a PARAM use it as the max range.
SICK_MAX_RANGE_M = 81.91
# URG-04LX geometry (SCIP 2.0 PP): 1024 steps per revolution, front step 384, first step 44.
URG_ARES = 1024
URG_FRONT_STEP = 384
URG_FIRST_STEP = 44
URG_BEAMS = 682
URG_MAX_RANGE_M = 5.6  # PP DMAX of the URG-04LX
#: gzip's framing for zlib (a header and a CRC-32 trailer), and the bytes read at a time.
GZIP_WBITS, GZIP_CHUNK = 16 + zlib.MAX_WBITS, 1 << 16
# BreezySLAM .dat: token 0 is the stamp [µs], tokens 24 … 705 the 682 ranges [mm].
DAT_FIRST_RANGE_TOKEN = 24


class LogFormatError(ValueError):
    """A line of a log that cannot be parsed; the message names the file and line number."""


@dataclass
class SkippedLines:
    """What a lenient read (the readers' ``skipped`` argument) passed over: the bad lines it
    skipped (their count and the first :data:`FIRST_KEPT` errors), and where a ``.gz`` file's
    data broke off (nothing after it can be read), if it did."""

    count: int = 0
    first: list[LogFormatError] = field(default_factory=list)
    cut: LogFormatError | None = None

    FIRST_KEPT = 3

    def add(self, error: LogFormatError) -> None:
        self.count += 1
        if len(self.first) < self.FIRST_KEPT:
            self.first.append(error)

    def __bool__(self) -> bool:
        return bool(self.count or self.cut)

    def summary(self, path: str | Path) -> str:
        """One line saying what was passed over in the log at ``path`` ("" if nothing)."""
        parts = []
        if self.count:
            lines = "1 bad line" if self.count == 1 else f"{self.count} bad lines"
            parts.append(f"{path}: skipped {lines} (the first: {self.first[0]})")
        if self.cut is not None:
            parts.append(f"{self.cut}; read the lines before it")
        return "; ".join(parts)


def _passed_over(error: LogFormatError, skipped: SkippedLines | None) -> None:
    """Keep ``error`` in ``skipped`` (a lenient read), or raise it (a strict one)."""
    if skipped is None:
        raise error from None
    skipped.add(error)


def _numbered_lines(path: Path, skipped: SkippedLines | None) -> Iterator[tuple[int, list[str]]]:
    """:func:`_lines`, where a lenient read keeps a break in the gzip data and ends there."""
    try:
        yield from _lines(path)
    except LogFormatError as exc:
        if skipped is None:
            raise
        skipped.cut = exc


@dataclass(frozen=True, slots=True)
class CarmenScan:
    """One laser scan of a log.

    Attributes:
        stamp_s: the log's time stamp [s], a whole number of nanoseconds (CARMEN: the ipc
            stamp; .dat: µs / 1e6).
        ranges_m: (N,) float64 array of float32 ranges [m]; 0 where the device reported no
            echo.
        angles_rad: (N,) float64 beam angles [rad], counter-clockwise from the laser's x axis,
            ``angle_min + i · angle_increment`` (:func:`beam_angles`).
        pose: (x_m, y_m, theta_rad) of the robot in the log's world frame, or None when the
            log has no pose (BreezySLAM).
        max_range_m: ranges ≥ this are "no return" (a float32 value).
        line: 1-based line number in the file.
    """

    stamp_s: float
    ranges_m: np.ndarray
    angles_rad: np.ndarray
    pose: tuple[float, float, float] | None
    max_range_m: float
    line: int


def _gunzip_lines(path: Path) -> Iterator[str]:
    """The text lines of the gzip file ``path`` (members one after another), every whole line
    its data holds: in a file cut short, each line before the cut, then EOFError. Lines end
    at ``\\n``, ``\\r\\n`` or ``\\r``: the newline decoder of a file opened in text mode
    turns each into ``\\n`` (holding back a last ``\\r`` until it knows which it is).

    Raises:
        EOFError: the data ends inside a member.
        zlib.error: not gzip data, or corrupt.
        OSError: the file cannot be read.
    """
    newlines = io.IncrementalNewlineDecoder(None, translate=True)
    with path.open("rb") as f:
        inflate = zlib.decompressobj(GZIP_WBITS)
        inside = False  # a member started and not yet ended
        tail = ""  # the text after the last newline
        while raw := f.read(GZIP_CHUNK):
            while raw:
                if not inside and not (raw := raw.lstrip(b"\0")):
                    break  # zero padding after a member, as gzip(1) allows
                inside = True
                text = newlines.decode(inflate.decompress(raw).decode("ascii", "replace"))
                *lines, tail = (tail + text).split("\n")
                yield from lines
                raw = b""
                if inflate.eof:  # the member ended; another may follow it
                    raw, inside = inflate.unused_data, False
                    inflate = zlib.decompressobj(GZIP_WBITS)
        *lines, tail = (tail + newlines.decode("", final=True)).split("\n")
        yield from lines
        if inside:
            raise EOFError("Compressed file ended before the end-of-stream marker was reached")
        if tail:
            yield tail


def _text_lines(path: Path) -> Iterator[str]:
    if path.suffix == ".gz":
        return _gunzip_lines(path)
    return _plain_lines(path)


def _plain_lines(path: Path) -> Iterator[str]:
    with path.open("r", encoding="ascii", errors="replace") as f:
        yield from f


def _lines(path: Path) -> Iterator[tuple[int, list[str]]]:
    """(1-based line number, tokens) of every non-blank line of the text log ``path``.

    Raises:
        LogFormatError: a ``.gz`` file that is not gzip, or whose data is corrupt or cut
            short (the line where it broke named).
        OSError: the file cannot be opened or read.
    """
    no = 0
    try:
        for no, text in enumerate(_text_lines(path), 1):
            tok = text.split()
            if tok:
                yield no, tok
    except (EOFError, zlib.error) as exc:
        raise LogFormatError(f"{path}:{no + 1}: unreadable gzip data: {exc}") from None


def is_corrected_log(path: str | Path) -> bool:
    """Whether a log's poses are a reference: its file name says it is a *corrected* log
    (``*corrected*``, the naming of the Radish and Freiburg benchmark logs, whose poses are
    the SLAM-corrected ones). A raw log's poses are wheel odometry: no reference."""
    return "corrected" in Path(path).name.lower()


def log_reference(scans: Sequence[CarmenScan]) -> np.ndarray | None:
    """(N, 3) the scans' own poses (x [m], y [m], θ [rad]), or None when there is no scan or
    one has no pose."""
    if not scans or any(s.pose is None for s in scans):
        return None
    return np.array([s.pose for s in scans], dtype=np.float64)


def stamp_s_of_ns(ns: int) -> float:
    """A stamp of ``ns`` nanoseconds in seconds, correctly rounded (``ns / 10**9``), as every
    reader gives it: a decimal text stamp with up to 9 digits after the point reads to the same
    float, and ``round(Fraction(stamp) * 10**9)`` gives nanoseconds that read back to it."""
    return ns / 10**9


def stamp_s_of_text(text: str) -> float:
    """A decimal text stamp [s] rounded to whole nanoseconds (:func:`stamp_s_of_ns`).

    Raises:
        ValueError: ``text`` is not a finite decimal number.
    """
    try:
        return stamp_s_of_ns(int(Decimal(text).scaleb(9).to_integral_value()))
    except (ArithmeticError, ValueError):  # decimal.InvalidOperation, inf/NaN
        raise ValueError(f"bad stamp {text!r}") from None


def float32(value: float) -> float:
    """``value`` rounded to float32, as a LaserScan field holds it."""
    return float(np.float32(value))


def float32_ranges(values: np.ndarray | list[str]) -> np.ndarray:
    """(N,) float64 array of the float32 roundings of ``values`` (parsed as float64 first)."""
    return np.asarray(values, dtype=np.float64).astype(np.float32).astype(np.float64)


def beam_angles(angle_min_rad: float, angle_increment_rad: float, n: int) -> np.ndarray:
    """(n,) beam angles [rad] of a LaserScan: ``angle_min + i · angle_increment``, both rounded
    to float32 first, then summed in float64 — the same for every log format."""
    return float32(angle_min_rad) + np.arange(n) * float32(angle_increment_rad)


def flaser_fov_rad(n: int) -> float:
    """CARMEN's field of view of an old ``FLASER`` line with ``n`` beams [rad]."""
    if n in (181, 361):
        return math.pi
    if n == 180:
        return math.radians(179.0)
    if n == 360:
        return math.radians(179.5)
    return math.pi


def _count(tok: list[str], k: int, what: str) -> int:
    """The count token ``tok[k]``: a whole number ≥ 0."""
    try:
        n = int(tok[k])
    except ValueError:
        raise ValueError(f"{what} count {tok[k]!r} is not a whole number") from None
    if n < 0:
        raise ValueError(f"negative {what} count {n}")
    return n


def _check_length(tok: list[str], tail: int, short: int, what: str) -> None:
    """A line holds ``short`` tokens (up to the ipc stamp) or ``short + 2`` (the host name and
    the logger stamp after it), and the tokens ``tail`` … ``short − 1`` after the values
    (poses, velocities, the stamp) are numbers; else a count disagrees with the values."""
    if len(tok) not in (short, short + 2):
        raise ValueError(f"{what} needs {short} or {short + 2} tokens, got {len(tok)}")
    for t in tok[tail:short]:
        try:
            float(t)
        except ValueError:
            raise ValueError(f"{what}: {t!r} where a number is") from None


def _pose(tok: list[str]) -> tuple[float, float, float]:
    """The three tokens ``tok`` as a finite pose (x [m], y [m], theta [rad])."""
    x, y, th = (float(v) for v in tok)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(th)):
        raise ValueError(f"pose not finite: {' '.join(tok)}")
    return x, y, th


def _flaser(tok: list[str], max_range_m: float, line: int) -> CarmenScan:
    n = _count(tok, 1, "beam")
    _check_length(tok, 2 + n, n + 9, f"FLASER with {n} beams")
    ranges = float32_ranges(tok[2:2 + n])
    x, y, th = _pose(tok[2 + n:5 + n])
    stamp = stamp_s_of_text(tok[8 + n])
    angles = beam_angles(-math.pi / 2, flaser_fov_rad(n) / max(n - 1, 1), n)
    return CarmenScan(stamp, ranges, angles, (x, y, th), float32(max_range_m), line)


def _robotlaser(tok: list[str], line: int) -> CarmenScan:
    start, _fov, res, max_r = (float(v) for v in tok[2:6])
    n = _count(tok, 8, "beam")
    ranges = float32_ranges(tok[9:9 + n])
    k = 9 + n
    m = _count(tok, k, "remission")
    k += 1 + m
    # laser pose (3), robot pose (3), tv rv forward side turn (5), ipc stamp
    _check_length(tok, k, k + 12, f"ROBOTLASER1 with {n} beams, {m} remissions")
    x, y, th = _pose(tok[k + 3:k + 6])
    stamp = stamp_s_of_text(tok[k + 11])
    return CarmenScan(stamp, ranges, beam_angles(start, res, n), (x, y, th), float32(max_r),
                      line)


def read_scans(path: str | Path, skipped: SkippedLines | None = None) -> Iterator[CarmenScan]:
    """The laser scans of CARMEN log ``path`` (plain or ``.gz``), in file order.

    ``PARAM robot_front_laser_max`` sets the FLASER max range (default 81.91 m, SICK's "no
    return"). Other line types are skipped. With ``skipped`` given the read is lenient: a bad
    line costs only itself and a break in the gzip data ends the read, both kept in
    ``skipped``, so that a log cut short or with a garbled line still gives its other scans.

    Raises:
        LogFormatError: (a strict read) a FLASER/ROBOTLASER1 line that cannot be parsed — a
            count that disagrees with the values, a non-finite pose or stamp — a bad
            ``robot_front_laser_max``, or unreadable gzip data (file and line named).
        OSError: the file cannot be read.
    """
    p = Path(path)
    max_range = SICK_MAX_RANGE_M
    for no, tok in _numbered_lines(p, skipped):
        kind = tok[0]
        scan = None
        try:
            if kind == "FLASER":
                scan = _flaser(tok, max_range, no)
            elif kind == "ROBOTLASER1":
                scan = _robotlaser(tok, no)
            elif kind == "PARAM" and len(tok) > 2 and tok[1] == "robot_front_laser_max":
                value = float(tok[2])
                if not (math.isfinite(value) and value > 0):
                    raise ValueError(f"max range must be a number > 0, got {tok[2]!r}")
                max_range = value
        except (ValueError, IndexError) as exc:
            _passed_over(LogFormatError(f"{p}:{no}: bad {kind} line: {exc}"), skipped)
        if scan is not None:
            yield scan


def urg04lx_angles_rad(n: int = URG_BEAMS, first_step: int = URG_FIRST_STEP) -> np.ndarray:
    """(n,) beam angles [rad] of a URG-04LX scan starting at SCIP step ``first_step``
    (:func:`beam_angles`: one step, 2π / 1024, apart)."""
    step = 2 * math.pi / URG_ARES
    return beam_angles((first_step - URG_FRONT_STEP) * step, step, n)


def read_breezyslam(path: str | Path,
                    skipped: SkippedLines | None = None) -> Iterator[CarmenScan]:
    """The scans of a BreezySLAM ``.dat`` file (URG-04LX, 682 beams, mm), in file order;
    ``skipped`` as :func:`read_scans`'s.

    Raises:
        LogFormatError: (a strict read) a line with too few tokens or a non-numeric value, or
            unreadable gzip data (file and line named).
        OSError: the file cannot be read.
    """
    p = Path(path)
    angles = urg04lx_angles_rad()
    angles.setflags(write=False)
    for no, tok in _numbered_lines(p, skipped):
        try:
            if len(tok) < DAT_FIRST_RANGE_TOKEN + URG_BEAMS:
                raise ValueError(f"{len(tok)} tokens, need {DAT_FIRST_RANGE_TOKEN + URG_BEAMS}")
            stamp = stamp_s_of_ns(int(tok[0]) * 1000)
            mm = np.array(tok[DAT_FIRST_RANGE_TOKEN:DAT_FIRST_RANGE_TOKEN + URG_BEAMS],
                          dtype=np.float64)
        except ValueError as exc:
            _passed_over(LogFormatError(f"{p}:{no}: bad scan line: {exc}"), skipped)
            continue
        yield CarmenScan(stamp, float32_ranges(mm * 1e-3), angles, None,
                         float32(URG_MAX_RANGE_M), no)


def read_any(path: str | Path, fmt: str = "carmen",
             skipped: SkippedLines | None = None) -> Iterator[CarmenScan]:
    """Dispatch on ``fmt`` (``carmen`` or ``breezyslam``; ``skipped`` as :func:`read_scans`'s);
    raises ValueError otherwise."""
    if fmt == "carmen":
        return read_scans(path, skipped)
    if fmt == "breezyslam":
        return read_breezyslam(path, skipped)
    raise ValueError(f"unknown log format {fmt!r} (carmen, breezyslam)")
