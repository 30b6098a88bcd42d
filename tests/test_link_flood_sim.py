"""Issue 4, "done when": 10,000 forged, replayed, oversized and malformed datagrams sent to the
inbound port while `quadd sim` flies — none accepted, all counted, the control loop on time.

`quadd sim --realtime` runs as a subprocess on a scenario file (takeoff_hover plus the inbound
channel in its ``[config.link]``), so the test knows the port and the key; the vehicle's clock
is learnt from its telemetry as the ground peer does. The sim runs at :data:`SIM_NICE` where
permitted and is stopped with SIGTERM once both floods are judged. Once the vehicle hovers, a
thread sends 10,000 bad datagrams of twelve kinds (forged tag, wrong key, replays, 30 s old or
ahead, oversized garbage and oversized authentic, truncated, random bytes, authentic msgpack of the
wrong layout, an authentic bad record, an authentic record of a forbidden topic), with a
legitimate datagram (right key, fresh seq) after every :data:`LEGIT_EVERY`; a few more
legitimate ones follow. Twice: a *burst* as fast as the thread can (≈ 10⁵/s: the kernel drops
most of it at the full receive buffer, and those drops must be accounted for), then a *paced*
flood at :data:`PACED_RATE` that the daemon must read whole, so that every reason is counted
exactly and 250 control ticks see it. Judged afterwards, from the flight log and ``health``:

* nothing of the flood reached the bus: every ``control.setpoint`` and ground ``state.pose`` in
  the log is one of the legitimate ones, each once; the height target never moved;
* every datagram is counted: the kernel's drops on the inbound socket (``/proc/net/udp``,
  column ``drops``, read while the daemon still flies; the daemon reports the same number as
  ``kernel_drops``) plus the daemon's ``received`` equal what was sent, and its
  ``rejected_<reason>`` counters match the reasons of the kinds sent (exactly when the kernel
  dropped nothing, else each at most what was sent of it);
* the daemon keeps up, the vehicle keeps its altitude and the loop its period: over the flood's
  ticks the median is at least 18 ms and at most :data:`P50_MARGIN_MS` above 20 ms or the
  median outside the floods in the same run, the p99 within :data:`P99_MARGIN_MS` of the p99
  outside (this VM deschedules even an idle process for 10–20 ms at random, and
  far longer when loaded; the test judges the flood's effect, not the host).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import hashlib
import hmac
import json
import os
import random
import socket
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from quadd.control.loop import TimingStats
from quadd.ground.peer import VehicleClock
from quadd.link import subscribe
from quadd.link.auth import TAG_BYTES, seal, write_key
from quadd.link.codec import encode
from quadd.link.flightlog import read_messages
from quadd.link.inbound import DROPS_POLL_S, InboundSender
from quadd.link.udp import bind_udp, kernel_drops
from quadd.msg.control import Setpoint
from quadd.msg.fc import FcCommand
from quadd.msg.state import Pose
from quadd.sim.scenario import scenario_path
from tests.test_link_helpers import free_udp_port, reaped

N_BAD = 10_000
#: A legitimate datagram after every this many bad ones (50 during the flood).
LEGIT_EVERY = 200
#: Legitimate datagrams after the flood (one every LEGIT_AFTER_GAP_S): all must be accepted.
LEGIT_AFTER = 5
LEGIT_AFTER_GAP_S = 0.05
#: Upper bound of the flight [simulated (= real, speed 1) s]: the test stops the sim with
#: SIGTERM once both floods are judged (≈ 20 s in on an idle host). The floods' real time is
#: the sender's and the drains' and grows without bound on a starved host, so a fixed end would
#: cut them short there.
DURATION_S = 120.0
FLOOD_AT_S = 10.0  # the altitude controller holds 0.60 m from ≈ 8.5 s (autonomy on at 7 s)
#: The flood starts once the vehicle has hovered within this of the target for HOVER_S (a
#: stall of this VM before the flood can make the control loop let go for a second).
HOVER_BAND_M, HOVER_S = 0.05, 1.0
TARGET_M = 0.6  # takeoff_hover's height target (the control config's default)
ALT_TOL_M = 0.1  # the hover's max |error| after settling is ≈ 0.05 m without a flood
#: The flood's marker: a forged setpoint asks for this height; it must never be the target.
FORGED_HEIGHT_M = 1.5
#: The p99 tick period during the flood may exceed the p99 outside by this much [ms]: about
#: two of this VM's random 10–20 ms deschedulings on top.
P99_MARGIN_MS = 30.0
#: The median tick period during the floods may exceed the median outside by this much [ms]
#: (20 ms on an idle host; a host whose other work starves the daemon stretches both alike).
P50_MARGIN_MS = 2.0
#: Rate of the second flood [datagrams/s]: far below what the daemon checks (≈ 35,000/s
#: measured), so the kernel drops nothing and every reason is counted exactly; over 5 s, i.e.
#: 250 ticks, whose p99 is their 3rd-slowest: one random stall of this VM cannot be it alone.
PACED_RATE = 2000.0
#: Real seconds the daemon gets to read what the kernel queued after the sender finished.
DRAIN_TIMEOUT_S = 10.0
#: Real seconds to wait for the next health message (published at 1 Hz).
HEALTH_WAIT_S = 5.0
#: The sender may start this late after its plan's start [s] (the replay window is 2 s).
PLAN_SLACK_S = 0.3
REPLAY = "replay|stale"  # a replay that arrives past the time window is refused as stale first


# -- the kernel's view of the inbound socket ------------------------------------------------------
def udp_socket_stats(port: int) -> tuple[int, int] | None:
    """(rx_queue bytes, drops) of the UDP socket bound to 127.0.0.1:``port``, from
    /proc/net/udp (columns ``tx_queue:rx_queue`` in hex and ``drops``), or None if none."""
    want = f"0100007F:{port:04X}"  # the local address as the kernel prints it (little-endian)
    with open("/proc/net/udp", encoding="ascii") as f:
        for line in f.readlines()[1:]:
            cols = line.split()
            if cols[1] == want:
                return int(cols[4].split(":")[1], 16), int(cols[12])
    return None


# -- the sender -----------------------------------------------------------------------------------
class Flood:
    """Makes the flood's datagrams, each with the reject reason the daemon must count.

    Every datagram is stamped ``at`` [s, vehicle time]: the time it is planned to be sent
    (datagrams are made before a flood, so that sending them costs the sender little CPU: on
    this 2-core host the sender competes with the daemon for it, which a sender on the WiFi
    would not). The legitimate sender reads its clock from here too (``now``).
    """

    def __init__(self, key: bytes, vclock: VehicleClock, rng: random.Random) -> None:
        self.key, self.vclock, self.rng = key, vclock, rng
        self.other_key = os.urandom(32)
        self.at = 0.0
        self.legit = InboundSender(key, "ground", self)
        self.insider_seq = 0
        self.confirmed: bytes | None = None  # a legitimate datagram the vehicle accepted
        #: a legitimate datagram sent earlier in the same flood, to replay instead (only where
        #: the kernel drops nothing, so the original surely arrived first)
        self.replay_of: bytes | None = None
        self.legit_stamps: dict[str, set[tuple[float, int]]] = {"control.setpoint": set(),
                                                                "state.pose": set()}
        self.legit_seq = 0
        self.plan: list[bytes] = []  # the datagrams of the flood being sent
        #: legitimate setpoint datagrams by (stamp, seq), to replay once the vehicle took them
        self.legit_setpoints: dict[tuple[float, int], bytes] = {}

    speed = 1.0

    def now(self) -> float:
        return self.at

    def forged_record(self) -> bytes:
        now = self.at
        return encode("control.setpoint", Setpoint(stamp=now, seq=0, height_m=FORGED_HEIGHT_M))

    def legit_datagram(self, at: float | None = None) -> tuple[str, bytes]:
        """A legitimate datagram for sending at ``at`` (default: now)."""
        self.at = now = self.vclock.now() if at is None else at
        self.legit_seq += 1
        if self.legit_seq % 2:
            topic, msg = "control.setpoint", Setpoint(stamp=now, seq=self.legit_seq,
                                                      height_m=TARGET_M)
        else:  # not converged: the yaw controller ignores it, MCL on board is not disturbed
            topic, msg = "state.pose", Pose(
                stamp=now, seq=self.legit_seq, x_m=3.0, y_m=2.0, yaw_rad=0.0,
                covariance=np.eye(3), converged=False, n_particles=1, source="onboard")
        self.legit_stamps[topic].add((msg.stamp, msg.seq))
        d = self.legit.datagram(topic, msg)
        if topic == "control.setpoint":
            self.legit_setpoints[(msg.stamp, msg.seq)] = d
        return topic, d

    def bad(self, i: int, at: float) -> tuple[str, bytes]:
        """The ``i``-th bad datagram for sending at ``at`` and the reason it must be rejected
        with."""
        self.at = at
        rng, now, k = self.rng, at, i % 12
        if k == 0:  # forged HMAC: a well-formed fresh body, a made-up tag
            body = msgpack.packb(["ground", 10**17 + i, now, self.forged_record()])
            return "bad_mac", body + rng.randbytes(TAG_BYTES)
        if k == 1:  # sealed with the wrong key
            return "bad_mac", seal(self.other_key, "ground", 10**17 + i, now,
                                   self.forged_record())
        if k == 2:  # a legitimate datagram again (one sent just before, or one accepted)
            return REPLAY, self.replay_of or self.confirmed  # type: ignore[return-value]
        if k in (3, 4):  # authentic, but sent 30 s ago or claiming 30 s ahead
            return "stale", seal(self.key, "ground", 10**17 + i, now + (-30.0 if k == 3
                                                                         else 30.0),
                                 self.forged_record())
        if k == 5:  # oversized garbage
            return "oversize", rng.randbytes(rng.randint(1473, 8000))
        if k == 6:  # oversized, authentic
            return "oversize", seal(self.key, "ground", 10**17 + i, now, rng.randbytes(1500))
        if k == 7:  # an authentic datagram truncated
            d = seal(self.key, "ground", 10**17 + i, now, self.forged_record())
            cut = rng.randint(0, len(d) - 1)
            return ("short" if cut <= TAG_BYTES else "bad_mac"), d[:cut]
        if k == 8:  # random bytes
            n = rng.randint(0, 1472)
            return ("short" if n <= TAG_BYTES else "bad_mac"), rng.randbytes(n)
        if k == 9:  # authentic msgpack of the wrong layout: a map body, or a string seq
            body = msgpack.packb({"sender": "ground", "seq": i} if i % 24 == 9
                                 else ["ground", str(i), now, b"x"])
            return "malformed", body + hmac.new(self.key, body, hashlib.sha256).digest()
        self.insider_seq += 1  # a key holder: a fresh, authentic datagram of a bad record
        if k == 10:
            record = msgpack.packb({"v": 1, "topic": "control.setpoint", "fields": [1, 2]})
            return "bad_record", seal(self.key, "insider", self.insider_seq, now, record)
        cmd = encode("fc.command", FcCommand(stamp=now, seq=0, gas=1.0, active=True))
        return "topic", seal(self.key, "insider", self.insider_seq, now, cmd)


@dataclasses.dataclass
class Phase:
    """One flood: what was sent, when (vehicle time), what the kernel and the daemon did."""

    name: str
    rate: float | None  # datagrams/s, None = as fast as the sender can
    want: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    legit: int = 0
    sender_s: float = 0.0
    t0: float = 0.0  # first datagram sent
    t1: float = 0.0  # the daemon has read the last one (the kernel's queue is empty)
    kernel_drops: int = 0
    late_s: float = 0.0  # the last datagram left this long after its stamp
    counters: dict = dataclasses.field(default_factory=dict)  # inbound's, after the phase


def send_flood(flood: Flood, port: int, phase: Phase) -> None:
    """The sender thread: N_BAD bad datagrams, a legitimate one after every LEGIT_EVERY, at
    ``phase.rate`` or back to back; all made first (stamped at their planned send time).

    The plan starts when making it is done: its making took ``build_s`` [s] last time, and is
    made again from a later start if it took longer than :data:`PLAN_SLACK_S` beyond that (a
    starved sender would else send datagrams stamped seconds ago, stale before they leave)."""
    build_s = 0.0
    while True:
        t_build = flood.vclock.now()
        base = t_build + build_s
        want = make_plan(flood, phase, base)
        if (late := flood.vclock.now() - base) <= PLAN_SLACK_S:
            break
        build_s = flood.vclock.now() - t_build + PLAN_SLACK_S / 2
    phase.want, plan = want, flood.plan
    if late < 0:
        time.sleep(-late)
    rate = phase.rate * len(plan) / N_BAD if phase.rate else 0.0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        addr = ("127.0.0.1", port)
        t0 = time.monotonic()
        phase.t0 = flood.vclock.now()
        for i, d in enumerate(plan):
            if rate and i % 50 == 0 and (ahead := t0 + i / rate - time.monotonic()) > 0:
                time.sleep(ahead)
            s.sendto(d, addr)  # (loopback never blocks a sender: a full receiver drops)
        phase.sender_s = time.monotonic() - t0
        phase.late_s = flood.vclock.now() - (base + (N_BAD / phase.rate if phase.rate else 0))


def make_plan(flood: Flood, phase: Phase, base: float) -> collections.Counter[str]:
    """Makes ``flood.plan``, the phase's datagrams from ``base`` [s, vehicle time]; returns the
    reasons they must be rejected with."""
    want: collections.Counter[str] = collections.Counter()
    plan: list[bytes] = []
    legit = 0
    for i in range(N_BAD):
        at = base + (i / phase.rate if phase.rate else 0.0)
        reason, d = flood.bad(i, at)
        plan.append(d)
        want[reason] += 1
        if i % LEGIT_EVERY == LEGIT_EVERY - 1:
            plan.append(flood.legit_datagram(at)[1])
            legit += 1
            if phase.rate:  # (same socket, so it reaches the queue before its replays)
                flood.replay_of = plan[-1]
    flood.replay_of = None
    flood.plan, phase.legit = plan, legit
    return want


# -- the test -------------------------------------------------------------------------------------
#: Niceness of the sim and its children where the test may raise it (root, CAP_SYS_NICE): the
#: vehicle's computer runs the daemon alone, this host runs whatever else is busy at the same
#: priority. Under two CPU hogs at nice 0 the sim got a share too small for a 50 Hz loop even
#: before any flood (median period ≈ 36 ms, the mixer letting go at 8–12 s, an overrun storm);
#: at -10 the scheduler gives it about 9/10 of a core against each hog, so what the test judges
#: is the flood's effect. The relative timing bounds below still hold where it cannot.
SIM_NICE = -10


def raise_priority() -> None:
    """In the sim's child before exec: lower its niceness to SIM_NICE if permitted."""
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, SIM_NICE)


