"""The one configuration: ``etc/quadd.toml`` → frozen, validated dataclasses (docs/design.md).

Each area owns one section module; :class:`Config` composes them. Defaults in code are the
paper's values. :func:`load` raises :class:`ConfigError` naming the dotted key of the first
unknown key or bad value; the CLI turns it into ``config error: <key>: <why>`` and exit 2.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from quadd.config.control import ControlConfig
from quadd.config.daemon import DaemonConfig
from quadd.config.devices import FcConfig, ImuConfig, LaserConfig
from quadd.config.estimation import EstimationConfig
from quadd.config.link import LinkConfig, LogConfig
from quadd.config.navigation import NavigationConfig
from quadd.config.schema import ConfigError, build, dump_toml, section, to_table
from quadd.config.sim import SimConfig

__all__ = ["Config", "ConfigError", "dump", "load", "loads", "parse_toml", "requested_beams"]


@dataclass(frozen=True)
class Config:
    """The whole effective configuration."""

    laser: LaserConfig = section(LaserConfig)
    imu: ImuConfig = section(ImuConfig)
    fc: FcConfig = section(FcConfig)
    estimation: EstimationConfig = section(EstimationConfig)
    control: ControlConfig = section(ControlConfig)
    navigation: NavigationConfig = section(NavigationConfig)
    link: LinkConfig = section(LinkConfig)
    log: LogConfig = section(LogConfig)
    daemon: DaemonConfig = section(DaemonConfig)
    sim: SimConfig = section(SimConfig)

    def __post_init__(self) -> None:
        beams = requested_beams(self.laser)
        last = self.estimation.projection.mirror_last_beam
        if beams is not None and last >= beams:
            raise ConfigError("estimation.projection.mirror_last_beam",
                              f"beam {last} is beyond the {beams} beams laser.start_step…"
                              f"end_step (cluster {self.laser.cluster}) gives")


def requested_beams(laser: LaserConfig, amin: int | None = None,
                    amax: int | None = None) -> int | None:
    """Beams per scan of the laser's request: steps start…end merged by ``cluster``; a step
    of −1 is the device's AMIN/AMAX (None when not given: unknown until the device's PP)."""
    start, end = laser.steps(amin, amax)
    if start is None or end is None or end < start:
        return None
    return -(-(end - start + 1) // laser.cluster)


def parse_toml(data: bytes | str, source: str) -> dict[str, Any]:
    """The TOML table of ``data`` (bytes must be UTF-8).

    Raises:
        ConfigError: naming ``source`` and the line: not UTF-8, not TOML, nested too deep.
    """
    if isinstance(data, bytes):
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as exc:
            line = data.count(b"\n", 0, exc.start) + 1
            raise ConfigError(source, f"not UTF-8: byte 0x{data[exc.start]:02x} at line {line} "
                              f"(offset {exc.start})") from None
    else:
        text = data
    if text.startswith("\ufeff"):
        raise ConfigError(source, "starts with a byte-order mark (U+FEFF): TOML is UTF-8 "
                          "without one; save the file without the BOM")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, f"not valid TOML: {exc}") from None
    except RecursionError:
        raise ConfigError(source, "not valid TOML: nested too deep") from None


def loads(text: str | bytes, source: str = "<string>") -> Config:
    """Parse TOML ``text`` into a :class:`Config`; a ConfigError carries ``source``."""
    table = parse_toml(text, source)
    try:
        config: Config = build(Config, table)
    except ConfigError as exc:
        raise ConfigError(exc.key, exc.why, source) from None
    return config


def load(path: str | Path | None) -> Config:
    """Load the file at ``path`` (None → all defaults)."""
    if path is None:
        return Config()
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ConfigError(str(p), f"cannot read: {exc.strerror}") from None
    return loads(data, str(p))


def from_table(table: dict[str, Any]) -> Config:
    """Build from an already parsed table (e.g. a flight log's first record)."""
    config: Config = build(Config, table)
    return config


def dump(config: Config) -> str:
    """The effective configuration as commented TOML."""
    return dump_toml(config)


def as_table(config: Config) -> dict[str, Any]:
    """The effective configuration as a plain nested dict."""
    return to_table(config)
