"""Argument types and output checks shared by the subcommands.

The types turn a mistyped value into argparse's one-line usage error (exit 2) naming the
option, instead of a traceback later (``float`` accepts ``nan``, ``int`` a port of 99999);
:func:`output_error` finds an unwritable output before a long run, not after it.
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")

MAX_PORT = 65535
#: ``--particles`` bounds: the filter's own minimum, and a set that still fits in memory (the
#: paper flies 5,000).
MIN_PARTICLES, MAX_PARTICLES = 10, 1_000_000


def _parse(text: str, conv: Callable[[str], T], what: str) -> T:
    """``conv(text)``, or argparse's type error saying that ``text`` is not ``what``."""
    try:
        return conv(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None


def port_number(text: str) -> int:
    """A UDP/TCP port 0 … 65535 (0: any free port)."""
    value = _parse(text, int, "a port number")
    if not 0 <= value <= MAX_PORT:
        raise argparse.ArgumentTypeError(f"port must be 0 … {MAX_PORT}, got {value}")
    return value


def finite_float(text: str) -> float:
    """A finite number (NaN and ±inf refused)."""
    value = _parse(text, float, "a number")
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0."""
    value = finite_float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def count(text: str) -> int:
    """A whole number ≥ 0."""
    value = _parse(text, int, "a whole number")
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be ≥ 0, got {value}")
    return value


def positive_int(text: str) -> int:
    """A whole number ≥ 1 (a repeat count, a number of runs or jobs)."""
    value = _parse(text, int, "a whole number")
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be ≥ 1, got {value}")
    return value


def particle_count(text: str) -> int:
    """A particle count :data:`MIN_PARTICLES` … :data:`MAX_PARTICLES`."""
    value = count(text)
    if not MIN_PARTICLES <= value <= MAX_PARTICLES:
        raise argparse.ArgumentTypeError(f"must be {MIN_PARTICLES} … {MAX_PARTICLES}, "
                                         f"got {value}")
    return value


def host_port(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` → (host, port); the host defaults to every interface (0.0.0.0)."""
    host, _, port = text.rpartition(":")
    try:
        return host or "0.0.0.0", port_number(port)
    except argparse.ArgumentTypeError as exc:
        raise argparse.ArgumentTypeError(f"expected [HOST:]PORT, got {text!r} ({exc})") from None


def output_error(path: str | Path) -> str | None:
    """Why the file ``path`` cannot be written (a directory, a missing or read-only parent
    directory), or None when it can; checked before the work, so that a long run is not lost
    to a typo in the output's name."""
    p = Path(path)
    if p.is_dir():
        return f"{p}: is a directory"
    parent = p.parent
    if not parent.is_dir():
        return f"{p}: no directory {str(parent)!r}"
    if not os.access(parent, os.W_OK | os.X_OK) or (p.exists() and not os.access(p, os.W_OK)):
        return f"{p}: not writable"
    return None


def directory_error(path: str | Path) -> str | None:
    """Why files cannot be written in the directory ``path``, made with its parents when it is
    missing (not a directory, or its nearest existing ancestor not writable), or None when
    they can; checked at start-up, so that a daemon does not start without its log."""
    probe = Path(path)
    while not os.path.lexists(probe) and probe.parent != probe:
        probe = probe.parent
    if probe.is_symlink() and not probe.exists():
        return f"{probe}: a symbolic link to nothing (a card not mounted?)"
    if not probe.is_dir():
        return f"{probe}: not a directory"
    if not os.access(probe, os.W_OK | os.X_OK):
        return f"{probe}: not writable"
    return None