def write_scenario(tmp: Path, port: int, key_file: Path) -> Path:
    base = scenario_path("takeoff_hover").read_text(encoding="utf-8")
    sc = tmp / "flood.toml"
    sc.write_text(base + f"""
[config.link]
inbound_host = "127.0.0.1"
inbound_port = {port}
key_file = "{key_file}"

# the inputs' age limits ×2.5: a stall of this loaded 2-core VM (up to ≈ 0.2 s seen) must not
# make the loop let go of the vehicle during the test; a flood that starved the loop that long
# would fail the timing checks anyway
[config.control.mixer]
max_age_rc_s = 0.5
max_age_height_s = 0.75
max_age_yaw_s = 0.75

[config.link.rates_hz]
"state.height" = 50.0
"control.setpoint" = 1000.0
"health" = 1.0
"sim.truth" = 10.0
""", encoding="utf-8")
    return sc


def inbound_counters(health) -> dict[str, int]:
    return {k: int(v) for k, v in health.components.get("inbound", {}).items()}


def delta(after: dict[str, int], before: dict[str, int]) -> dict[str, int]:
    return {k: v - before.get(k, 0) for k, v in after.items() if v - before.get(k, 0)}


def merged(reasons: dict[str, int]) -> collections.Counter:
    """Reasons with replay and stale as one (see :data:`REPLAY`)."""
    m = collections.Counter(reasons)
    m[REPLAY] += m.pop("replay", 0) + m.pop("stale", 0)
    return m


