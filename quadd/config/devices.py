"""Configuration of the three devices: ``[laser]``, ``[imu]``, ``[fc]``."""

from __future__ import annotations

from dataclasses import dataclass

from quadd.config.schema import param


@dataclass(frozen=True)
class LaserConfig:
    """The Hokuyo laser (SCIP 2.0), see ``drivers/hokuyo``."""

    url: str = param("/dev/ttyACM0", doc="pyserial URL: device path, pty, or socket://host:port")
    baudrate: int = param(115200, unit="bit/s", doc="RS-232 rate (ignored over USB/TCP)", gt=0)
    start_step: int = param(-1, doc="first step to stream; -1 = the device's AMIN", ge=-1)
    end_step: int = param(-1, doc="last step to stream; -1 = the device's AMAX", ge=-1)
    cluster: int = param(1, doc="steps merged per value (MD cluster count)", ge=1, le=99)
    intensity: bool = param(False, doc="request intensity values (ME) as well")
    timeout_s: float = param(1.0, unit="s", doc="no scan for this long → reconnect", gt=0)
    reconnect_min_s: float = param(0.1, unit="s", doc="first reconnect delay", gt=0)
    reconnect_max_s: float = param(
        0.5, unit="s", gt=0,
        doc="largest reconnect delay (short: streaming again < 1 s after a replug)")


@dataclass(frozen=True)
class ImuConfig:
    """The XSens MTi-G (MT binary protocol), see ``drivers/xsens``."""

    url: str = param("/dev/ttyUSB0", doc="pyserial URL of the MTi-G")
    baudrate: int = param(115200, unit="bit/s", doc="serial rate", gt=0)
    rate_hz: float = param(100.0, unit="Hz", doc="output rate (period = 115200/rate)", gt=0, le=512)
    orientation: str = param("euler", doc="orientation output", choices=("euler", "quaternion"))
    latency_s: float = param(0.002, unit="s", doc="device latency subtracted from stamps", ge=0)
    timeout_s: float = param(0.5, unit="s", doc="no sample for this long → reconnect", gt=0)
    reconnect_min_s: float = param(0.1, unit="s", doc="first reconnect delay", gt=0)
    # 0.5 s: the IMU is flight-critical and must stream again within 1 s of a USB replug
    reconnect_max_s: float = param(0.5, unit="s", doc="largest reconnect delay", gt=0)


@dataclass(frozen=True)
class FcConfig:
    """The MikroKopter FlightCtrl serial link, see ``drivers/mikrokopter``."""

    url: str = param("/dev/ttyS2", doc="pyserial URL of the FlightCtrl UART")
    baudrate: int = param(57600, unit="bit/s", doc="FlightCtrl UART0 rate", gt=0)
    extern_layout: str = param(
        "0.7x", doc="ExternControl layout: 11-byte 0.7x–2.08 or 7-byte 2.10a+",
        choices=("0.7x", "2.10a"),
    )
    gas_mode: str = param(
        "limit", doc="how the FC applies external gas: stock min(pilot, gas) or a fork's direct",
        choices=("limit", "direct"),
    )
    debug_interval_ms: int = param(100, unit="ms", doc="debug-data subscription interval",
                                   ge=10, le=2550)
    rc_interval_s: float = param(
        0.05, unit="s", gt=0,
        doc="period of RC channel requests (p); each 102-byte P answer at 20 Hz is ≈35 % of "
            "the FC→host direction at 57600 bit/s (50 Hz would not fit beside D and B)",
    )
    channel_nick: int = param(1, doc="PPM channel of the nick stick (1-based)", ge=1, le=16)
    channel_roll: int = param(2, doc="PPM channel of the roll stick", ge=1, le=16)
    channel_gas: int = param(3, doc="PPM channel of the throttle", ge=1, le=16)
    channel_yaw: int = param(4, doc="PPM channel of the yaw stick", ge=1, le=16)
    channel_autonomy: int = param(5, doc="PPM channel of the pilot's autonomy switch", ge=1, le=16)
    stick_full_scale: int = param(120, doc="PPM units of full stick deflection", gt=0)
    timeout_s: float = param(0.5, unit="s", doc="no frame for this long → link lost", gt=0)
    reconnect_min_s: float = param(0.1, unit="s", doc="first reconnect delay", gt=0)
    reconnect_max_s: float = param(0.5, unit="s", gt=0,
                                   doc="largest reconnect delay (streaming again ≤ 1 s after "
                                       "a replug)")
