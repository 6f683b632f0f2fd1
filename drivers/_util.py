"""Small shared helpers for the drivers (no project imports)."""

from __future__ import annotations

import asyncio
import logging
import time
from typing import AsyncIterator, Generic, Optional, TypeVar

__all__ = ["RateLimitedLogger", "Fanout"]

T = TypeVar("T")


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


class Fanout(Generic[T]):
    """Hand every published item to each subscriber's queue of ``maxsize``; a slow subscriber
    loses its oldest items, never the newest. :meth:`close` ends every subscription."""

    def __init__(self, maxsize: int):
        self.maxsize = maxsize
        self._queues: set[asyncio.Queue] = set()

    def publish(self, item: Optional[T]) -> int:
        """Offer ``item`` (``None`` = end) to every subscriber; returns how many items were dropped."""
        dropped = 0
        for q in list(self._queues):
            if q.full():
                try:
                    if q.get_nowait() is not None:
                        dropped += 1
                except asyncio.QueueEmpty:
                    pass
            q.put_nowait(item)
        return dropped

    def close(self) -> None:
        self.publish(None)

    async def subscribe(self) -> AsyncIterator[T]:
        q: asyncio.Queue = asyncio.Queue(maxsize=self.maxsize)
        self._queues.add(q)
        try:
            while True:
                item = await q.get()
                if item is None:
                    return
                yield item
        finally:
            self._queues.discard(q)
