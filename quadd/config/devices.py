"""Configuration of the three devices: ``[laser]``, ``[imu]``, ``[fc]``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

from quadd.config.schema import FieldError, param, require_order

#: Bit rates of the Hokuyo's RS-232C link (the SCIP ``SS`` rates; over USB the value is not used).
LASER_BAUDRATES = (19200, 38400, 57600, 115200, 250000, 500000, 750000)
#: Bit rates the XSens MTi-G supports (its SetBaudrate ids).
IMU_BAUDRATES = (9600, 14400, 19200, 28800, 38400, 57600, 76800, 115200, 230400, 460800, 921600)
#: The MTi-G's SetPeriod: a u16 count of 1/115200 s (``protocols/xsens-mt.md``; the driver's
#: ``quadd.drivers.xbus.messages.period_ticks`` converts the same way).
IMU_PERIOD_CLOCK_HZ = 115200
IMU_MAX_PERIOD = 0xFFFF
#: The POSIX (termios B…) rates a serial port can be set to, for the FlightCtrl's UART.
SERIAL_BAUDRATES = (1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800,
                    500000, 576000, 921600, 1000000)
#: Sane upper bounds of the link timings [s]: a longer wait is a mistake, not a setting.
MAX_TIMEOUT_S = 60.0
MAX_RECONNECT_S = 60.0
#: Steps a Hokuyo can be asked for (the SCIP request's 4-digit fields; the UTM-30LX has 1081).
MAX_STEP = 9999

_Step = TypeVar("_Step", bound=int | None)


@dataclass(frozen=True)
class LaserConfig:
    """The Hokuyo laser (SCIP 2.0), see ``drivers/hokuyo``."""

    url: str = param("/dev/ttyACM0", doc="pyserial URL: device path, pty, or socket://host:port")
    baudrate: int = param(115200, unit="bit/s", doc="RS-232 rate (ignored over USB/TCP)",
                          choices=LASER_BAUDRATES)
    start_step: int = param(-1, doc="first step to stream; -1 = the device's AMIN", ge=-1,
                            le=MAX_STEP)
    end_step: int = param(-1, doc="last step to stream; -1 = the device's AMAX", ge=-1,
                          le=MAX_STEP)
    cluster: int = param(1, doc="steps merged per value (MD cluster count)", ge=1, le=99)
    intensity: bool = param(False, doc="request intensity values (ME) as well")
    timeout_s: float = param(1.0, unit="s", doc="no scan for this long → reconnect", gt=0,
                             le=MAX_TIMEOUT_S)
    reconnect_min_s: float = param(0.1, unit="s", doc="first reconnect delay", gt=0,
                                   le=MAX_RECONNECT_S)
    reconnect_max_s: float = param(
        0.5, unit="s", gt=0, le=MAX_RECONNECT_S,
        doc="largest reconnect delay (short: streaming again < 1 s after a replug)")

    def __post_init__(self) -> None:
        if self.start_step >= 0 and self.end_step >= 0:
            require_order(self, "start_step", "end_step")
        require_order(self, "reconnect_min_s", "reconnect_max_s")

    def steps(self, amin: _Step, amax: _Step) -> tuple[int | _Step, int | _Step]:
        """The first and last step streamed by a device whose range is ``amin``…``amax``: a
        configured step of −1 stands for the device's AMIN/AMAX (``None`` when unknown)."""
        return (amin if self.start_step < 0 else self.start_step,
                amax if self.end_step < 0 else self.end_step)


@dataclass(frozen=True)
class ImuConfig:
    """The XSens MTi-G (MT binary protocol), see ``drivers/xsens``."""

    url: str = param("/dev/ttyUSB0", doc="pyserial URL of the MTi-G")
    baudrate: int = param(115200, unit="bit/s", doc="serial rate", choices=IMU_BAUDRATES)
    rate_hz: float = param(100.0, unit="Hz", doc="output rate (period = 115200/rate, 1…65535)",
                           gt=0, le=512)
    orientation: str = param("euler", doc="orientation output", choices=("euler", "quaternion"))
    latency_s: float = param(0.002, unit="s", doc="device latency subtracted from stamps", ge=0,
                             le=0.5)
    timeout_s: float = param(0.5, unit="s", doc="no sample for this long → reconnect", gt=0,
                             le=MAX_TIMEOUT_S)
    reconnect_min_s: float = param(0.1, unit="s", doc="first reconnect delay", gt=0,
                                   le=MAX_RECONNECT_S)
    # 0.5 s: the IMU is flight-critical and must stream again within 1 s of a USB replug
    reconnect_max_s: float = param(0.5, unit="s", doc="largest reconnect delay", gt=0,
                                   le=MAX_RECONNECT_S)

    def __post_init__(self) -> None:
        require_order(self, "reconnect_min_s", "reconnect_max_s")
        ticks = round(IMU_PERIOD_CLOCK_HZ / self.rate_hz)  # as the driver's SetPeriod
        if not 1 <= ticks <= IMU_MAX_PERIOD:
            raise FieldError("rate_hz", f"{self.rate_hz} Hz gives period {ticks}, outside "
                             f"1…{IMU_MAX_PERIOD} (the MTi-G needs ≥ "
                             f"{IMU_PERIOD_CLOCK_HZ / IMU_MAX_PERIOD:.3f} Hz)")


@dataclass(frozen=True)
class FcConfig:
    """The MikroKopter FlightCtrl serial link, see ``drivers/mikrokopter``."""

    url: str = param("/dev/ttyS2", doc="pyserial URL of the FlightCtrl UART")
    baudrate: int = param(57600, unit="bit/s", doc="FlightCtrl UART0 rate",
                          choices=SERIAL_BAUDRATES)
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
        0.05, unit="s", gt=0, le=1.0,
        doc="period of RC channel requests (p); each 102-byte P answer at 20 Hz is ≈35 % of "
            "the FC→host direction at 57600 bit/s (50 Hz would not fit beside D and B)",
    )
    channel_nick: int = param(1, doc="PPM channel of the nick stick (1-based)", ge=1, le=16)
    channel_roll: int = param(2, doc="PPM channel of the roll stick", ge=1, le=16)
    channel_gas: int = param(3, doc="PPM channel of the throttle", ge=1, le=16)
    channel_yaw: int = param(4, doc="PPM channel of the yaw stick", ge=1, le=16)
    channel_autonomy: int = param(5, doc="PPM channel of the pilot's autonomy switch", ge=1, le=16)
    stick_full_scale: int = param(120, doc="PPM units of full stick deflection", gt=0, le=127)
    timeout_s: float = param(0.5, unit="s", doc="no frame for this long → link lost", gt=0,
                             le=MAX_TIMEOUT_S)
    reconnect_min_s: float = param(0.1, unit="s", doc="first reconnect delay", gt=0,
                                   le=MAX_RECONNECT_S)
    reconnect_max_s: float = param(0.5, unit="s", gt=0, le=MAX_RECONNECT_S,
                                   doc="largest reconnect delay (streaming again ≤ 1 s after "
                                       "a replug)")

    def __post_init__(self) -> None:
        require_order(self, "reconnect_min_s", "reconnect_max_s")
