"""SCIP 2.0 payloads: what a reply means, how a command is written (``scip2.md`` §4, §5).

* :func:`parse_info` and :class:`Geometry` — the ``KEY:value`` lines of VV/PP/II and the PP
  measurement geometry (step angles, scan period);
* :func:`encode_command` and :class:`ScanRequest` — the host's command lines; :func:`parse_command`
  reads them back (the emulator's side);
* :func:`decode_scan` — a GD/GS/MD/MS/ME reply checked against the :class:`ScanRequest` that asked
  for it, its values decoded; :func:`encode_scan` is the inverse.

A scan reply's payload (after the echo and status lines)::

    <timestamp: 4 chars><sum>LF          device time of step 0 [ms], wraps at 2^24
    <64 data chars><sum>LF …             the values' characters, cut every 64
    <1…64 data chars><sum>LF

Replies come from :class:`~quadd.drivers.scip2.framing.ReplyParser` with their sums verified.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from quadd.drivers.scip2.chars import (
    DATA_LINE_CHARS,
    TIMESTAMP_CHARS,
    ScipError,
    decode_int,
    decode_values,
    encode_int,
    encode_values,
    split_data_lines,
    with_sum,
)
from quadd.drivers.scip2.framing import ECHO_RE, Reply

#: Counter wrap of the device's millisecond clock: 4 characters of 6 bits = 24 bits (§5).
DEVICE_TIME_WRAP_MS = 1 << (6 * TIMESTAMP_CHARS)
#: The scan commands as :class:`ScanRequest` names them (``ME``: MD with intensities).
SCAN_COMMAND_NAMES = ("MD", "MS", "GD", "GS", "ME")


#: What a Hokuyo's PP values can be (§4: URG-04LX 20/5600 mm, 1024 steps, 600 rpm; UTM-30LX
#: 23/60000 mm, 1440 steps, 2400 rpm), with room for the rest of the family. The line sum
#: cannot see every corruption (bits 6–7, a repeated run of characters), so a value outside
#: these is refused rather than used.
PP_BOUNDS: dict[str, tuple[int, int]] = {
    "DMIN": (1, 1000), "DMAX": (500, 120_000), "ARES": (256, 8192), "AMIN": (0, 8191),
    "AMAX": (0, 8191), "AFRT": (0, 8191), "SCAN": (60, 6000)}
#: The VV keys a SCIP 2.0 sensor reports (§4).
VV_KEYS = ("VEND", "PROD", "FIRM", "PROT", "SERI")
#: The II keys (§4) and the longest value we accept.
II_KEYS = ("MODL", "LASR", "SCSP", "MESM", "SBPS", "TIME", "STAT")
MAX_INFO_VALUE = 128
_II_TIME_RE = re.compile(r"[0-9A-Fa-f]{6,8}")
_II_BPS_RE = re.compile(r"(\d{3,7})\s*\[?bps")


def check_version(info: dict[str, str]) -> dict[str, str]:
    """The VV lines, checked: every key of :data:`VV_KEYS` present, ``PROT`` a SCIP 2.0, values
    of sane length. Raises ScipError naming what is wrong."""
    _check_keys("VV", info, VV_KEYS)
    if "SCIP 2.0" not in info["PROT"] and "SCIP2.0" not in info["PROT"]:
        raise ScipError(f"VV PROT is {info['PROT']!r}, not SCIP 2.0")
    return info


@dataclass(frozen=True, slots=True)
class SensorState:
    """The II reply: laser on, device time [ms], serial bit rate [bit/s] (0 = not given, on
    USB), and the raw lines."""

    laser_on: bool
    time_ms: int
    bitrate: int
    info: dict[str, str]


def parse_state(info: dict[str, str]) -> SensorState:
    """The II lines, checked: every key of :data:`II_KEYS`, ``LASR`` ON/OFF, ``TIME`` 6–8 hex
    digits. Raises ScipError naming what is wrong."""
    _check_keys("II", info, II_KEYS)
    lasr = info["LASR"].strip().upper()
    if lasr not in ("ON", "OFF"):
        raise ScipError(f"II LASR is {info['LASR']!r}, not ON or OFF")
    if not _II_TIME_RE.fullmatch(info["TIME"].strip()):
        raise ScipError(f"II TIME is {info['TIME']!r}, not 6 hex digits")
    m = _II_BPS_RE.search(info["SBPS"])
    return SensorState(lasr == "ON", int(info["TIME"].strip(), 16), int(m.group(1)) if m else 0,
                       info)


def _check_keys(what: str, info: dict[str, str], keys: tuple[str, ...]) -> None:
    missing = [k for k in keys if k not in info]
    if missing:
        raise ScipError(f"{what} reply lacks {', '.join(missing)}")
    long = [k for k, v in info.items() if len(v) > MAX_INFO_VALUE]
    if long:
        raise ScipError(f"{what} value of {long[0]} longer than {MAX_INFO_VALUE} characters")


def parse_info(reply: Reply) -> dict[str, str]:
    """The ``KEY:value`` lines of a VV/PP/II reply as a dict.

    Raises:
        ScipError: if the status is not ``00`` or a line has no ``:``.
    """
    if reply.status != b"00":
        raise ScipError(f"{reply.command.decode()} failed with status {reply.status.decode()}")
    out = {}
    for line in reply.lines:
        key, sep, value = line.partition(b":")
        if not sep:
            raise ScipError(f"info line without ':': {line!r}")
        out[key.decode("ascii")] = value.decode("ascii")
    return out


@dataclass(frozen=True, slots=True)
class Geometry:
    """The PP parameters (§4, §5).

    Attributes:
        model: MODL string; dmin_mm, dmax_mm: valid range [mm]; ares: steps per 360°;
        amin, amax: first and last measurable step; afrt: front step (angle 0);
        scan_rpm: motor speed [rev/min].
    """

    model: str
    dmin_mm: int
    dmax_mm: int
    ares: int
    amin: int
    amax: int
    afrt: int
    scan_rpm: int

    @classmethod
    def from_info(cls, info: dict[str, str]) -> Geometry:
        """From parsed PP lines. Raises ScipError naming a missing or bad key."""
        vals = {}
        for key in ("DMIN", "DMAX", "ARES", "AMIN", "AMAX", "AFRT", "SCAN"):
            raw = info.get(key)
            if raw is None or not raw.strip().isdigit():
                raise ScipError(f"PP reply lacks a numeric {key}: {raw!r}")
            vals[key] = int(raw)
        for key, (lo, hi) in PP_BOUNDS.items():
            if not lo <= vals[key] <= hi:
                raise ScipError(f"implausible PP {key}:{vals[key]} (a Hokuyo reports {lo}…{hi}; "
                                "a corrupt reply?)")
        g = cls(info.get("MODL", ""), vals["DMIN"], vals["DMAX"], vals["ARES"], vals["AMIN"],
                vals["AMAX"], vals["AFRT"], vals["SCAN"])
        if not (g.amin <= g.afrt <= g.amax < g.ares and g.dmin_mm < g.dmax_mm):
            raise ScipError(f"inconsistent PP geometry (needs AMIN ≤ AFRT ≤ AMAX < ARES and "
                            f"DMIN < DMAX): {g}")
        return g

    def info_lines(self) -> list[bytes]:
        """The PP payload lines (without sums) in the device's order."""
        pairs = [("MODL", self.model), ("DMIN", self.dmin_mm), ("DMAX", self.dmax_mm),
                 ("ARES", self.ares), ("AMIN", self.amin), ("AMAX", self.amax),
                 ("AFRT", self.afrt), ("SCAN", self.scan_rpm)]
        return [f"{k}:{v}".encode("ascii") for k, v in pairs]

    @property
    def scan_period_s(self) -> float:
        """One motor revolution [s]."""
        return 60.0 / self.scan_rpm

    @property
    def step_time_s(self) -> float:
        """Time between adjacent steps [s] (§5)."""
        return self.scan_period_s / self.ares

    def step_angle_rad(self, steps: np.ndarray) -> np.ndarray:
        """Angle [rad] CCW from the front of each step (§5)."""
        return (np.asarray(steps, dtype=np.float64) - self.afrt) * (2.0 * math.pi / self.ares)

    def beam_steps(self, start: int, end: int, cluster: int) -> np.ndarray:
        """(N,) float64 centre step of each output value of a ``start…end`` request."""
        c = max(1, cluster)
        first = np.arange(start, end + 1, c, dtype=np.float64)
        last = np.minimum(first + c - 1, end)
        return (first + last) / 2.0