@pytest.mark.slow
async def test_flood_while_sim_flies(tmp_path):
    if not os.path.exists("/proc/net/udp"):
        pytest.skip("kernel drops are read from /proc/net/udp (Linux)")
    key_file = tmp_path / "ground.key"
    key = write_key(key_file)
    port = free_udp_port()
    scenario = write_scenario(tmp_path, port, key_file)
    out_dir = tmp_path / "run"
    vclock = VehicleClock(time.monotonic)
    flood = Flood(key, vclock, random.Random(4))
    flying, confirmed = asyncio.Event(), asyncio.Event()
    health: list = []  # the health telemetry, newest last
    phases = [Phase("burst", None), Phase("paced", PACED_RATE)]
    # generous: the run itself takes about 60 s; a loaded host starts the sim slowly
    async with asyncio.timeout(240), subscribe("127.0.0.1", 0) as sub:
        sim = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "quadd", "--log-level", "warning", "sim", "--scenario",
            str(scenario), "--duration", str(DURATION_S), "--out", str(out_dir),
            "--no-status", "--realtime", "--telemetry", f"127.0.0.1:{sub.port}",
            stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.DEVNULL,
            preexec_fn=raise_priority)
        new_health = asyncio.Event()

        off_band = 0.0  # last time the vehicle was off the hover band

        async def follow() -> None:
            nonlocal new_health, off_band
            async for topic, msg in sub:
                vclock.observe(msg.stamp)
                if topic == "sim.truth":
                    if abs(msg.z_m - TARGET_M) > HOVER_BAND_M:
                        off_band = msg.stamp
                    elif msg.stamp >= FLOOD_AT_S and msg.stamp - off_band >= HOVER_S:
                        flying.set()
                elif topic == "health":
                    health.append(msg)
                    new_health.set()
                    new_health = asyncio.Event()
                elif topic == "control.setpoint":  # the vehicle took it: replay this one
                    d = flood.legit_setpoints.get((msg.stamp, msg.seq))
                    if d is not None:
                        flood.confirmed = d
                        confirmed.set()

        async def health_after(t: float) -> dict[str, int]:
            """The inbound counters of the first health message stamped after ``t``."""
            try:
                async with asyncio.timeout(HEALTH_WAIT_S):
                    while not health or health[-1].stamp <= t:
                        await new_health.wait()
            except TimeoutError:
                pytest.fail(f"no health telemetry stamped after {t:.2f} s within "
                            f"{HEALTH_WAIT_S} s (the sim ended or stalled)")
            return inbound_counters(health[-1])

        follower = asyncio.create_task(follow())
        async with reaped(sim, follower):
            await flying.wait()
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                while not confirmed.is_set():  # one accepted datagram for the replays
                    s.sendto(flood.legit_datagram()[1], ("127.0.0.1", port))
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(0.2):
                            await confirmed.wait()
                start = await health_after(vclock.now())
                for ph in phases:
                    before = udp_socket_stats(port)
                    assert before is not None, "the daemon's inbound socket is not bound"
                    await asyncio.to_thread(send_flood, flood, port, ph)
                    # the daemon reads what the kernel queued
                    async with asyncio.timeout(DRAIN_TIMEOUT_S):
                        while (st := udp_socket_stats(port)) is not None and st[0] > 0:
                            await asyncio.sleep(0.005)
                    ph.t1 = vclock.now()
                    after = udp_socket_stats(port)
                    assert after is not None and sim.returncode is None, "the sim ended early"
                    ph.kernel_drops = after[1] - before[1]
                    for _ in range(LEGIT_AFTER):  # after the flood, every one gets through
                        await asyncio.sleep(LEGIT_AFTER_GAP_S)
                        s.sendto(flood.legit_datagram()[1], ("127.0.0.1", port))
                    # (a health message after the daemon's next look at its kernel drops)
                    ph.counters = await health_after(vclock.now() + DROPS_POLL_S)
            sim.terminate()  # the daemon stops cleanly on SIGTERM and the sim writes its report
            assert await sim.wait() == 0

    # The loop's timing is only measured when the daemon runs in real time: in lock-step
    # (quadd.sim.lockstep) a tick is exactly 20 ms of simulated time by construction.
    mode = json.loads((out_dir / "report.json").read_text()).get("mode", "realtime")
    assert mode == "realtime", f"the flood must be judged on a real-time sim, ran {mode!r}"
    by: dict[str, list] = collections.defaultdict(list)
    for topic, m in read_messages(out_dir / "flight.qlog"):
        by[topic].append(m)
    status = by["control.status"]
    windows = [(ph.t0, ph.t1 + 0.02) for ph in phases]  # (+ the tick that was under way)
    outside = TimingStats.from_status(
        r for r in status if r.stamp >= FLOOD_AT_S - 5.0
        and not any(a <= r.stamp <= b for a, b in windows))
    z_err = max(abs(m.z_m - TARGET_M) for m in by["sim.truth"]
                if phases[0].t0 <= m.stamp <= phases[-1].t1 + 1.0)
    final = inbound_counters(by["health"][-1])
    report = {"outside_ticks_p50_p99_max_ms": timing(outside), "max_abs_z_error_m": z_err,
              "rcvbuf_bytes": final.get("rcvbuf_bytes")}

    # -- none accepted: the bus carries only the legitimate messages, each once
    setpoints = [(m.stamp, m.seq) for m in by["control.setpoint"]]
    ground = [(m.stamp, m.seq) for m in by["state.pose"] if m.source == "ground"]
    accepted = set(setpoints) | set(ground)
    assert len(set(setpoints)) == len(setpoints) and len(set(ground)) == len(ground)
    assert set(setpoints) <= flood.legit_stamps["control.setpoint"]
    assert set(ground) <= flood.legit_stamps["state.pose"]
    assert all(m.height_m == TARGET_M for m in by["control.setpoint"])
    assert all(abs(r.height_target_m - TARGET_M) < 1e-9 for r in status if r.engaged)
    assert final["accepted"] == len(accepted)
    legit_all = sorted(flood.legit_stamps["control.setpoint"] | flood.legit_stamps["state.pose"])
    assert set(legit_all[-LEGIT_AFTER:]) <= accepted  # after the last flood, all got through

    prev = start
    per_phase = []
    for ph in phases:
        d = delta(ph.counters, prev)
        prev = ph.counters
        got = {k.removeprefix("rejected_"): v for k, v in d.items()
               if k.startswith("rejected_")}
        during = [r for r in status if ph.t0 <= r.stamp <= ph.t1 + 0.02]
        t_in = TimingStats.from_status(during)
        per_phase.append((ph, d, got, during, t_in))
        report[ph.name] = {
            "sender_s": round(ph.sender_s, 3), "sender_late_s": round(ph.late_s, 3),
            "sent_per_s": round(N_BAD / ph.sender_s),
            "window_s": round(ph.t1 - ph.t0, 3), "kernel_drops": ph.kernel_drops,
            "received": d.get("received", 0), "accepted": d.get("accepted", 0),
            "legit_sent": ph.legit + LEGIT_AFTER, "rejected": got,
            "sent_reasons": dict(ph.want), "ticks_p50_p99_max_ms": timing(t_in),
            "slowest_ticks": sorted((round(r.period_s * 1e3, 1), round(r.stamp, 3))
                                    for r in during)[-3:]}
    print("flood phases:", json.dumps(report))  # (before the checks: a failure shows it too)
    for ph, d, got, during, _ in per_phase:
        sent = N_BAD + ph.legit + LEGIT_AFTER
        # -- all counted: what the kernel dropped plus what the daemon read is what was sent
        assert ph.kernel_drops + d.get("received", 0) == sent, ph.name
        assert d.get("rejected", 0) == sum(got.values()) == d["received"] - d.get("accepted", 0)
        if ph.kernel_drops == 0:  # every reason exactly as sent
            assert merged(got) == merged(dict(ph.want)), ph.name
            assert d.get("accepted", 0) == ph.legit + LEGIT_AFTER, ph.name
        else:  # the kernel chose which to drop: each reason at most as sent
            assert all(n <= merged(dict(ph.want))[r] for r, n in merged(got).items()), ph.name
            assert d.get("accepted", 0) >= ph.legit + LEGIT_AFTER - ph.kernel_drops, ph.name
        assert d.get("accepted", 0) >= LEGIT_AFTER, ph.name  # the legitimate sender was heard
        assert all(r.engaged for r in during), ph.name  # the loop never let go
    # -- the loop kept its period, judged against the same run outside the floods: over all
    # flood ticks (≈ 260) the median and the p99; the burst's few ticks (≈ 10) by their worst
    flooded = TimingStats.from_status(r for r in status if any(a <= r.stamp <= b
                                                                for a, b in windows))
    print("flood ticks p50 p99 max:", json.dumps(timing(flooded)))
    assert 18.0 <= flooded.period_p50_ms <= max(20.0, outside.period_p50_ms) + P50_MARGIN_MS
    assert flooded.period_p99_ms <= outside.period_p99_ms + P99_MARGIN_MS
    # -- the daemon keeps up: it reads the paced flood whole, and a full receive buffer faster
    # than that rate (a flood must cost microseconds per datagram, not the loop's time)
    assert phases[1].kernel_drops == 0
    b = phases[0]
    assert report["burst"]["received"] / (b.t1 - b.t0) >= PACED_RATE
    burst = per_phase[0][4]
    assert burst.period_max_ms <= max(outside.period_max_ms,
                                      outside.period_p99_ms + P99_MARGIN_MS)
    total_drops = sum(ph.kernel_drops for ph in phases)
    # the daemon's own count of kernel drops (SO_MEMINFO) agrees with /proc/net/udp
    assert final.get("kernel_drops", 0) == total_drops
    # -- the vehicle flew on: altitude held through both floods
    assert z_err < ALT_TOL_M, report


def timing(t: TimingStats) -> list:
    return [t.ticks, round(t.period_p50_ms, 2), round(t.period_p99_ms, 2),
            round(t.period_max_ms, 2)]


def test_kernel_drops_match_proc_net_udp():
    """What the daemon reports as ``kernel_drops`` (SO_MEMINFO) is the kernel's drop count of
    the socket, the one /proc/net/udp shows; datagrams read + dropped = sent."""
    if not os.path.exists("/proc/net/udp"):
        pytest.skip("Linux only")
    sock = bind_udp("127.0.0.1", 0, rcvbuf=4096)  # (the kernel doubles it, and has a floor)
    try:
        port = sock.getsockname()[1]
        assert kernel_drops(sock) == 0
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for _ in range(200):
                s.sendto(b"x" * 1000, ("127.0.0.1", port))
        sock.setblocking(False)
        read = 0
        with contextlib.suppress(BlockingIOError):
            while True:
                sock.recv(2048)
                read += 1
        drops = kernel_drops(sock)
        assert drops is not None and drops > 0
        assert drops == udp_socket_stats(port)[1]
        assert read + drops == 200
    finally:
        sock.close()
