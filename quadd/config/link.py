"""Configuration of telemetry, the inbound channel and the flight log: ``[link]``, ``[log]``."""

from __future__ import annotations

from dataclasses import dataclass

from quadd.config.schema import FieldError, param

#: Highest telemetry rate: no topic is published faster than the IMU's 100–400 Hz.
MAX_RATE_HZ = 1000.0


@dataclass(frozen=True)
class LinkConfig:
    """msgpack telemetry over UDP and the authenticated inbound channel."""

    peers: tuple[str, ...] = param((), doc="telemetry destinations, HOST:PORT each")
    # The ground peer's MCL input at the scan rate (the projected scan and its odometry); what
    # is only drawn (the web view pushes every 0.2 s; Foxglove plots) at display rates: small
    # records at 5 Hz, the raw scan and the particle set (several datagrams each) at 2 Hz.
    rates_hz: dict[str, float] = param(
        {
            "state.odometry": 10.0, "laser.planar": 10.0,
            "state.height": 5.0, "state.pose": 5.0, "state.velocity": 5.0,
            "imu.sample": 5.0, "fc.rc": 5.0, "control.status": 5.0, "sim.truth": 5.0,
            "nav.setpoint": 5.0, "nav.path": 1.0, "health": 1.0,
            "laser.scan": 2.0, "mcl.particles": 2.0,
        },
        unit="Hz", doc="topic → telemetry rate (topics not listed are not sent)",
    )
    inbound_host: str = param("0.0.0.0", doc="address the inbound socket binds")
    inbound_port: int = param(0, doc="inbound UDP port; 0 = no inbound channel", ge=0, le=65535)
    key_file: str = param("", doc="shared HMAC-SHA256 key (mode 0600); empty = no inbound")
    max_datagram: int = param(1472, unit="B", doc="datagram size limit (1500-byte MTU)",
                              ge=256, le=1472)
    replay_window_s: float = param(2.0, unit="s", doc="accepted timestamp skew of inbound", gt=0,
                                   le=60)
    peer_resolve_s: float = param(30.0, unit="s", doc="re-resolve telemetry peers given by "
                                  "hostname this often (DHCP may move them); 0 = once", ge=0,
                                  le=86400)

    def __post_init__(self) -> None:
        for topic, rate in self.rates_hz.items():
            if not 0 < rate <= MAX_RATE_HZ:
                raise FieldError(f"rates_hz.{topic}",
                                 f"must be in (0, {MAX_RATE_HZ}] Hz, got {rate}")
        for peer in self.peers:
            host, sep, port = peer.rpartition(":")
            if not (sep and host and port.isdigit() and 1 <= int(port) <= 65535):
                raise FieldError("peers", f"{peer!r} is not HOST:PORT")
        if self.inbound_port and not self.key_file:
            raise FieldError("key_file", "empty while inbound_port is set (inbound needs a key; "
                             "make one with `quadd keygen FILE`)")


@dataclass(frozen=True)
class LogConfig:
    """Structured logging and the flight log."""

    level: str = param("info", doc="log level", choices=("debug", "info", "warning", "error"))
    format: str = param("auto", doc="auto = console on a terminal, else JSON lines",
                        choices=("auto", "console", "json"))
    flight_log_dir: str = param("", doc="directory of flight logs; empty = no flight log")
    flush_interval_s: float = param(0.25, unit="s", doc="flight log flush period", gt=0, le=0.5)
    rotate_mb: float = param(64.0, unit="MB", doc="start a new flight log file past this size",
                             gt=0, le=4096)
