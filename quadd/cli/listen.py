"""``quadd listen [--port P]`` — print live telemetry values, like ``ros2 topic echo``.

One line per message (at most ``--hz`` lines per topic per second of vehicle time):
the pose, height, yaw and rates, the loop's timing and the health counters by default; all
topics with ``--all``, or the ones named with ``--topic``.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
from typing import Any

import numpy as np

from quadd.cli._args import count, finite_float, port_number
from quadd.link import DEFAULT_PORT, subscribe
from quadd.msg.base import Message
from quadd.topics import TOPICS

DEFAULT_TOPICS = ("state.pose", "state.height", "state.odometry", "imu.sample",
                  "control.status", "health")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("listen", help="print live telemetry values")
    p.add_argument("--port", type=port_number, default=DEFAULT_PORT, help=f"UDP port (default "
                   f"{DEFAULT_PORT}; point `quadd run --telemetry HOST:PORT` here)")
    p.add_argument("--host", default="0.0.0.0", help="local address to bind")
    p.add_argument("--topic", action="append", default=[], help="only this topic (repeatable)")
    p.add_argument("--all", action="store_true", help="every topic received")
    p.add_argument("--hz", type=finite_float, default=2.0,
                   help="lines per topic per second (default 2)")
    p.add_argument("--count", type=count, default=0, help="exit after N lines (0 = never)")
    p.set_defaults(func=_run)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.4g}"
    if isinstance(v, np.ndarray):
        if v.size <= 9:
            return "[" + " ".join(_fmt(float(x)) for x in v.ravel()) + "]"
        return f"<{v.dtype.str}{list(v.shape)}>"
    if isinstance(v, tuple):
        return "(" + ", ".join(_fmt(x) for x in v) + ")"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {_fmt(x)}" for k, x in v.items()) + "}"
    return str(v)


def format_message(topic: str, msg: Message) -> str:
    """One line: topic, stamp, seq and the fields that matter for the topic."""
    head = f"{topic:<15} t={msg.stamp:10.3f} #{msg.seq:<6}"
    if topic == "imu.sample":
        g = msg.gyro_radps  # type: ignore[attr-defined]
        return (f"{head} roll={math.degrees(msg.roll_rad):6.2f}° "  # type: ignore[attr-defined]
                f"pitch={math.degrees(msg.pitch_rad):6.2f}° "  # type: ignore[attr-defined]
                f"yaw={math.degrees(msg.yaw_rad):7.2f}° "  # type: ignore[attr-defined]
                f"rates={_fmt(tuple(math.degrees(x) for x in g))}°/s")
    if topic == "health":
        comps = msg.components  # type: ignore[attr-defined]
        parts = [f"{name}:{','.join(f'{k}={_fmt(v)}' for k, v in c.items())}"
                 for name, c in comps.items()]
        return f"{head} alarms={list(msg.alarms)} " + " ".join(parts)  # type: ignore[attr-defined]
    fields = [f for f in msg.__dataclass_fields__ if f not in ("stamp", "seq")]
    return head + " " + " ".join(f"{f}={_fmt(getattr(msg, f))}" for f in fields)


async def listen(args: argparse.Namespace) -> int:
    wanted = set(args.topic) or (None if args.all else set(DEFAULT_TOPICS))
    next_due: dict[str, float] = {}
    period = 1.0 / args.hz if args.hz > 0 else 0.0
    lines = 0
    async with subscribe(args.host, args.port) as sub:
        print(f"listening on {args.host}:{sub.port}", flush=True)
        async for topic, msg in sub:
            if wanted is not None and topic not in wanted:
                continue
            if msg.stamp < next_due.get(topic, -math.inf) and topic != "health":
                continue
            next_due[topic] = msg.stamp + period
            print(format_message(topic, msg), flush=True)
            lines += 1
            if args.count and lines >= args.count:
                break
    return 0


def _run(args: argparse.Namespace) -> int:
    unknown = [t for t in args.topic if t not in TOPICS]
    if unknown:
        print(f"quadd listen: --topic {unknown[0]}: no such topic (topics: "
              f"{', '.join(sorted(TOPICS))})", file=sys.stderr)
        return 2
    try:
        return asyncio.run(listen(args))
    except OSError as exc:
        print(f"quadd listen: cannot bind {args.host}:{args.port}: {exc.strerror}",
              file=sys.stderr)
        return 1
