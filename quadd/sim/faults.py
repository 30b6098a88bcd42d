"""The emulators' fault schedule: what goes wrong, and when.

Per-frame faults are chosen by frame index (every Nth frame), so a test knows exactly how many
frames were spoiled; time faults (stall, unplug) are windows on the injected clock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Bytes of random garbage injected before a frame on a ``garbage`` fault (a line glitch).
GARBAGE_BURST_LEN = 37


@dataclass(frozen=True)
class FaultSchedule:
    """Faults an emulator injects.

    Attributes:
        bad_checksum_every: every Nth frame (N ≥ 1) is sent with a wrong checksum; 0 = never.
        truncate_every: every Nth frame is cut short at a random byte; 0 = never.
        garbage_every: every Nth frame is preceded by a burst of random bytes; 0 = never.
        stalls: (start_s, duration_s) windows in which the device sends nothing.
        unplugs: (start_s, duration_s) windows in which the device is unplugged.
        seed: seed of the random cut points and garbage bytes.
    """

    bad_checksum_every: int = 0
    truncate_every: int = 0
    garbage_every: int = 0
    stalls: tuple[tuple[float, float], ...] = ()
    unplugs: tuple[tuple[float, float], ...] = ()
    seed: int = 0

    def frame_fault(self, index: int) -> str | None:
        """The fault for frame number ``index`` (1-based): ``bad_checksum``, ``truncate``,
        ``garbage`` or None. At most one per frame, checked in that order."""
        for name, every in (("bad_checksum", self.bad_checksum_every),
                            ("truncate", self.truncate_every),
                            ("garbage", self.garbage_every)):
            if every and index % every == 0:
                return name
        return None

    def stalled(self, t: float) -> bool:
        """The device is silent at time ``t`` [s]."""
        return any(a <= t < a + d for a, d in self.stalls)

    def unplugged(self, t: float) -> bool:
        """The device is unplugged at time ``t`` [s]."""
        return any(a <= t < a + d for a, d in self.unplugs)

    def rng(self) -> np.random.Generator:
        return np.random.default_rng(self.seed)


def garbage(rng: np.random.Generator, n: int = GARBAGE_BURST_LEN) -> bytes:
    """``n`` random bytes."""
    return rng.integers(0, 256, n, dtype=np.uint8).tobytes()


def truncate(frame: bytes, rng: np.random.Generator) -> bytes:
    """``frame`` cut at a random point (at least one byte kept, at least one lost)."""
    if len(frame) < 2:
        return b""
    return frame[: int(rng.integers(1, len(frame)))]
