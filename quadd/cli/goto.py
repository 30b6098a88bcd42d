"""``quadd goto X Y [--yaw DEG]`` — send a go-to goal, through the ground peer or straight to
the vehicle, and wait for the outcome.

``--ground URL``: POST the goal to a running ``quadd ground``'s view (it holds the key and the
vehicle's clock). ``--vehicle HOST:PORT --key FILE``: send it on the vehicle's authenticated
inbound port directly; the vehicle's telemetry must reach ``--listen`` (its ``--telemetry``
target), which gives the vehicle's clock (the inbound link checks send times) and the outcome.
Exit status: 0 reached (or sent, with ``--no-wait``), 1 refused or not sent, 3 unreachable,
4 timed out.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
import urllib.error
import urllib.request
from typing import Any

from quadd.cli._args import finite_float, host_port, positive_float

EXIT_REFUSED, EXIT_UNREACHABLE, EXIT_TIMEOUT = 1, 3, 4
#: Period of polling the ground view's state while waiting [s].
POLL_S = 0.5
#: The goal is sent again this often until the vehicle answers (a datagram may be lost) [s].
RESEND_S = 1.0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("goto", help="send a go-to goal (map frame) and wait for the vehicle",
                       description=__doc__.split("\n\n")[1] if __doc__ else None)
    p.add_argument("x", type=finite_float, help="goal x in the map frame [m]")
    p.add_argument("y", type=finite_float, help="goal y in the map frame [m]")
    p.add_argument("--yaw", type=finite_float, default=None, metavar="DEG",
                   help="heading to hold at the goal (map frame) [deg]")
    p.add_argument("--hold", action="store_true", help="hold at X Y instead of planning a path")
    via = p.add_mutually_exclusive_group(required=True)
    via.add_argument("--ground", metavar="URL", help="a quadd ground view, e.g. "
                     "http://127.0.0.1:8080/")
    via.add_argument("--vehicle", type=host_port, metavar="HOST:PORT",
                     help="the vehicle's inbound port")
    p.add_argument("--key", metavar="FILE", help="shared key file (with --vehicle)")
    p.add_argument("--listen", type=host_port, default=("0.0.0.0", 9871), metavar="[HOST:]PORT",
                   help="telemetry port the vehicle sends to (with --vehicle; default 9871)")
    p.add_argument("--timeout", type=positive_float, default=120.0, metavar="S",
                   help="give up waiting after S seconds (default 120)")
    p.add_argument("--no-wait", action="store_true", help="exit once the goal is sent")
    p.set_defaults(func=_run)


def _body(args: argparse.Namespace) -> dict[str, Any]:
    body: dict[str, Any] = {"x_m": args.x, "y_m": args.y, "mode": "hold" if args.hold else
                            "goto"}
    if args.yaw is not None:
        body["yaw_deg"] = args.yaw
    return body


def _run(args: argparse.Namespace) -> int:
    if args.ground:
        return _via_ground(args)
    if not args.key:
        print("quadd goto: --vehicle needs --key FILE", file=sys.stderr)
        return EXIT_REFUSED
    return asyncio.run(_via_vehicle(args))


def _http(url: str, body: dict[str, Any] | None = None) -> tuple[int, dict[str, Any]]:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=5.0) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read() or b"{}")


def _via_ground(args: argparse.Namespace) -> int:
    base = args.ground.rstrip("/")
    try:
        status, answer = _http(base + "/goal", _body(args))
    except (urllib.error.URLError, OSError) as exc:
        print(f"quadd goto: {base}: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    if status != 202:
        print(f"quadd goto: refused: {answer.get('error', status)}", file=sys.stderr)
        return EXIT_REFUSED
    print(f"goal sent to ({args.x:.2f}, {args.y:.2f}) via {base}")
    if args.no_wait or args.hold:
        return 0
    deadline = time.monotonic() + args.timeout
    while time.monotonic() < deadline:
        time.sleep(POLL_S)
        _, state = _http(base + "/state")
        nav = state.get("nav") or {}
        if nav.get("goal") == [args.x, args.y]:
            code = _outcome(nav.get("state", ""), nav.get("remaining_m"), nav.get("reason"))
            if code is not None:
                return code
    print("quadd goto: timed out", file=sys.stderr)
    return EXIT_TIMEOUT


def _outcome(state: str, remaining: float | None, reason: str | None) -> int | None:
    """Print the go-to's progress; the exit status once it is over (None while it goes on)."""
    if state == "reached":
        print("reached")
        return 0
    if state == "unreachable":
        print(f"unreachable: {reason}", file=sys.stderr)
        return EXIT_UNREACHABLE
    if state == "following" and remaining is not None:
        print(f"  {remaining:.2f} m to go")
    return None


async def _via_vehicle(args: argparse.Namespace) -> int:
    from quadd.clock import MonotonicClock
    from quadd.ground.goals import GoalError, goal_setpoint
    from quadd.ground.peer import VehicleClock, udp_sender
    from quadd.link import subscribe
    from quadd.link.auth import load_key
    from quadd.link.inbound import InboundSender
    from quadd.msg.control import NavSetpoint

    local = MonotonicClock()
    vclock = VehicleClock(local.now)
    sender = InboundSender(load_key(args.key), "goto", vclock)
    send, sock = udp_sender(*args.vehicle)
    goal, sent_at, seq, last_print = (args.x, args.y), -1e9, 0, 0.0
    try:
        async with asyncio.timeout(args.timeout), subscribe(*args.listen) as sub:
            async for topic, msg in sub:
                vclock.observe(msg.stamp)
                now = local.now()
                if now - sent_at >= RESEND_S and (seq == 0 or not args.no_wait):
                    try:
                        sp = goal_setpoint(_body(args), vclock.now(), seq)
                    except GoalError as exc:
                        print(f"quadd goto: {exc}", file=sys.stderr)
                        return EXIT_REFUSED
                    send(sender.datagram("control.setpoint", sp))
                    sent_at, seq = now, seq + 1
                    if args.no_wait or args.hold:
                        print(f"goal sent to ({args.x:.2f}, {args.y:.2f})")
                        return 0
                if (topic == "nav.setpoint" and isinstance(msg, NavSetpoint)
                        and (msg.goal_x_m, msg.goal_y_m) == goal):
                    sent_at = now  # answered: no resend
                    if msg.state != "following" or now - last_print >= 1.0:
                        last_print = now
                        code = _outcome(msg.state, msg.remaining_m, msg.reason)
                        if code is not None:
                            return code
    except TimeoutError:
        print("quadd goto: timed out (no telemetry at --listen, or no answer)",
              file=sys.stderr)
        return EXIT_TIMEOUT
    finally:
        sock.close()
    return EXIT_TIMEOUT
