"""The vehicle's components, built from the configuration (the factory of ``quadd run``).

This is the one place that knows every component class; below it nothing sees the whole
configuration (each component gets its own section, KISS-ICP style).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from quadd.component import Component
from quadd.config import Config, ConfigError, as_table
from quadd.control.loop import ControlLoop
from quadd.drivers.hokuyo import HokuyoDriver
from quadd.drivers.mikrokopter import MikroKopterDriver
from quadd.drivers.xsens import XsensDriver
from quadd.estimation.worker import EstimationWorker, Localizer
from quadd.gridmap import MapError, load_map
from quadd.link.auth import load_key
from quadd.link.flightlog import FlightLogWriter
from quadd.link.inbound import Inbound
from quadd.link.telemetry import Telemetry


@dataclass(frozen=True)
class Overrides:
    """Command-line additions to the configuration (``--telemetry``, the simulator's ptys)."""

    telemetry_peers: tuple[str, ...] = ()
    flight_log: str = ""  # flight log file path (`--flight-log`); wins over log.flight_log_dir
    extra: dict[str, object] = field(default_factory=dict)


def _onboard_localizer(config: Config) -> Localizer | None:
    """MCL in the estimation worker when ``estimation.mcl.onboard`` (else the ground runs it)."""
    mcl = config.estimation.mcl
    if not mcl.onboard:
        return None
    from quadd.estimation.mcl.onboard import OnboardLocalizer

    try:
        grid = load_map(mcl.map_yaml or None)
    except MapError as exc:  # a bad map is a bad config: refuse the start, naming the key
        raise ConfigError("estimation.mcl.map_yaml", str(exc)) from None
    return OnboardLocalizer(mcl, grid, source="onboard")


def build_components(config: Config, overrides: Overrides | None = None) -> list[Component]:
    """The vehicle daemon's components in start order (drivers, estimation, link, control)."""
    overrides = overrides or Overrides()
    components: list[Component] = []
    # The flight log and telemetry start first and so stop last: they record the whole run,
    # the neutral command on the way out included.
    if overrides.flight_log or config.log.flight_log_dir:
        components.append(FlightLogWriter(config.log, overrides.flight_log or None,
                                          as_table(config)))
    if config.link.peers or overrides.telemetry_peers:
        components.append(Telemetry(config.link, overrides.telemetry_peers))
    if config.link.inbound_port:  # the key file is checked now: a bad one stops the start
        components.append(Inbound(config.link, load_key(config.link.key_file)))
    components.append(HokuyoDriver(config.laser))
    components.append(XsensDriver(config.imu))
    components.append(MikroKopterDriver(config.fc))
    components.append(EstimationWorker(config.estimation, _onboard_localizer(config)))
    # last: stage "control", stopped first, so its neutral command precedes the FC driver's
    components.append(ControlLoop(config.control, config.fc.gas_mode, config.fc.stick_full_scale))
    return components
