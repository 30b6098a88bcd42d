"""SCIP 2.0 framing: bytes ⇄ verified replies (``protocols/scip2.md`` §2).

A sensor reply is LF-terminated lines ending in an empty line::

    <echo>LF                  the host's command line, copied (no sum)
    <status(2)><sum>LF        e.g. ``00P``; the SCIP2.0 switch answers ``0`` without a sum
    [<payload line><sum>LF]…  info lines are ``KEY:value;<sum>`` (the sum excludes ``;``)
    LF

:class:`ReplyParser` takes bytes in any split and returns complete replies whose every sum char
checks out. A bad reply is dropped and counted; the parser resynchronises on the next reply,
also when a truncated or garbled reply swallowed the start of the next one. Its buffer is
capped. A reply must have the payload its command has (none for ``BM``, ``QT``, ``TM0`` …, one
time line for ``TM1``), so a reply whose empty line was lost cannot absorb the next one. A
parser built with ``tagged=False`` (a host that never sends a ``;string``) takes no echo with a
tag: after a reply cut inside its echo line, the next command's echo glued to the rest of that
line (``BM;t`` + ``TM1``) is found as the echo it is; a parser that takes tags cannot tell
``BM;`` + ``QT`` from the tag ``QT`` and reads a tagged ``BM`` reply there.
:func:`encode_reply` is the inverse (the emulator's side); :func:`split_commands` cuts the
host's command lines (LF, CR or CR LF terminated) for the emulator.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from quadd.drivers.scip2.chars import (
    CHAR_MASK,
    CHAR_OFFSET,
    DATA_LINE_CHARS,
    TIMESTAMP_CHARS,
    checksum,
    with_sum,
)

#: Largest legitimate reply: a UTM-30LX scan with intensity is 1081·6 = 6486 data chars in
#: 102 lines (≈ 6.7 kB); 16 KiB holds that twice over and bounds what garbage can cost us.
MAX_REPLY_BYTES = 16 * 1024

#: An echo line: a command symbol with decimal parameters (or the SCIP2.0 switch), and the
#: optional ``;string`` of at most 16 characters (§2).
_TAG = rb"(?:;[A-Za-z0-9 ._+@]{0,16})?"
ECHO_RE = re.compile(rb"(?:SCIP2\.0|%?[A-Z]{2}[0-9]*)" + _TAG)
_STATUS_RE = re.compile(rb"[0-9A-Z]{2}")
#: Commands whose payload lines are ``KEY:value;S`` info lines (sum excludes the ``;``).
INFO_COMMANDS = frozenset({b"VV", b"PP", b"II"})
#: Commands whose payload is a timestamp line and data lines.
SCAN_COMMANDS = frozenset({b"MD", b"MS", b"GD", b"GS", b"ME"})
#: Length of a scan's timestamp line: its characters and the sum char.
TIMESTAMP_LINE_LEN = TIMESTAMP_CHARS + 1
#: Echo (without tag) → payload lines its reply has (§4): these have none.
_NO_PAYLOAD = frozenset({b"BM", b"QT", b"RS", b"RT", b"CR", b"HS", b"SS", b"RB", b"TM0",
                         b"TM2", b"SCIP2.0"})
_UNTAGGED_ECHO_RE = re.compile(rb"(?:SCIP2\.0|%?[A-Z]{2}[0-9]*)")
_SEMICOLON = 0x3B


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

    def __init__(self, max_bytes: int = MAX_REPLY_BYTES, tagged: bool = True) -> None:
        self.max_bytes = max_bytes
        self.tagged = tagged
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
            # resume the search one byte early: the last byte scanned may be the first LF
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
        reply, why = _verify(lines, self.tagged)
        if reply is None:
            if why == "checksum":
                self.checksum_errors += 1
            else:
                self.malformed += 1
            self._synced = False
            reply = _recover(lines, self.tagged)
            if reply is None:
                return
        if not self._synced:
            self.resyncs += 1
            self._synced = True
        self.replies += 1
        out.append(reply)


def _verify(lines: list[bytes], tagged: bool = True) -> tuple[Reply | None, str]:
    """The reply in ``lines`` (one chunk: the bytes before an empty line, split at LF), or
    ``(None, why)``: ``"checksum"`` when a sum char is wrong, ``"malformed"`` for the shape."""
    echo_re = ECHO_RE if tagged else _UNTAGGED_ECHO_RE
    if len(lines) < 2 or not echo_re.fullmatch(lines[0]):
        return None, "malformed"
    reply, why = _verify_body(lines)
    if reply is not None and not _payload_fits(reply):
        return None, "malformed"
    return reply, why


def _payload_fits(reply: Reply) -> bool:
    """Whether the reply has the payload lines its command's reply has (§4)."""
    base = reply.echo.split(b";", 1)[0]
    if base in _NO_PAYLOAD:
        return not reply.lines
    if base == b"TM1":
        return (reply.lines == () if reply.status != b"00"
                else len(reply.lines) == 1 and len(reply.lines[0]) == TIMESTAMP_CHARS)
    return True


