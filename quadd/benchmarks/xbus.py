"""``quadd bench xbus`` — decode time of one MTData frame (run by hand).

Measures, for the driver's default layout (mode 0x0006, settings 0x05: calibrated
acc/gyr/mag, Euler, sample counter; 55-byte frames):

* ``frame``: :meth:`XbusParser.feed` of one frame (preamble search, header checks, checksum);
* ``frame+mtdata``: the same plus :func:`decode_mtdata` — what the driver does per sample;
* ``baseline``: one precompiled ``struct.unpack`` of the 50-byte payload, measured in the same
  run, the irreducible cost of reading the floats in Python.

Each timed call decodes a batch of frames; results are medians per frame [µs] and the ratio
to the baseline (timing on a shared machine is noisy: compare ratios, not absolute values).
"""

from __future__ import annotations

import argparse
import struct
import sys

from quadd.benchmarks.timing import median_ms, p95_ms, time_calls
from quadd.cli._args import positive_int
from quadd.drivers import xbus
from quadd.drivers.xbus import MID, MtData, MtLayout, XbusParser

#: Frames per timed call: long enough that timer overhead is negligible (≈ 1 ms per call).
BATCH = 200


def _frames(n: int) -> tuple[MtLayout, bytes, list[bytes]]:
    layout = MtLayout(0x0006, 0x05)
    frames = []
    for k in range(n):
        d = MtData(acc=(0.1 * k, -0.2, 9.81), gyr=(0.01, 0.02, -0.03), mag=(0.5, 0.1, -0.8),
                   euler_deg=(1.5, -2.25, 90.0), sample_counter=k & 0xFFFF)
        frames.append(xbus.encode_frame(MID.MTDATA, xbus.encode_mtdata(layout, d)))
    return layout, b"".join(frames), frames


def run(repeat: int) -> dict[str, tuple[float, float]]:
    """Name → (median, p95) time per frame [µs]."""
    layout, _, frames = _frames(BATCH)
    payloads = [f[4:-1] for f in frames]
    parser = XbusParser(mids=xbus.DEVICE_MIDS, max_data_len=254, lengths={MID.MTDATA: 50})
    raw = struct.Struct(">12fH")

    def baseline() -> None:
        for p in payloads:
            raw.unpack(p)

    def frame_only() -> None:
        for f in frames:
            parser.feed(f)

    def full() -> None:
        for f in frames:
            for fr in parser.feed(f):
                xbus.decode_mtdata(layout, fr.data)

    out = {}
    for name, fn in (("baseline", baseline), ("frame", frame_only), ("frame+mtdata", full)):
        t = time_calls(fn, repeat)
        out[name] = (median_ms(t) * 1e3 / BATCH, p95_ms(t) * 1e3 / BATCH)
    if parser.checksum_errors or parser.resyncs or parser.frames != 2 * BATCH * (repeat + 3):
        raise RuntimeError("benchmark frames did not decode cleanly")
    return out


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("xbus", help="decode time of one XSens MTData frame")
    p.add_argument("--repeat", type=positive_int, default=200, help="timed calls per case")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    res = run(args.repeat)
    base = res["baseline"][0]
    lines = [f"XSens MTData decode, 55-byte frames, {BATCH} frames per call, "
             f"{args.repeat} calls (median / p95 per frame)"]
    for name, (med, p95) in res.items():
        lines.append(f"  {name:14s} {med:8.2f} µs  {p95:8.2f} µs  ×{med / base:5.1f} baseline")
    sys.stdout.write("\n".join(lines) + "\n")  # command output (benchmarks are CLI)
    return 0