def encode_command(symbol: str, params: str = "", tag: str = "") -> bytes:
    """``symbol + params [;tag] LF``.

    Raises:
        ScipError: on a tag over 16 characters or with characters SCIP does not allow.
    """
    line = (symbol + params).encode("ascii")
    if tag:
        line += b";" + tag.encode("ascii")
    if not ECHO_RE.fullmatch(line):
        raise ScipError(f"not a valid SCIP command line: {line!r}")
    return line + b"\n"


@dataclass(frozen=True, slots=True)
class ScanRequest:
    """A GD/GS/MD/MS request (§4).

    Attributes:
        command: ``MD``, ``MS``, ``GD``, ``GS`` or ``ME`` (MD with an intensity value after
        each range: UTM-30LX); start, end: step range; cluster: steps per
        value (0 or 1 = none); interval: scans skipped between outputs (MD/MS);
        count: scans wanted (MD/MS; 0 = until QT); tag: the optional ``;string``.
    """

    command: str
    start: int
    end: int
    cluster: int = 1
    interval: int = 0
    count: int = 0
    tag: str = ""

    def __post_init__(self) -> None:
        if self.command not in SCAN_COMMAND_NAMES:
            raise ScipError(f"not a scan command: {self.command!r}")
        if not (0 <= self.start <= self.end <= 9999 and 0 <= self.cluster <= 99
                and 0 <= self.interval <= 9 and 0 <= self.count <= 99):
            raise ScipError(f"scan request out of range: {self}")

    @property
    def nchars(self) -> int:
        """Characters per value: 3 for MD/GD, 2 for MS/GS."""
        return 2 if self.command[1] == "S" else 3

    @property
    def per_step(self) -> int:
        """Values per output step: 2 (range, intensity) for ME, else 1."""
        return 2 if self.command == "ME" else 1

    @property
    def continuous(self) -> bool:
        """MD/MS/ME stream scans (status 99 frames); GD/GS answer once."""
        return self.command[0] == "M"

    @property
    def n_values(self) -> int:
        """Values per scan: ceil((end − start + 1) / cluster) (§5)."""
        return -(-(self.end - self.start + 1) // max(1, self.cluster))

    def params(self, remaining: int | None = None) -> str:
        """The decimal parameter fields: start(4) end(4) cluster(2) [interval(1) count(2)]
        (§4); ``remaining`` replaces the count (the echo of a streamed frame)."""
        p = f"{self.start:04d}{self.end:04d}{self.cluster:02d}"
        if self.continuous:
            p += f"{self.interval:01d}{self.count if remaining is None else remaining:02d}"
        return p

    def echo(self, remaining: int | None = None) -> bytes:
        """The echo line (a scan frame's echo carries the ``remaining`` count)."""
        line = (self.command + self.params(remaining)).encode("ascii")
        return line + (b";" + self.tag.encode("ascii") if self.tag else b"")

    def encode(self) -> bytes:
        """The command bytes to send."""
        return encode_command(self.command, self.params(), self.tag)


@dataclass(frozen=True, slots=True)
class ScanData:
    """One decoded scan: device time of step 0 [ms, 24 bit], values (N·per_step,) uint32
    [mm or error codes below DMIN; ME interleaves range, intensity], and the remaining-scan
    count from the echo (MD/MS/ME)."""

    timestamp_ms: int
    values: np.ndarray
    remaining: int


def decode_scan(reply: Reply, request: ScanRequest) -> ScanData:
    """The scan in ``reply``, checked against the ``request`` it answers.

    Raises:
        ScipError: the reply is not a scan frame of ``request`` (echo, status, number of
            values, characters).
    """
    echo = reply.echo
    if request.continuous:
        head = (request.command + request.params()[:-2]).encode("ascii")
        tail = echo[len(head) + 2:]
        rem_raw = echo[len(head):len(head) + 2]
        if not (echo.startswith(head) and rem_raw.isdigit()
                and tail == (b";" + request.tag.encode("ascii") if request.tag else b"")):
            raise ScipError(f"echo {echo!r} does not answer {request.echo()!r}")
        remaining = int(rem_raw)
        if (remaining != 0) if request.count == 0 else remaining >= request.count:
            raise ScipError(f"remaining count {remaining} impossible for {request.echo()!r}")
        want_status = b"99"
    else:
        if echo != request.echo():
            raise ScipError(f"echo {echo!r} does not answer {request.echo()!r}")
        remaining = 0
        want_status = b"00"
    if reply.status != want_status:
        raise ScipError(f"scan status {reply.status!r}, expected {want_status!r}")
    lines = reply.lines
    if len(lines) < 1 or len(lines[0]) != TIMESTAMP_CHARS:
        raise ScipError("scan without a 4-char timestamp line")
    data_lines = lines[1:]
    lens = [len(x) for x in data_lines]
    if lens[:-1].count(DATA_LINE_CHARS) != len(lens) - 1 or (
            lens and not 0 < lens[-1] <= DATA_LINE_CHARS):
        raise ScipError("data lines of the wrong length")
    data = b"".join(data_lines)
    want = request.n_values * request.nchars * request.per_step
    if len(data) != want:
        raise ScipError(f"{len(data)} data chars, expected {want}")
    return ScanData(decode_int(lines[0]), decode_values(data, request.nchars), remaining)


def encode_scan(request: ScanRequest, timestamp_ms: int, values: np.ndarray,
                remaining: int = 0, status: bytes | None = None) -> bytes:
    """The bytes of a scan frame for ``request`` (what the emulator sends)."""
    st = status or (b"99" if request.continuous else b"00")
    data = encode_values(values, request.nchars)
    lines = [encode_int(timestamp_ms % DEVICE_TIME_WRAP_MS, TIMESTAMP_CHARS)]
    body = b"\n".join([request.echo(remaining if request.continuous else None), with_sum(st),
                       *(with_sum(x) for x in lines), *split_data_lines(data)])
    return body + b"\n\n"


@dataclass(frozen=True, slots=True)
class Command:
    """A host command as the emulator reads it: the line, its symbol, params and tag."""

    line: bytes
    symbol: str
    params: str
    tag: str


#: A host command line: symbol (or the SCIP2.0 switch), parameters, optional ``;tag``. Looser
#: than :data:`ECHO_RE` so that the emulator can answer a bad parameter with an error status.
_CMD_RE = re.compile(rb"(SCIP2\.0|%?[A-Z]{2})([^;]*)(?:;(.*))?")


def parse_command(line: bytes) -> Command:
    """One host command line (terminator removed).

    Raises:
        ScipError: if the line does not start with a command symbol.
    """
    m = _CMD_RE.fullmatch(line)
    if m is None:
        raise ScipError(f"not a command: {line!r}")
    return Command(line, m.group(1).decode("ascii"), m.group(2).decode("ascii", "replace"),
                   (m.group(3) or b"").decode("ascii", "replace"))
