"""Authentication of the inbound channel: key files, HMAC framing, anti-replay.

An inbound datagram is ``body || tag``:

* ``body`` — msgpack array ``[sender_id: str, seq: int, sent_at: float, record: bin]``, where
  ``record`` is a codec record (:mod:`quadd.link.codec`) and ``sent_at`` [s] is the sender's
  clock reading, which must share the vehicle clock's time base;
* ``tag`` — the 32-byte HMAC-SHA256 of ``body`` under the shared key.

The receiver checks, in this order and cheapest first: size, tag (constant-time), body layout,
``sent_at`` within ``±window_s`` of its own clock, and ``seq`` strictly above the last accepted
``seq`` of that sender. The key file holds the key as hex on one line and must not be readable
by group or others. Pure code except :func:`load_key`/:func:`write_key`.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import os
import secrets
import stat
from pathlib import Path

import msgpack

from quadd.config.schema import ConfigError

TAG_BYTES = 32  # HMAC-SHA256
KEY_BYTES = 32  # 256-bit keys from `quadd keygen`
#: Shortest key accepted from a file: below 128 bits a key can be brute-forced.
MIN_KEY_BYTES = 16
#: Longest sender id: keeps per-sender state small and logs readable.
MAX_SENDER_ID = 64
#: Senders remembered: only authenticated datagrams create state, so this only bounds what a
#: key holder can make us keep.
MAX_SENDERS = 64


class KeyFileError(ConfigError):
    """The key file is missing, unreadable, malformed, or readable by others."""

    def __init__(self, why: str) -> None:
        super().__init__("link.key_file", why)


class Reject(Exception):  # a verdict on a datagram, not an error of the program
    """An inbound datagram refused; ``reason`` names the counter it is counted in."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


# -- key files ------------------------------------------------------------------------------------
def load_key(path: str | os.PathLike[str]) -> bytes:
    """The key in the key file at ``path``.

    Raises:
        KeyFileError: cannot read it, group/other may read or write it, not a regular file,
            or not ≥ 16 bytes of hex.
    """
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)  # a FIFO: no wait
    except OSError as exc:
        raise KeyFileError(f"{p}: cannot open: {exc.strerror}") from None
    st = os.fstat(fd)  # of the file we opened, not of whatever the path is now
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise KeyFileError(f"{p}: not a regular file")
    with os.fdopen(fd, "rb") as f:
        if st.st_mode & 0o077:
            raise KeyFileError(f"{p}: mode {stat.S_IMODE(st.st_mode):04o} lets others read it;"
                               f" run chmod 600 {p}")
        text = f.read(4096)
    try:
        key = bytes.fromhex(text.decode("ascii").strip())
    except (UnicodeDecodeError, ValueError):
        raise KeyFileError(f"{p}: not a hex key") from None
    if len(key) < MIN_KEY_BYTES:
        raise KeyFileError(f"{p}: key of {len(key)} bytes, need ≥ {MIN_KEY_BYTES}")
    return key


def write_key(path: str | os.PathLike[str], key: bytes | None = None, force: bool = False) -> bytes:
    """Write a new key (random unless given) to ``path`` with mode 0600; returns the key.

    Raises:
        FileExistsError: the file exists and ``force`` is False.
    """
    key = secrets.token_bytes(KEY_BYTES) if key is None else key
    p = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | os.O_NOFOLLOW | (os.O_TRUNC if force else os.O_EXCL)
    fd = os.open(p, flags, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as f:
        os.fchmod(f.fileno(), 0o600)  # an existing file (force) keeps its mode otherwise
        f.write(key.hex() + "\n")
    return key


# -- framing --------------------------------------------------------------------------------------
def seal(key: bytes, sender_id: str, seq: int, sent_at: float, record: bytes) -> bytes:
    """The authenticated datagram carrying ``record``."""
    body: bytes = msgpack.packb([sender_id, seq, float(sent_at), record], use_bin_type=True)
    return body + hmac.new(key, body, hashlib.sha256).digest()


class Verifier:
    """Checks inbound datagrams; keeps each sender's last accepted ``seq``.

    Args:
        key: the shared key; max_datagram: size limit [B]; window_s: accepted |sent_at − now| [s].
    """

    def __init__(self, key: bytes, max_datagram: int, window_s: float) -> None:
        if len(key) < MIN_KEY_BYTES:
            raise ValueError("key too short")
        self._key = key
        self.max_datagram = max_datagram
        self.window_s = window_s
        self._last_seq: dict[str, int] = {}

    def open(self, datagram: bytes, now: float) -> tuple[str, bytes]:
        """(sender_id, record) of an authentic, fresh datagram received at ``now`` [s].

        Raises:
            Reject: reason ``oversize``, ``short``, ``bad_mac``, ``malformed``, ``stale``
                (outside the time window), ``replay`` (seq not increasing) or
                ``too_many_senders``.
        """
        n = len(datagram)
        if n > self.max_datagram:
            raise Reject("oversize", f"{n} B")
        if n <= TAG_BYTES:
            raise Reject("short", f"{n} B")
        body, tag = datagram[:-TAG_BYTES], datagram[-TAG_BYTES:]
        if not hmac.compare_digest(hmac.new(self._key, body, hashlib.sha256).digest(), tag):
            raise Reject("bad_mac")
        try:
            obj = msgpack.unpackb(body, raw=False, use_list=True)
        except Exception:  # msgpack raises several unrelated types for garbage
            raise Reject("malformed", "body not msgpack") from None
        if not (isinstance(obj, list) and len(obj) == 4):
            raise Reject("malformed", "body not a 4-array")
        sender, seq, sent_at, record = obj
        if not (isinstance(sender, str) and 0 < len(sender) <= MAX_SENDER_ID
                and type(seq) is int and isinstance(sent_at, float)
                and isinstance(record, bytes)):
            raise Reject("malformed", "body members of wrong types")
        if not (math.isfinite(sent_at) and abs(sent_at - now) <= self.window_s):
            raise Reject("stale", f"sent_at {sent_at:.3f}, now {now:.3f}")
        last = self._last_seq.get(sender)
        if last is None and len(self._last_seq) >= MAX_SENDERS:
            raise Reject("too_many_senders", sender)
        if last is not None and seq <= last:
            raise Reject("replay", f"{sender} seq {seq} ≤ {last}")
        self._last_seq[sender] = seq
        return sender, record