def _verify_body(lines: list[bytes]) -> tuple[Reply | None, str]:
    """:func:`_verify` after the echo line's shape was checked."""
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
            if len(line) < 3 or line[-2] != _SEMICOLON:  # KEY:value;S — the sum excludes the ';'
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
    return (len(lens) >= 2 and lens[0] == TIMESTAMP_LINE_LEN
            and lens[1:-1].count(full) == len(lens) - 2 and 2 <= lens[-1] <= full)


def _sums_ok(lens: list[int], blob: bytes) -> bool:
    """Whether the last byte of every line (lengths ``lens`` ≥ 2, concatenated in ``blob``) is
    the sum of the bytes before it. Vectorised: a 1081-beam scan has 52 lines."""
    arr = np.frombuffer(blob, dtype=np.uint8)
    ends = np.cumsum(lens)
    last = arr[ends - 1]
    totals = np.add.reduceat(arr, ends - np.asarray(lens), dtype=np.int64)
    return bool(np.array_equal(((totals - last) & CHAR_MASK) + CHAR_OFFSET, last))


#: Every byte of a reply except LF is printable ASCII (§1): deleting these leaves nothing.
_PRINTABLE_BYTES = bytes(range(0x20, 0x7F))


def _printable(b: bytes) -> bool:
    """Whether ``b`` (a reply without its LFs) is all printable ASCII."""
    return not b.translate(None, _PRINTABLE_BYTES)


def _recover(lines: list[bytes], tagged: bool = True) -> Reply | None:
    """The complete reply that ends a dropped chunk, if any.

    A truncated or garbled reply loses its empty line, so the next reply's lines follow its own
    (its echo possibly glued to the tail of a cut line). Look for a valid status line (the
    SCIP2.0 switch's one digit included) whose preceding line *ends* in an echo, and verify
    from there; the earliest candidate wins.
    """
    for j in range(1, len(lines)):
        st = lines[j]
        if not ((len(st) == 3 and _STATUS_RE.fullmatch(st, 0, 2) and checksum(st[:2]) == st[2])
                or (len(st) == 1 and st.isdigit())):
            continue
        prev = lines[j - 1]
        for start in _echo_starts(prev, tagged):
            if j == 1 and start == 0:
                continue  # the whole chunk as it came: already rejected
            reply, _ = _verify([prev[start:], *lines[j:]], tagged)
            if reply is not None:
                return reply
    return None


def _echo_starts(line: bytes, tagged: bool = True) -> list[int]:
    """Where an echo may start in ``line`` such that it runs to the line's end, untagged
    echoes first: data characters include ``;`` and capitals, so cut data glued to an echo
    can pass for a ``;string`` tag (``…IE1;6MD0044072501000``); an untagged echo is unique."""
    echo_re = ECHO_RE if tagged else _UNTAGGED_ECHO_RE
    starts = [i for i in range(len(line)) if echo_re.fullmatch(line, i)]
    return sorted(starts, key=lambda i: (b";" in line[i:], -i))


def split_commands(buf: bytearray) -> list[bytes]:
    """Remove and return complete command lines from ``buf`` (terminators LF, CR or CR LF)."""
    out: list[bytes] = []
    while True:
        i = min((p for p in (buf.find(b"\n"), buf.find(b"\r")) if p >= 0), default=-1)
        if i < 0:
            return out
        line = bytes(buf[:i])
        n = 2 if buf[i:i + 2] == b"\r\n" else 1
        del buf[:i + n]
        if line:
            out.append(line)
