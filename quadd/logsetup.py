"""structlog set-up: JSON lines under systemd, readable console on a terminal (docs/design.md).

Library code logs events (``log.info("laser.reconnect", delay_s=0.4)``) and never prints.
"""

from __future__ import annotations

import logging
import sys
from typing import Any, TextIO

import structlog

_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING,
           "error": logging.ERROR}


class _Stderr:
    """Writes to whatever ``sys.stderr`` is *now* (it may be replaced after configuration, by a
    test harness or a daemon that redirects it), never to a stale, closed stream."""

    def write(self, text: str) -> int:
        return sys.stderr.write(text)

    def flush(self) -> None:
        sys.stderr.flush()

    def isatty(self) -> bool:
        return sys.stderr.isatty()


def configure(level: str = "info", fmt: str = "auto", stream: TextIO | None = None) -> None:
    """Configure structlog for the process.

    Args:
        level: ``debug`` | ``info`` | ``warning`` | ``error``.
        fmt: ``json`` (one JSON object per line), ``console`` (human readable), or ``auto`` —
            console when ``stream`` is a terminal, JSON otherwise (journald, pipes, files).
        stream: where log lines go (default stderr, so stdout stays for command output).
    """
    sink: TextIO | _Stderr = stream or _Stderr()
    if fmt == "auto":
        fmt = "console" if getattr(sink, "isatty", lambda: False)() else "json"
    processors: list[Any] = [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        structlog.processors.StackInfoRenderer(),
    ]
    if fmt == "json":
        processors += [structlog.processors.format_exc_info, structlog.processors.JSONRenderer()]
    else:
        processors += [structlog.dev.ConsoleRenderer(colors=False)]
    structlog.configure(
        processors=processors,
        wrapper_class=structlog.make_filtering_bound_logger(_LEVELS[level]),
        logger_factory=structlog.PrintLoggerFactory(file=sink),  # type: ignore[arg-type]  # any object with write/flush
        cache_logger_on_first_use=False,
    )


def get_logger(name: str) -> structlog.typing.FilteringBoundLogger:
    """A logger bound to ``component=name``."""
    logger: structlog.typing.FilteringBoundLogger = structlog.get_logger().bind(component=name)
    return logger
