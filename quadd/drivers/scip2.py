"""Hokuyo SCIP 2.0: the pure codec (no I/O, no clock), shared by the driver and the emulator.

Layers, bytes → replies → data (spec: ``shared/protocols/scip2.md``):

* :func:`checksum`, :func:`encode_int` / :func:`decode_int` (§2, §3: 6-bit characters);
* :class:`ReplyParser` — bytes in, complete verified :class:`Reply` objects out; a reply is the
  lines up to an empty line (§2). Every sum char is verified; a bad reply is dropped and the
  parser resynchronises on the next reply (also when a truncated or garbled reply swallowed the
  start of the next one). Its buffer is capped;
* :func:`decode_values` / :func:`encode_values` — MD/GD/MS/GS data, vectorised with numpy;
  :func:`decode_scan` checks a reply against the :class:`ScanRequest` that asked for it;
* :func:`parse_info` and :class:`Geometry` — VV/PP/II key-value lines and the PP geometry;
* command encoding (:func:`encode_command`, :meth:`ScanRequest.encode`) and decoding
  (:func:`parse_command`, for the emulator).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

LF = 0x0A
#: Every SCIP character encodes 6 bits as value + 0x30 (§3).
CHAR_OFFSET = 0x30
#: Data lines carry at most this many characters before their sum char (§4 GD).
DATA_LINE_CHARS = 64
#: Largest legitimate reply: a UTM-30LX scan with intensity is 1081·6 = 6486 data chars in
#: 102 lines (≈ 6.7 kB); 16 KiB holds that twice over and bounds what garbage can cost us.
MAX_REPLY_BYTES = 16 * 1024
#: Counter wrap of the device's millisecond clock: 4 characters of 6 bits = 24 bits (§5).
DEVICE_TIME_WRAP_MS = 1 << 24

#: An echo line: a command symbol with decimal parameters (or the SCIP2.0 switch), and the
#: optional ``;string`` of at most 16 characters (§2).
_TAG = rb"(?:;[A-Za-z0-9 ._+@]{0,16})?"
ECHO_RE = re.compile(rb"(?:SCIP2\.0|%?[A-Z]{2}[0-9]*)" + _TAG)
_STATUS_RE = re.compile(rb"[0-9A-Z]{2}")
#: Commands whose payload lines are ``KEY:value;S`` info lines (sum excludes the ``;``).
INFO_COMMANDS = frozenset({b"VV", b"PP", b"II"})
#: Commands whose payload is a timestamp line and data lines.
SCAN_COMMANDS = frozenset({b"MD", b"MS", b"GD", b"GS", b"ME"})


class ScipError(ValueError):
    """Bytes or values that are not valid SCIP 2.0 (the message says what is wrong)."""


# -- characters ----------------------------------------------------------------------------------
def checksum(data: bytes) -> int:
    """The sum char (as a byte value 0x30…0x6F) of ``data``: (Σ bytes & 0x3F) + 0x30 (§2)."""
    return (sum(data) & 0x3F) + CHAR_OFFSET


def with_sum(line: bytes) -> bytes:
    """``line`` followed by its sum char."""
    return line + bytes((checksum(line),))


def encode_int(value: int, nchars: int) -> bytes:
    """``value`` in ``nchars`` 6-bit characters, most significant first (§3).

    Raises:
        ScipError: if ``value`` is negative or needs more than ``nchars`` characters.
    """
    if not 0 <= value < 1 << (6 * nchars):
        raise ScipError(f"{value} does not fit in {nchars} SCIP characters")
    return bytes(((value >> (6 * (nchars - 1 - i))) & 0x3F) + CHAR_OFFSET for i in range(nchars))


def decode_int(chars: bytes) -> int:
    """The value of SCIP characters ``chars`` (§3).

    Raises:
        ScipError: on a character outside 0x30…0x6F.
    """
    v = 0
    for c in chars:
        if not CHAR_OFFSET <= c < CHAR_OFFSET + 64:
            raise ScipError(f"byte 0x{c:02x} is not a SCIP data character")
        v = (v << 6) | (c - CHAR_OFFSET)
    return v


def encode_values(values: np.ndarray, nchars: int) -> bytes:
    """Data values (N,) ints ≥ 0 as N·``nchars`` characters, without line breaks.

    Raises:
        ScipError: if a value is negative or too large for ``nchars`` characters.
    """
    v = np.asarray(values, dtype=np.int64).ravel()
    if v.size and (v.min() < 0 or v.max() >= 1 << (6 * nchars)):
        raise ScipError(f"data value out of range for {nchars}-char encoding")
    shifts = np.arange(nchars - 1, -1, -1, dtype=np.int64) * 6
    chars = ((v[:, None] >> shifts) & 0x3F) + CHAR_OFFSET
    return chars.astype(np.uint8).tobytes()


def decode_values(data: bytes, nchars: int) -> np.ndarray:
    """Concatenated data characters → (len/nchars,) uint32 values (§3), vectorised.

    Raises:
        ScipError: if the length is not a multiple of ``nchars`` or a byte is out of range.
    """
    if len(data) % nchars:
        raise ScipError(f"{len(data)} data chars is not a multiple of {nchars}")
    raw = np.frombuffer(data, dtype=np.uint8)
    digits = raw.reshape(-1, nchars).astype(np.uint32) - CHAR_OFFSET
    if digits.size and int(digits.max()) > 0x3F:  # uint32 wraps bytes < 0x30 to huge values
        raise ScipError("byte out of the SCIP data character range")
    out = digits[:, 0].copy()
    for i in range(1, nchars):
        out <<= 6
        out |= digits[:, i]
    return out


def split_data_lines(data: bytes) -> list[bytes]:
    """Data characters cut into lines of 64, each with its sum char (no LF)."""
    return [with_sum(data[i:i + DATA_LINE_CHARS]) for i in range(0, len(data), DATA_LINE_CHARS)]


# -- replies -------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Reply:
    """One verified sensor reply.

    Attributes:
        echo: the echo line (the command as the sensor copied it, including ``;string``).
        status: the status characters (``b"00"``, ``b"99"``, … or ``b"0"`` for SCIP2.0).
        lines: payload lines without their sum char (info lines also without the ``;``).
    """

    echo: bytes
    status: bytes
    lines: tuple[bytes, ...]

    @property
    def command(self) -> bytes:
        """The command symbol: first two characters of the echo (``SCIP2.0`` for the switch)."""
        return self.echo if self.echo.startswith(b"SCIP2.0") else self.echo[:2]


def encode_reply(echo: bytes, status: bytes, lines: list[bytes] | tuple[bytes, ...] = (),
                 info: bool = False) -> bytes:
    """The bytes of a reply (what the sensor sends), sums computed.

    Args:
        echo: the echo line; status: status chars (a 1-char status is sent without sum);
        lines: payload lines without sums; info: sums of ``KEY:value;S`` info lines.
    """
    out = [echo, status if len(status) == 1 else with_sum(status)]
    out += [line + b";" + bytes((checksum(line),)) if info else with_sum(line) for line in lines]
    return b"\n".join(out) + b"\n\n"


class ReplyParser:
    """Incremental reply parser: ``feed(bytes) -> list[Reply]``.

    Counters (read them, never reset them):
        replies: replies accepted.
        checksum_errors: replies dropped because a sum char was wrong.
        malformed: replies dropped for their shape (bad echo/status line, bad characters).
        resyncs: times the parser regained sync: the first good reply after dropped bytes.
        overflows: times the buffer cap was hit (its content dropped).
    """

    def __init__(self, max_bytes: int = MAX_REPLY_BYTES) -> None:
        self.max_bytes = max_bytes
        self._buf = bytearray()
        self._scanned = 0  # bytes of _buf already searched for the empty line
        self._synced = True
        self.replies = 0
        self.checksum_errors = 0
        self.malformed = 0
        self.resyncs = 0
        self.overflows = 0

    @property
    def buffered(self) -> int:
        """Bytes held waiting for the end of a reply (≤ ``max_bytes``)."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget buffered bytes (a new connection); counters are kept."""
        self._buf.clear()
        self._scanned = 0

    def feed(self, data: bytes) -> list[Reply]:
        """Add received bytes; return the replies completed by them, oldest first."""
        buf = self._buf
        buf += data
        out: list[Reply] = []
        while True:
            # leading LFs belong to no reply (a stray empty line): skip them
            if buf[:1] == b"\n":
                n = len(buf) - len(buf.lstrip(b"\n"))
                del buf[:n]
                self._scanned = 0
                self._synced = False
            end = buf.find(b"\n\n", max(0, self._scanned - 1))
            if end < 0:
                self._scanned = len(buf)
                if len(buf) > self.max_bytes:
                    # no reply is this long: drop all but the last partial line, which may be
                    # the echo of the next reply
                    cut = buf.rfind(b"\n") + 1 or len(buf)
                    del buf[:cut]
                    if len(buf) > self.max_bytes:  # that partial line alone is too long
                        buf.clear()
                    self._scanned = len(buf)
                    self.overflows += 1
                    self._synced = False
                return out
            chunk = bytes(buf[:end])
            del buf[:end + 2]
            self._scanned = 0
            self._take(chunk.split(b"\n"), out)

    # -- one chunk (the lines before an empty line) ----------------------------------------------
    def _take(self, lines: list[bytes], out: list[Reply]) -> None:
        reply, why = _verify(lines)
        if reply is None:
            if why == "checksum":
                self.checksum_errors += 1
            else:
                self.malformed += 1
            self._synced = False
            reply = _recover(lines)
            if reply is None:
                return
        if not self._synced:
            self.resyncs += 1
            self._synced = True
        self.replies += 1
        out.append(reply)


