"""``quadd bench scip2`` — time to parse and decode one MD frame (target ≤ 0.1 ms, 1081 beams).

For each model's full-range MD frame: the median and p95 of ``ReplyParser.feed`` (framing and
every checksum) + ``decode_scan`` (checks and vectorised 3-char decoding), and a baseline
measured in the same run, ``bytes.split`` of the same frame into lines, so a loaded machine
shows up as a ratio that stays put.
"""

from __future__ import annotations

import argparse

import numpy as np

from quadd.benchmarks.timing import median_ms, p95_ms, time_calls
from quadd.cli._args import positive_int
from quadd.drivers.scip2 import ReplyParser, ScanRequest, decode_scan, encode_scan

#: (label, request) of the frames timed: the UTM-30LX full range, the URG-04LX full range.
FRAMES = (("UTM-30LX 1081 beams", ScanRequest("MD", 0, 1080, 0)),
          ("URG-04LX 682 beams", ScanRequest("MD", 44, 725, 0)))
TARGET_MS = 0.1


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("scip2", help="decode time of one Hokuyo MD frame")
    p.add_argument("--repeat", type=positive_int, default=2000, help="timed calls per case")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    rng = np.random.default_rng(0)
    print(f"SCIP 2.0 MD frame: parse + decode, {args.repeat} calls each")
    for label, req in FRAMES:
        frame = encode_scan(req, 123456, rng.integers(20, 30000, req.n_values))
        parser = ReplyParser()

        def decode(frame: bytes = frame, parser: ReplyParser = parser,
                   req: ScanRequest = req) -> None:
            decode_scan(parser.feed(frame)[0], req)

        def baseline(frame: bytes = frame) -> None:
            frame.split(b"\n")

        t_dec = time_calls(decode, args.repeat)
        t_base = time_calls(baseline, args.repeat)
        med, base = median_ms(t_dec), median_ms(t_base)
        verdict = "meets" if med <= TARGET_MS else "MISSES"
        print(f"  {label:20s} {len(frame):5d} B  median {med * 1e3:7.1f} us  "
              f"p95 {p95_ms(t_dec) * 1e3:7.1f} us  baseline split {base * 1e3:5.1f} us  "
              f"ratio {med / base:5.1f}x  ({verdict} the {TARGET_MS * 1e3:.0f} us target)")
    return 0
