"""The one configuration (DESIGN rule 7): ``etc/quadd.toml`` → frozen, validated dataclasses.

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

__all__ = ["Config", "ConfigError", "dump", "load", "loads"]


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


def loads(text: str, source: str = "<string>") -> Config:
    """Parse TOML ``text`` into a :class:`Config`."""
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, f"not valid TOML: {exc}") from None
    return build(Config, table)


def load(path: str | Path | None) -> Config:
    """Load the file at ``path`` (None → all defaults)."""
    if path is None:
        return Config()
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(str(p), f"cannot read: {exc.strerror}") from None
    return loads(text, str(p))


def from_table(table: dict[str, Any]) -> Config:
    """Build from an already parsed table (e.g. a flight log's first record)."""
    return build(Config, table)


def dump(config: Config) -> str:
    """The effective configuration as commented TOML."""
    return dump_toml(config)


def as_table(config: Config) -> dict[str, Any]:
    """The effective configuration as a plain nested dict."""
    return to_table(config)
