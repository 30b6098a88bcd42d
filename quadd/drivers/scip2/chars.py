"""SCIP 2.0 characters: sum chars and the 6-bit value encodings (``protocols/scip2.md`` §2, §3).

Every byte SCIP puts in a sum char or a data value carries 6 bits as ``value + 0x30`` (so the
characters ``0`` … ``o``, 0x30…0x6F). A value of ``n`` characters is sent most significant
character first; data values run across 64-character lines without regard to value
boundaries, so a frame's data lines are stripped of their sum chars and concatenated before
they are cut into values. Pure functions: bytes and ints in, bytes and ints out.
"""

from __future__ import annotations

import numpy as np

#: Every SCIP character encodes 6 bits as value + 0x30 (§3).
CHAR_OFFSET = 0x30
#: The 6 bits a character carries.
CHAR_MASK = 0x3F
#: Data lines carry at most this many characters before their sum char (§4 GD).
DATA_LINE_CHARS = 64
#: Device times (scan timestamps, TM1) are 4-character values (§3).
TIMESTAMP_CHARS = 4


class ScipError(ValueError):
    """Bytes or values that are not valid SCIP 2.0 (the message says what is wrong)."""


def checksum(data: bytes) -> int:
    """The sum char (as a byte value 0x30…0x6F) of ``data``: (Σ bytes & 0x3F) + 0x30 (§2)."""
    return (sum(data) & CHAR_MASK) + CHAR_OFFSET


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
    return bytes(((value >> (6 * (nchars - 1 - i))) & CHAR_MASK) + CHAR_OFFSET
                 for i in range(nchars))


def decode_int(chars: bytes) -> int:
    """The value of SCIP characters ``chars`` (§3).

    Raises:
        ScipError: on a character outside 0x30…0x6F.
    """
    v = 0
    for c in chars:
        if not CHAR_OFFSET <= c <= CHAR_OFFSET + CHAR_MASK:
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
    chars = ((v[:, None] >> shifts) & CHAR_MASK) + CHAR_OFFSET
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
    if digits.size and int(digits.max()) > CHAR_MASK:  # uint32 wraps bytes < 0x30 to huge values
        raise ScipError("byte out of the SCIP data character range")
    out = digits[:, 0].copy()
    for i in range(1, nchars):
        out <<= 6
        out |= digits[:, i]
    return out


def split_data_lines(data: bytes) -> list[bytes]:
    """Data characters cut into lines of 64, each with its sum char (no LF)."""
    return [with_sum(data[i:i + DATA_LINE_CHARS]) for i in range(0, len(data), DATA_LINE_CHARS)]
