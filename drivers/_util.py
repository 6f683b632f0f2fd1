"""Small shared helpers for the drivers (no project imports)."""

from __future__ import annotations

import logging
import time

__all__ = ["RateLimitedLogger"]


class RateLimitedLogger:
    """Log a recurring problem at most once per ``interval_s`` (with a count of what was skipped).

    Malformed input is counted in a driver's stats; the log only says that it keeps happening.
    """

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0):
        self._logger = logger
        self._interval_s = interval_s
        self._last: dict[str, float] = {}
        self._skipped: dict[str, int] = {}

    def log(self, level: int, key: str, msg: str, *args: object) -> None:
        now = time.monotonic()
        last = self._last.get(key)
        if last is not None and now - last < self._interval_s:
            self._skipped[key] = self._skipped.get(key, 0) + 1
            return
        skipped = self._skipped.pop(key, 0)
        self._last[key] = now
        if skipped:
            msg = msg + " (%d similar messages suppressed)"
            args = args + (skipped,)
        self._logger.log(level, msg, *args)
