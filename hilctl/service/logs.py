"""Logs through structlog: JSON lines when stderr is not a terminal (journald, files), the
readable console form on a terminal. One event per state change and per fault; per-cycle
warnings go through :class:`RateLimited` so that a burst is one line plus a count.
"""

from __future__ import annotations

import logging
import sys
import time
from typing import Any

import structlog


def configure(json_lines: bool | None = None, level: int = logging.INFO) -> None:
    """Set structlog up once for this process. ``json_lines=None``: JSON unless on a TTY."""
    if json_lines is None:
        json_lines = not sys.stderr.isatty()
    renderer: Any = (
        structlog.processors.JSONRenderer()
        if json_lines
        else structlog.dev.ConsoleRenderer(colors=sys.stderr.isatty())
    )
    # A JSON line carries its traceback as text ("exception"); the console form draws it.
    tracebacks: list[Any] = [structlog.processors.format_exc_info] if json_lines else []
    structlog.configure(
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            *tracebacks,
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(level),
        logger_factory=structlog.PrintLoggerFactory(file=sys.stderr),
        cache_logger_on_first_use=False,
    )


def get(name: str) -> Any:
    return structlog.get_logger(name)


class RateLimited:
    """At most one event per key per ``period_s``; the next one carries how many were held."""

    def __init__(self, log: Any, period_s: float = 1.0) -> None:
        self.log = log
        self.period_s = period_s
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def warning(self, key: str, event: str, **fields: Any) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -1e9) < self.period_s:
            self._held[key] = self._held.get(key, 0) + 1
            return
        self._last[key] = now
        held = self._held.pop(key, 0)
        if held:
            fields["suppressed"] = held
        self.log.warning(event, **fields)