def _verify(lines: list[bytes]) -> tuple[Reply | None, str]:
    """A reply from its lines, or (None, "checksum" | "malformed")."""
    if len(lines) < 2 or not ECHO_RE.fullmatch(lines[0]):
        return None, "malformed"
    echo, st = lines[0], lines[1]
    if len(st) == 1 and echo.startswith(b"SCIP2.0"):
        status = st  # the mode switch answers with one status char and no sum (§4)
        if not st.isdigit():
            return None, "malformed"
    else:
        if len(st) != 3 or not _STATUS_RE.fullmatch(st, 0, 2):
            return None, "malformed"
        if checksum(st[:2]) != st[2]:
            return None, "checksum"
        status = st[:2]
    body_lines = lines[2:]
    if not body_lines:
        return Reply(bytes(echo), bytes(status), ()), ""
    blob = b"".join(body_lines)
    if not _printable(blob):
        return None, "malformed"
    if echo[:2] in INFO_COMMANDS:
        payload = []
        for line in body_lines:
            if len(line) < 3 or line[-2] != 0x3B:  # KEY:value;S — the sum excludes the ';'
                return None, "malformed"
            if checksum(line[:-2]) != line[-1]:
                return None, "checksum"
            payload.append(line[:-2])
        return Reply(bytes(echo), bytes(status), tuple(payload)), ""
    lens = [len(x) for x in body_lines]
    if min(lens) < 2:
        return None, "malformed"
    if not _sums_ok(lens, blob):
        return None, "checksum"
    if echo[:2] in SCAN_COMMANDS and not _scan_shaped(lens):
        # a lost empty line glues the next reply onto this one; its short lines show it
        return None, "malformed"
    return Reply(bytes(echo), bytes(status), tuple([x[:-1] for x in body_lines])), ""


