"""Configuration of the daemon itself: ``[daemon]``."""

from __future__ import annotations

from dataclasses import dataclass

from quadd.config.schema import FieldError, param, require_order


@dataclass(frozen=True)
class DaemonConfig:
    """Supervision, start-up and health."""

    # upper bounds: a start-up, restart or stop wait longer than these is a typo, not a setting
    ready_timeout_s: float = param(10.0, unit="s", doc="wait this long for required components",
                                   gt=0, le=600)
    backoff_min_s: float = param(0.1, unit="s", doc="first restart delay of a failed component",
                                 gt=0, le=60)
    backoff_max_s: float = param(5.0, unit="s", doc="largest restart delay", gt=0, le=600)
    storm_restarts: int = param(5, doc="restarts within storm_window_s that are a storm", ge=1,
                                le=1000)
    storm_window_s: float = param(10.0, unit="s", doc="window of the restart-storm rule", gt=0,
                                  le=3600)
    health_rate_hz: float = param(1.0, unit="Hz", doc="health topic rate", gt=0, le=50)
    stop_timeout_s: float = param(1.5, unit="s", doc="time each component gets to stop", gt=0,
                                  le=60)

    def __post_init__(self) -> None:
        require_order(self, "backoff_min_s", "backoff_max_s")
        # a component that fails at once fails storm_restarts times within the sum of the
        # first storm_restarts − 1 restart delays: a shorter window never sees a storm
        span, delay = 0.0, self.backoff_min_s
        for _ in range(self.storm_restarts - 1):
            span += delay
            delay = min(2.0 * delay, self.backoff_max_s)
        if span > self.storm_window_s:
            raise FieldError("storm_window_s", f"{self.storm_window_s} s is shorter than the "
                             f"{span:g} s of restart delays {self.storm_restarts} immediate "
                             "failures take: a restart storm could never be detected")
