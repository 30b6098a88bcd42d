"""``sim.truth``: the simulator's ground truth, received over loopback UDP and put on the bus.

The world process (:mod:`quadd.sim.worldproc`) sends its truth records in bursts: one msgpack
array of maps of :class:`~quadd.msg.sim.SimTruth` fields (without ``seq``) per datagram, every
:data:`BURST_S` (a lone map is one record too). This component, in the daemon's process,
publishes each record as ``sim.truth`` so that it lands in the flight log beside everything the
daemon computed — every figure of the report can be recomputed from the log alone, by the
records' own stamps. The bursts are for the daemon's sake: the harness wakes its loop ten
times a second, not once per record (50 Hz), and a wake-up of the loop costs more than the
record's decoding. Only ``quadd sim`` adds it (never the vehicle); it is not flight-critical.
"""

from __future__ import annotations

import asyncio
import math
import socket

import msgpack

from quadd.component import Context
from quadd.msg.sim import SimTruth

#: The world's truth records of this long [clock s] go out in one datagram.
BURST_S = 0.1
#: Records in one datagram at most (a SimTruth map is about 200 bytes).
MAX_BURST = 32
#: Largest truth datagram we accept [B]: a full burst with room to spare.
MAX_DATAGRAM = 16384
_FLOAT_FIELDS = ("stamp", "x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad", "vx_mps",
                 "vy_mps", "vz_mps", "surface_z_m")


def decode_truth(data: bytes, seq: int) -> list[SimTruth]:
    """One datagram (an array of up to :data:`MAX_BURST` records, or one record) → the
    :class:`SimTruth` records, numbered from ``seq``.

    Raises:
        ValueError: not msgpack, or a record that is not a map of finite numbers with the
            SimTruth fields (the whole datagram is refused).
    """
    try:
        d = msgpack.unpackb(data, raw=False)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise ValueError(f"not msgpack: {exc}") from None
    if isinstance(d, dict):
        return [truth_from_map(d, seq)]
    if not isinstance(d, list) or not 0 < len(d) <= MAX_BURST:
        raise ValueError(f"truth datagram is not a map nor 1–{MAX_BURST} of them")
    return [truth_from_map(r, seq + i) for i, r in enumerate(d)]


def truth_from_map(d: object, seq: int) -> SimTruth:
    """One record (a map of the SimTruth fields but ``seq``) → :class:`SimTruth`.

    Raises:
        ValueError: not a map of finite numbers with the SimTruth fields.
    """
    if not isinstance(d, dict):
        raise ValueError("truth record is not a map")
    vals = {}
    for k in _FLOAT_FIELDS:
        v = d.get(k)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"truth field {k!r} missing or not a finite number")
        vals[k] = float(v)
    ev = d.get("event", "")
    if not isinstance(ev, str):
        raise ValueError("truth field 'event' is not a string")
    return SimTruth(seq=seq, event=ev, **vals)


class TruthReceiver:
    """Component ``sim.truth``: a bound, non-blocking UDP socket → ``sim.truth`` messages.

    Counters: ``messages`` (records published), ``bad_datagrams`` (refused, none of their
    records published).

    Args:
        sock: a UDP socket already bound on loopback (the runner binds it first so that the
            world process knows the port before the daemon starts); the runner closes it.
    """

    name = "sim.truth"
    critical = False
    required = False
    stage = "main"

    def __init__(self, sock: socket.socket) -> None:
        sock.setblocking(False)
        self.sock = sock
        self._seq = 0

    async def run(self, ctx: Context) -> None:
        # one reader for the socket's life (added from this task: its time is this
        # component's), one datagram per call; sock_recv would add and remove the reader, and
        # make a future, for every datagram
        loop = asyncio.get_running_loop()
        ctx.bus.check("sim.truth", SimTruth)
        failed: asyncio.Future[None] = loop.create_future()

        def on_readable() -> None:
            try:
                data = self.sock.recv(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # the socket broke: the supervisor restarts us
                if not failed.done():
                    failed.set_exception(exc)
                return
            self._receive(ctx, data)

        fd = self.sock.fileno()
        loop.add_reader(fd, on_readable)
        ctx.ready()
        try:
            await failed
        finally:
            loop.remove_reader(fd)

    def _receive(self, ctx: Context, data: bytes) -> None:
        try:
            msgs = decode_truth(data, self._seq)
        except ValueError:
            ctx.count("bad_datagrams")
            return
        self._seq += len(msgs)
        ctx.count("messages", len(msgs))
        publish = ctx.bus.publish
        for msg in msgs:
            publish("sim.truth", msg)