def _scan_shaped(lens: list[int]) -> bool:
    """Scan payload line lengths (sum char included): a 4-char timestamp, then data lines of
    64 chars, the last one 1…64 (§4)."""
    full = DATA_LINE_CHARS + 1
    return (len(lens) >= 2 and lens[0] == 5 and lens[1:-1].count(full) == len(lens) - 2
            and 2 <= lens[-1] <= full)


def _sums_ok(lens: list[int], blob: bytes) -> bool:
    """Whether the last byte of every line (lengths ``lens`` ≥ 2, concatenated in ``blob``) is
    the sum of the bytes before it. Vectorised: a 1081-beam scan has 52 lines."""
    arr = np.frombuffer(blob, dtype=np.uint8)
    ends = np.cumsum(lens)
    last = arr[ends - 1]
    totals = np.add.reduceat(arr, ends - np.asarray(lens), dtype=np.int64)
    return bool(np.array_equal(((totals - last) & 0x3F) + CHAR_OFFSET, last))


def _printable(b: bytes) -> bool:
    # every byte of a reply except LF is printable ASCII (§1)
    return not b.translate(None, _PRINTABLE_BYTES)


_PRINTABLE_BYTES = bytes(range(0x20, 0x7F))


def _recover(lines: list[bytes]) -> Reply | None:
    """The newest complete reply hidden in a dropped chunk, if any.

    A truncated or garbled reply loses its empty line, so the next reply's lines follow its own
    (its echo possibly glued to the tail of a cut line). Look for a valid status line whose
    preceding line *ends* in an echo, and verify from there; the earliest candidate wins.
    """
    for j in range(1, len(lines)):
        st = lines[j]
        if not (len(st) == 3 and _STATUS_RE.fullmatch(st, 0, 2) and checksum(st[:2]) == st[2]):
            continue
        prev = lines[j - 1]
        for start in _echo_starts(prev):
            if j == 1 and start == 0:
                continue  # the whole chunk as it came: already rejected
            reply, _ = _verify([prev[start:], *lines[j:]])
            if reply is not None:
                return reply
    return None


def _echo_starts(line: bytes) -> list[int]:
    """Where an echo may start in ``line`` such that it runs to the line's end, untagged
    echoes first: data characters include ``;`` and capitals, so cut data glued to an echo
    can pass for a ``;string`` tag (``…IE1;6MD0044072501000``); an untagged echo is unique."""
    starts = [i for i in range(len(line)) if ECHO_RE.fullmatch(line, i)]
    return sorted(starts, key=lambda i: (b";" in line[i:], -i))


# -- information lines and geometry --------------------------------------------------------------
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
        g = cls(info.get("MODL", ""), vals["DMIN"], vals["DMAX"], vals["ARES"], vals["AMIN"],
                vals["AMAX"], vals["AFRT"], vals["SCAN"])
        if not (g.ares > 0 and g.scan_rpm > 0 and 0 <= g.amin <= g.amax and g.dmin_mm < g.dmax_mm):
            raise ScipError(f"inconsistent PP geometry: {g}")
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


# -- commands ------------------------------------------------------------------------------------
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
        if self.command not in ("MD", "MS", "GD", "GS", "ME"):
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
        return self.command[0] == "M"

    @property
    def n_values(self) -> int:
        """Values per scan: ceil((end − start + 1) / cluster) (§5)."""
        return -(-(self.end - self.start + 1) // max(1, self.cluster))

    def params(self, remaining: int | None = None) -> str:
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
    if len(lines) < 1 or len(lines[0]) != 4:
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
    lines = [encode_int(timestamp_ms % DEVICE_TIME_WRAP_MS, 4)]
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


def split_commands(buf: bytearray) -> list[bytes]:
    """Remove and return complete command lines from ``buf`` (terminators LF, CR or CR LF)."""
    out = []
    while True:
        i = min((p for p in (buf.find(b"\n"), buf.find(b"\r")) if p >= 0), default=-1)
        if i < 0:
            return out
        line = bytes(buf[:i])
        n = 2 if buf[i:i + 2] == b"\r\n" else 1
        del buf[:i + n]
        if line:
            out.append(line)
